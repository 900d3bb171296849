"""The multi-lane training kernel against its own single-lane path, side by side.

Both do the same work in the same process, one thread each: ``--runs`` seeded OLPOMDP runs
of ``--episodes`` episodes of the faithful set-up (the paper's Algorithm 1; its episodes
mostly run to the 500-step time-out), betas cycling through 0.95, 0.96, 0.97 and seeds from
``runner.run_seed`` as in ``garbi-train``. The single-lane path is ``kernel.run_batch`` with
``lanes=1``: the runs one after the other, each with the arithmetic of the single-run
kernel the lanes replaced (a lane's arithmetic is the single run's, operation by
operation). The multi-lane call runs them in ``--lanes`` SIMD lanes. The two are timed in
alternation, ``--rounds`` times, and every round checks that both gave the same returns,
steps, successes and final weights, bit for bit. (The figure against the old single-run
kernel itself, commit ee0337b, is kept in docs/performance.md as measured then; the bench no
longer needs git history.)

Machine speeds differ by 2.5x here and the machine is shared, so the ratio measured in one
run is the figure that counts; the bench prints the best rate of each path, the ratio of
the best rates and the median of the per-round ratios, with the CPU model and numba
version, and writes them with the configuration as JSON with ``--json FILE``.

Run:  .venv/bin/python -m bench.kernel_speed [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import argparse
import json
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np

from garbi_hil.provenance import code_version
from garbi_hil.train import kernel, runner
from garbi_hil.train.variants import get_variant

FULL_FAITHFUL_STEPS = 10.8e9
"""Agent-steps of the full faithful experiment (3 betas x 100 runs x 100,000 episodes),
measured: docs/performance.md."""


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

    def run(self, lanes: int, episodes: int | None = None):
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
    ap.add_argument("--lanes", type=int, default=kernel.LANES, help="lanes of the multi-lane call")
    ap.add_argument("--variant", default="faithful")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--json", type=Path, help="write the results to this file")
    args = ap.parse_args()

    work = Work(args.variant, args.runs, args.episodes, args.seed)
    start = time.perf_counter()
    work.run(1, 1)
    work.run(args.lanes, 1)
    compile_s = time.perf_counter() - start
    load_before = os.getloadavg()
    rounds = []
    for i in range(args.rounds):
        # Alternate which kernel goes first, so that a slow spell hits both alike.
        order = ("single", "lanes") if i % 2 == 0 else ("lanes", "single")
        res = {}
        for which in order:
            n = 1 if which == "single" else args.lanes
            res[which] = timed(lambda n=n: work.run(n))
        (a, t_single, c_single), (b, t_lanes, c_lanes) = res["single"], res["lanes"]
        identical = all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        steps = int(a[1].sum(dtype=np.int64))
        rounds.append({"agent_steps": steps, "single_s": t_single, "lanes_s": t_lanes,
                       "single_cpu_s": c_single, "lanes_cpu_s": c_lanes,
                       "single_steps_per_s": steps / t_single,
                       "lanes_steps_per_s": steps / t_lanes,
                       "single_steps_per_cpu_s": steps / c_single,
                       "lanes_steps_per_cpu_s": steps / c_lanes,
                       "ratio": t_single / t_lanes, "ratio_cpu": c_single / c_lanes,
                       "identical": identical})
        print(f"round {i + 1}: {steps:,} agent-steps  single {steps / t_single / 1e6:6.2f} M/s  "
              f"lanes {steps / t_lanes / 1e6:6.2f} M/s  ratio {t_single / t_lanes:5.2f}  "
              f"(CPU time: {steps / c_single / 1e6:6.2f} / {steps / c_lanes / 1e6:6.2f} M/s, "
              f"ratio {c_single / c_lanes:5.2f})  identical {identical}", flush=True)
    load_after = os.getloadavg()

    best_single = max(r["single_steps_per_s"] for r in rounds)
    best_lanes = max(r["lanes_steps_per_s"] for r in rounds)
    median_ratio = statistics.median(r["ratio"] for r in rounds)
    best_single_cpu = max(r["single_steps_per_cpu_s"] for r in rounds)
    best_lanes_cpu = max(r["lanes_steps_per_cpu_s"] for r in rounds)
    median_ratio_cpu = statistics.median(r["ratio_cpu"] for r in rounds)
    all_identical = all(r["identical"] for r in rounds)
    cpu = cpu_model()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, numba {numba.__version__}, "
          f"numpy {np.__version__}, Python {platform.python_version()}")
    print(f"load average before/after: {load_before[0]:.2f} / {load_after[0]:.2f}")
    print(f"single lane, 1 thread  : {best_single / 1e6:6.2f} M agent-steps/s "
          f"(best of {args.rounds})")
    print(f"{args.lanes} lanes, 1 thread     : {best_lanes / 1e6:6.2f} M agent-steps/s "
          f"(best of {args.rounds})")
    print(f"ratio lanes/single: {best_lanes / best_single:.2f} (best rates), "
          f"{median_ratio:.2f} (median of rounds)")
    print(f"per CPU-second of the thread: single {best_single_cpu / 1e6:.2f}, lanes "
          f"{best_lanes_cpu / 1e6:.2f} M agent-steps/s, ratio "
          f"{best_lanes_cpu / best_single_cpu:.2f} "
          f"(best rates), {median_ratio_cpu:.2f} (median of rounds)")
    print(f"results identical in every round: {all_identical}")
    minutes = FULL_FAITHFUL_STEPS / best_lanes / 60.0
    print(f"extrapolated: full faithful experiment ({FULL_FAITHFUL_STEPS / 1e9:.1f} G "
          f"agent-steps) on one thread of this machine ~ {minutes:.0f} min")
    if args.json:
        args.json.write_text(json.dumps({
            "code_version": code_version(),
            "config": {"variant": args.variant, "runs": args.runs, "episodes": args.episodes,
                       "rounds": args.rounds, "lanes": args.lanes, "seed": args.seed,
                       "baseline": "lanes=1", "threads": 1},
            "machine": {"cpu": cpu, "cpus": os.cpu_count(), "numba": numba.__version__,
                        "numpy": np.__version__, "python": platform.python_version(),
                        "load_before": load_before, "load_after": load_after},
            "compile_s": compile_s,
            "rounds": rounds,
            "best_single_steps_per_s": best_single, "best_lanes_steps_per_s": best_lanes,
            "ratio_best": best_lanes / best_single, "ratio_median": median_ratio,
            "best_single_steps_per_cpu_s": best_single_cpu,
            "best_lanes_steps_per_cpu_s": best_lanes_cpu,
            "ratio_cpu_best": best_lanes_cpu / best_single_cpu,
            "ratio_cpu_median": median_ratio_cpu,
            "identical": all_identical,
            "extrapolated_full_faithful_min_one_thread": minutes,
        }, indent=2) + "\n")
    if not all_identical:
        sys.exit(1)


if __name__ == "__main__":
    main()
