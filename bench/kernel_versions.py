"""The trainer kernel against itself at another commit: same work, same process, same bits?

For a change that must leave every result bit-identical and the trainer as fast (issue 18
moved the kernel's physics into the core and split the kernel), this bench loads
``garbi_hil/train/kernel.py`` as it was at ``--baseline`` (default ``main``; read with
``git show``, compiled fresh as a temporary module with numba's cache off) beside the
current one, and runs both on the same work, one thread each, timed in alternation
``--rounds`` times: ``--runs`` seeded runs of ``--episodes`` episodes of ``--variant``,
betas cycling through 0.95, 0.96, 0.97. It checks that the two give the same returns,
steps, successes and final weights bit for bit, and prints the best rate of each in
agent-steps per CPU-second (thread time, which a loaded machine disturbs less than wall
time), their ratio and the median of the per-round ratios; ``--json FILE`` writes them.
The baseline's kernel must import from the current tree (it does for every commit since
the kernel became multi-lane and portable).

Run:  .venv/bin/python -m bench.kernel_versions [--baseline REV] [--variant entropy]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from garbi_hil.io.provenance import machine, write_result  # noqa: E402
from garbi_hil.train import kernel, runner  # noqa: E402
from garbi_hil.train.variants import get_variant  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def load_kernel(revision: str, needs: tuple[str, ...] = ("def train_runs(",),
                what: str = "multi-lane kernel"):
    """kernel.py as it was at ``revision``, compiled fresh (no cache); it must contain
    every string of ``needs`` (else: ``revision`` has no ``what``)."""
    done = subprocess.run(["git", "-C", str(REPO), "show",
                           f"{revision}:garbi_hil/train/kernel.py"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"no kernel at {revision!r} "
                         f"({done.stderr.strip().splitlines()[-1] if done.stderr else 'git'})")
    if not all(text in done.stdout for text in needs):
        raise SystemExit(f"{revision} has no {what}")
    tmp = Path(tempfile.mkdtemp(prefix="garbi-kernel-")) / f"kernel_{revision}.py"
    tmp.write_text(done.stdout.replace("cache=True", "cache=False"))
    spec = importlib.util.spec_from_file_location(f"garbi_kernel_{revision}", tmp)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def work(module, variant: str, runs: int, episodes: int, seed: int):
    """A function running the batch with ``module``'s kernel: (agent-steps, outputs)."""
    v = get_variant(variant)
    betas = (0.95, 0.96, 0.97)
    seeds = np.array([runner.run_seed(seed, r) for r in range(runs)], dtype=np.int64)
    ks = np.array([module.pack_constants(v.params, replace(v.learner, beta=betas[r % 3]),
                                         v.policy) for r in range(runs)])
    surge, yaw = module.action_arrays(v.params)
    sgw, scale = module.sg_weights(v.params), np.asarray(v.policy.obs_scale, dtype=float)
    n_par = v.policy.shape.n_params

    def run(n_episodes: int = episodes):
        out = (np.zeros((runs, n_episodes), np.float32), np.zeros((runs, n_episodes), np.int16),
               np.zeros((runs, n_episodes), np.bool_), np.zeros((runs, n_par)))
        module.run_batch(np.arange(runs), seeds, n_episodes, ks, surge, yaw, sgw, scale, *out)
        return int(out[1].sum(dtype=np.int64)), out
    return run


def best_and_median(rounds: list[dict], old: str, new: str) -> tuple[dict, float]:
    """The best CPU-time rate of ``old`` and ``new`` over the rounds and the median of the
    per-round ratios new/old; prints the machine it ran on."""
    best = {name: max(r[f"{name}_steps_per_cpu_s"] for r in rounds) for name in (old, new)}
    median = statistics.median(r[f"{new}_steps_per_cpu_s"] / r[f"{old}_steps_per_cpu_s"]
                               for r in rounds)
    m = machine()
    print(f"machine: {m['cpu']}, {m['cpus']} CPUs, load {m['load_average_1_5_15']}")
    return best, median


def same_bits(a, b) -> bool:
    return all(x.tobytes() == y.tobytes() for x, y in zip(a, b, strict=True))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="main", help="git revision of the other kernel")
    ap.add_argument("--runs", type=int, default=2 * kernel.LANES)
    ap.add_argument("--episodes", type=int, default=200, help="episodes per run")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timed rounds")
    ap.add_argument("--variant", default="faithful")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    args = ap.parse_args(argv)
    if args.runs < 1 or args.episodes < 1 or args.rounds < 1:
        ap.error("--runs, --episodes and --rounds must be at least 1")

    kernels = {"baseline": work(load_kernel(args.baseline), args.variant, args.runs,
                                args.episodes, args.seed),
               "current": work(kernel, args.variant, args.runs, args.episodes, args.seed)}
    for run in kernels.values():
        run(1)  # compile
    rounds, identical = [], True
    for i in range(args.rounds):
        order = ("baseline", "current") if i % 2 == 0 else ("current", "baseline")
        rates, outs = {}, {}
        for name in order:
            start = time.thread_time()
            steps, outs[name] = kernels[name]()
            rates[name] = steps / (time.thread_time() - start)
        identical &= same_bits(outs["baseline"], outs["current"])
        rounds.append({"baseline_steps_per_cpu_s": rates["baseline"],
                       "current_steps_per_cpu_s": rates["current"]})
        print(f"round {i + 1}: baseline {rates['baseline'] / 1e6:6.2f}  current "
              f"{rates['current'] / 1e6:6.2f} M agent-steps per CPU-second", flush=True)
    best, median = best_and_median(rounds, "baseline", "current")
    print(f"{args.variant}: baseline ({args.baseline}) {best['baseline'] / 1e6:.2f}, current "
          f"{best['current'] / 1e6:.2f} M agent-steps per CPU-second (best of {args.rounds});"
          f" ratio current/baseline {best['current'] / best['baseline']:.3f} (best), "
          f"{median:.3f} (median of rounds)")
    print(f"identical in every round: {identical}")
    if args.json:
        write_result(args.json, "kernel_versions", sys.argv[1:] if argv is None else argv,
                     {"config": vars(args) | {"json": str(args.json)}, "rounds": rounds,
                      "identical": identical},
                     [{"figure": f"kernel speed current/{args.baseline} ({args.variant})",
                       "value": round(best["current"] / best["baseline"], 3), "target": None}])
    if not identical:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
