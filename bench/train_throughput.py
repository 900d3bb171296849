"""Agent-steps per second of the fast trainer: one core, all cores, and the pure core.

One agent-step = observe, policy forward, sample, gradient + trace update, weight update and
0.1 s of physics (10 sub-steps). The kernel runs many runs at once in SIMD lanes, so "one
core" is a batch of runs on one thread (what garbi-train does on each core); a single run
alone (one lane, as garbi-eval uses it) is shown too. For the comparison with the kernel
before the lanes, see bench/kernel_speed.py. Run:  .venv/bin/python -m bench.train_throughput
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import numpy as np

from garbi_hil.core import training
from garbi_hil.core.olpomdp import OlpomdpConfig
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.provenance import code_version
from garbi_hil.train import kernel, runner


def kernel_one_lane(episodes: int, repeats: int) -> float:
    params, learner, policy = GarbiParams(), OlpomdpConfig(), PolicyConfig()
    runner.warm_up()
    best = 0.0
    for r in range(repeats):
        start = time.perf_counter()
        _, steps, _, _ = runner.one_run(100 + r, episodes, params, learner, policy)
        elapsed = time.perf_counter() - start
        best = max(best, steps.sum(dtype=np.int64) / elapsed)
    return best


def kernel_parallel(runs: int, episodes: int, jobs: int, repeats: int = 1) -> float:
    params, learner, policy = GarbiParams(), OlpomdpConfig(), PolicyConfig()
    best = 0.0
    for r in range(repeats):
        exp = runner.run_experiment((0.95,), runs, episodes, 7 + r, params, learner, policy,
                                    jobs=jobs)
        best = max(best, exp.total_steps / exp.wall_time_s)
    return best


def pure_python(episodes: int) -> float:
    params, learner, policy = GarbiParams(), OlpomdpConfig(), PolicyConfig()
    start = time.perf_counter()
    result = training.train_run(3, episodes, params, learner, policy)
    return result.steps.sum() / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2_000, help="episodes per kernel run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--python-episodes", type=int, default=20)
    ap.add_argument("--json", action="store_true", help="also print one JSON line")
    args = ap.parse_args()
    jobs = runner.available_jobs(0)
    runs = 2 * kernel.LANES
    runner.warm_up()
    single = kernel_parallel(runs, args.episodes, 1, args.repeats)
    parallel = kernel_parallel(runs * jobs, args.episodes, jobs, args.repeats)
    lane = kernel_one_lane(args.episodes, args.repeats)
    python = pure_python(args.python_episodes)
    print(f"kernel, {runs} runs on 1 core     : {single / 1e6:8.2f} M agent-steps/s (best of "
          f"{args.repeats})")
    print(f"kernel, {runs * jobs} runs on {jobs} cores    : {parallel / 1e6:8.2f} M agent-steps/s "
          f"({parallel / single:.2f}x one core)")
    print(f"kernel, 1 run alone (1 lane) : {lane / 1e6:8.2f} M agent-steps/s")
    print(f"pure-Python core             : {python / 1e3:8.2f} k agent-steps/s")
    print(f"kernel / pure Python         : {single / python:8.0f}x")
    if args.json:
        print(json.dumps({"code_version": code_version(), "single_core_steps_per_s": single,
                          "all_cores_steps_per_s": parallel, "cores": jobs,
                          "one_lane_steps_per_s": lane, "lanes": kernel.LANES,
                          "python_steps_per_s": python, "ratio": single / python}))


if __name__ == "__main__":
    main()
