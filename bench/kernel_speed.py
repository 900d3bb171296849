"""The multi-lane training kernel against the single-run kernel it replaced, side by side.

Both kernels do the same work in the same process, one thread each: ``--runs`` seeded
OLPOMDP runs of ``--episodes`` episodes of the faithful set-up (the paper's Algorithm 1;
its episodes mostly run to the 500-step time-out), betas cycling through 0.95, 0.96, 0.97
and seeds from ``runner.run_seed`` as in ``garbi-train``. The old kernel is the file
``garbi_hil/train/kernel.py`` at commit ``--baseline`` (default ee0337b, the last
single-run kernel), read with ``git show`` and loaded as a temporary module with numba's
on-disk cache off (a cached function of a module that exists only in memory cannot be
reloaded), so the package carries no second copy of it. It runs the runs one after the
other; the new kernel runs them in its SIMD lanes, one call. The two are timed in
alternation, ``--rounds`` times, and every round reports whether both gave the same
returns, steps, successes and final weights, bit for bit: they did until issue 16, when
the kernel replaced the C library's exp, atan2, ... (which the old kernel calls) by
``garbi_hil.core.portable_math``; bench/portable_speed.py measures that change.

Machine speeds differ by 2.5x here and the machine is shared, so the ratio measured in one
run is the figure that counts; the bench prints the best rate of each kernel, the ratio of
the best rates and the median of the per-round ratios, with the CPU model and numba
version, and writes them with the configuration as JSON with ``--json FILE``.

Run:  .venv/bin/python bench/kernel_speed.py [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from garbi_hil.provenance import code_version  # noqa: E402
from garbi_hil.train import kernel, runner  # noqa: E402
from garbi_hil.train.variants import get_variant  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
FULL_FAITHFUL_STEPS = 10.8e9
"""Agent-steps of the full faithful experiment (3 betas x 100 runs x 100,000 episodes),
measured: docs/performance.md."""


def load_baseline(commit: str):
    """The kernel module as it was at ``commit``, compiled fresh (no numba cache)."""
    source = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:garbi_hil/train/kernel.py"],
                            capture_output=True, text=True, check=True).stdout
    if "def train_run(" not in source:
        raise SystemExit(f"{commit} has no single-run train_run kernel")
    source = source.replace("cache=True", "cache=False")
    tmp = Path(tempfile.mkdtemp(prefix="garbi-kernel-")) / f"kernel_{commit}.py"
    tmp.write_text(source)
    spec = importlib.util.spec_from_file_location(f"garbi_kernel_{commit}", tmp)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


class Work:
    """One batch of runs and its output arrays."""

    def __init__(self, variant: str, runs: int, episodes: int, seed: int):
        v = get_variant(variant)
        betas = (0.95, 0.96, 0.97)
        self.runs, self.episodes = runs, episodes
        self.seeds = np.array([runner.run_seed(seed, r) for r in range(runs)], dtype=np.int64)
        self.ks = np.array([kernel.pack_constants(v.params, replace(v.learner,
                                                                    beta=betas[r % 3]),
                                                  v.policy) for r in range(runs)])
        self.surge, self.yaw = kernel.action_arrays(v.params)
        self.sgw = kernel.sg_weights(v.params)
        self.scale = np.asarray(v.policy.obs_scale, dtype=float)
        self.n_par = v.policy.shape.n_params

    def outputs(self, episodes: int | None = None):
        e = self.episodes if episodes is None else episodes
        return (np.zeros((self.runs, e), np.float32), np.zeros((self.runs, e), np.int16),
                np.zeros((self.runs, e), np.bool_), np.zeros((self.runs, self.n_par)))

    def run_old(self, old, episodes: int | None = None):
        out = self.outputs(episodes)
        for r in range(self.runs):
            old.train_run(int(self.seeds[r]), out[0].shape[1], self.ks[r], self.surge, self.yaw,
                          self.sgw, self.scale, out[0][r], out[1][r], out[2][r], out[3][r], False)
        return out

    def run_new(self, lanes: int, episodes: int | None = None):
        out = self.outputs(episodes)
        kernel.run_batch(np.arange(self.runs), self.seeds, out[0].shape[1], self.ks, self.surge,
                         self.yaw, self.sgw, self.scale, *out, lanes=lanes)
        return out


def timed(fn):
    """Result, wall time and this thread's CPU time (which leaves out the time the thread
    waited for a core that another process had)."""
    start, cpu = time.perf_counter(), time.thread_time()
    out = fn()
    return out, time.perf_counter() - start, time.thread_time() - cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=2 * kernel.LANES,
                    help="runs per round (default: twice the lanes)")
    ap.add_argument("--episodes", type=int, default=200, help="episodes per run")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timed rounds")
    ap.add_argument("--lanes", type=int, default=kernel.LANES, help="lanes of the new kernel")
    ap.add_argument("--variant", default="faithful")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--baseline", default="ee0337b", help="commit of the old kernel")
    ap.add_argument("--json", type=Path, help="write the results to this file")
    args = ap.parse_args()

    work = Work(args.variant, args.runs, args.episodes, args.seed)
    old = load_baseline(args.baseline)
    start = time.perf_counter()
    work.run_old(old, 1)
    work.run_new(args.lanes, 1)
    compile_s = time.perf_counter() - start
    load_before = os.getloadavg()
    rounds = []
    for i in range(args.rounds):
        # Alternate which kernel goes first, so that a slow spell hits both alike.
        order = ("old", "new") if i % 2 == 0 else ("new", "old")
        res = {}
        for which in order:
            fn = ((lambda: work.run_old(old)) if which == "old"
                  else (lambda: work.run_new(args.lanes)))
            res[which] = timed(fn)
        (a, t_old, c_old), (b, t_new, c_new) = res["old"], res["new"]
        identical = all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        steps = int(a[1].sum(dtype=np.int64))
        rounds.append({"agent_steps": steps, "old_s": t_old, "new_s": t_new,
                       "old_cpu_s": c_old, "new_cpu_s": c_new,
                       "old_steps_per_s": steps / t_old, "new_steps_per_s": steps / t_new,
                       "old_steps_per_cpu_s": steps / c_old, "new_steps_per_cpu_s": steps / c_new,
                       "ratio": t_old / t_new, "ratio_cpu": c_old / c_new,
                       "identical": identical})
        print(f"round {i + 1}: {steps:,} agent-steps  old {steps / t_old / 1e6:6.2f} M/s  "
              f"new {steps / t_new / 1e6:6.2f} M/s  ratio {t_old / t_new:5.2f}  "
              f"(CPU time: {steps / c_old / 1e6:6.2f} / {steps / c_new / 1e6:6.2f} M/s, "
              f"ratio {c_old / c_new:5.2f})  identical {identical}", flush=True)
    load_after = os.getloadavg()

    best_old = max(r["old_steps_per_s"] for r in rounds)
    best_new = max(r["new_steps_per_s"] for r in rounds)
    median_ratio = statistics.median(r["ratio"] for r in rounds)
    best_old_cpu = max(r["old_steps_per_cpu_s"] for r in rounds)
    best_new_cpu = max(r["new_steps_per_cpu_s"] for r in rounds)
    median_ratio_cpu = statistics.median(r["ratio_cpu"] for r in rounds)
    all_identical = all(r["identical"] for r in rounds)
    cpu = cpu_model()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, numba {numba.__version__}, "
          f"numpy {np.__version__}, Python {platform.python_version()}")
    print(f"load average before/after: {load_before[0]:.2f} / {load_after[0]:.2f}")
    print(f"old kernel ({args.baseline}), 1 thread : {best_old / 1e6:6.2f} M agent-steps/s "
          f"(best of {args.rounds})")
    print(f"new kernel ({args.lanes} lanes), 1 thread: {best_new / 1e6:6.2f} M agent-steps/s "
          f"(best of {args.rounds})")
    print(f"ratio new/old: {best_new / best_old:.2f} (best rates), "
          f"{median_ratio:.2f} (median of rounds)")
    print(f"per CPU-second of the thread: old {best_old_cpu / 1e6:.2f}, new "
          f"{best_new_cpu / 1e6:.2f} M agent-steps/s, ratio {best_new_cpu / best_old_cpu:.2f} "
          f"(best rates), {median_ratio_cpu:.2f} (median of rounds)")
    print(f"results identical in every round: {all_identical}")
    minutes = FULL_FAITHFUL_STEPS / best_new / 60.0
    print(f"extrapolated: full faithful experiment ({FULL_FAITHFUL_STEPS / 1e9:.1f} G "
          f"agent-steps) on one thread of this machine ~ {minutes:.0f} min")
    if args.json:
        args.json.write_text(json.dumps({
            "code_version": code_version(),
            "config": {"variant": args.variant, "runs": args.runs, "episodes": args.episodes,
                       "rounds": args.rounds, "lanes": args.lanes, "seed": args.seed,
                       "baseline": args.baseline, "threads": 1},
            "machine": {"cpu": cpu, "cpus": os.cpu_count(), "numba": numba.__version__,
                        "numpy": np.__version__, "python": platform.python_version(),
                        "load_before": load_before, "load_after": load_after},
            "compile_s": compile_s,
            "rounds": rounds,
            "best_old_steps_per_s": best_old, "best_new_steps_per_s": best_new,
            "ratio_best": best_new / best_old, "ratio_median": median_ratio,
            "best_old_steps_per_cpu_s": best_old_cpu, "best_new_steps_per_cpu_s": best_new_cpu,
            "ratio_cpu_best": best_new_cpu / best_old_cpu, "ratio_cpu_median": median_ratio_cpu,
            "identical": all_identical,
            "extrapolated_full_faithful_min_one_thread": minutes,
        }, indent=2) + "\n")
    if not all_identical:
        print("(the old kernel calls the C library's exp, atan2, ...; the new one "
              "portable_math, so their last bits differ)")


if __name__ == "__main__":
    main()
