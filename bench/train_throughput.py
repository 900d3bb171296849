"""Agent-steps per second of the fast trainer: one core, all cores, and the pure core.

One agent-step = observe, policy forward, sample, gradient + trace update, weight update and
0.1 s of physics (10 sub-steps). The kernel runs many runs at once in SIMD lanes, so "one
core" is a batch of runs on one thread (what garbi-train does on each core); a single run
alone (one lane, as garbi-eval uses it) is shown too. For the comparison with the kernel
before the lanes, see bench/kernel_speed.py. With ``--compile`` it also times the kernel's
compilation in a fresh interpreter with an empty numba cache (what a first ``garbi-train``
on a new machine pays once), and the start after it, from the cache.

    .venv/bin/python -m bench.train_throughput [--compile] [--json FILE]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import numpy as np

from garbi_hil.core import training
from garbi_hil.core.olpomdp import OlpomdpConfig
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.io.provenance import write_result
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


def compile_seconds() -> tuple[float, float]:
    """(cold, cached) wall seconds of ``runner.warm_up()`` in a fresh interpreter: first with
    an empty numba cache, then again on the cache the first one wrote."""
    probe = ("import time; t = time.perf_counter(); from garbi_hil.train import runner; "
             "runner.warm_up(); print(time.perf_counter() - t)")
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = [float(subprocess.run([sys.executable, "-c", probe], env=env, check=True,
                                      capture_output=True, text=True).stdout.split()[-1])
                 for _ in range(2)]
    return times[0], times[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2_000, help="episodes per kernel run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--python-episodes", type=int, default=20)
    ap.add_argument("--compile", action="store_true",
                    help="also time the kernel's compilation with an empty cache")
    ap.add_argument("--json", metavar="FILE", help="write the figures as a result file")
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
    compiled = compile_seconds() if args.compile else None
    if compiled:
        print(f"compile, empty cache / cached : {compiled[0]:.1f} s / {compiled[1]:.1f} s")
    if args.json:
        figures = [
            {"figure": f"trainer agent-steps/s, one core ({runs} runs in {kernel.LANES} lanes)",
             "value": f"{single / 1e6:.2f} M/s ({single / python:.0f}x the pure-Python core)",
             "target": ">= 4 M/s per core"},
            {"figure": f"trainer agent-steps/s, {jobs} cores",
             "value": f"{parallel / 1e6:.2f} M/s ({parallel / single:.2f}x one core)"},
            {"figure": "trainer agent-steps/s, one run alone (one lane)",
             "value": f"{lane / 1e6:.2f} M/s"},
            {"figure": "pure-Python core agent-steps/s", "value": f"{python / 1e3:.2f} k/s"}]
        if compiled:
            figures.append({"figure": "kernel compile, empty numba cache / from the cache",
                            "value": f"{compiled[0]:.1f} s / {compiled[1]:.1f} s wall"})
        write_result(args.json, "train_throughput", sys.argv[1:],
                     {"single_core_steps_per_s": single, "all_cores_steps_per_s": parallel,
                      "cores": jobs, "one_lane_steps_per_s": lane, "lanes": kernel.LANES,
                      "python_steps_per_s": python, "ratio": single / python,
                      "compile_s": compiled}, figures)

if __name__ == "__main__":
    main()
