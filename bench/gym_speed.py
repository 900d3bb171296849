"""GarbiTargetReaching-v0's step rate, side by side: the plain wrapper over the pure core,
the compiled single environment, and the compiled vector environment.

Each contender steps with the same pre-drawn uniform random actions, resetting at the end
of each episode (the vector env autoresets itself), for about ``--seconds`` a round; the
rounds alternate between contenders, ``--rounds`` times, so a change of machine load
falls on all of them. The machine is shared (and at times oversubscribed several times
over), so each rate is measured two ways: steps per wall-clock second and steps per
second of the process's own CPU time, which the other processes do not change. The bench
prints each contender's best rates over the rounds and their ratios to the pure core's
best, and writes them as JSON with ``--json FILE``; the CPU-time ratio is the headline.

Run:  .venv/bin/python -m bench.gym_speed [--json docs/results/bench/gym_speed.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from garbi_hil.gym import GarbiTargetReachingEnv, GarbiTargetReachingVectorEnv
from garbi_hil.gym.reference import CoreTargetReachingEnv
from garbi_hil.provenance import write_result


def single_rate(env, actions: np.ndarray, seconds: float) -> float:
    env.reset(seed=0)
    n, i, start, cpu = 0, 0, time.perf_counter(), time.process_time()
    while True:
        for _ in range(200):
            _, _, term, trunc, _ = env.step(int(actions[i]))
            i = (i + 1) % len(actions)
            if term or trunc:
                env.reset()
        n += 200
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed, n / max(time.process_time() - cpu, 1e-9)


def vector_rate(env, actions: np.ndarray, seconds: float) -> float:
    env.reset(seed=0)
    rows = actions.reshape(-1, env.num_envs)
    n, i, start, cpu = 0, 0, time.perf_counter(), time.process_time()
    while True:
        for _ in range(20):
            env.step(rows[i])
            i = (i + 1) % len(rows)
        n += 20 * env.num_envs
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed, n / max(time.process_time() - cpu, 1e-9)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=2.0, help="per contender and round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--lanes", type=int, default=256, help="vector env size [%(default)s]")
    p.add_argument("--json", type=Path, help="write the result record here")
    args = p.parse_args(argv)
    actions = np.random.default_rng(0).integers(0, 4, args.lanes * 400).astype(np.int64)
    contenders = {
        "pure-core wrapper": lambda: single_rate(CoreTargetReachingEnv(), actions,
                                                 args.seconds),
        "compiled single env": lambda: single_rate(GarbiTargetReachingEnv(), actions,
                                                   args.seconds),
        f"vector env ({args.lanes} lanes)": lambda: vector_rate(
            GarbiTargetReachingVectorEnv(args.lanes), actions, args.seconds),
    }
    # load the numba cache (or compile) outside the timing
    single_rate(GarbiTargetReachingEnv(), actions, 0.05)
    vector_rate(GarbiTargetReachingVectorEnv(args.lanes), actions, 0.05)
    rates: dict[str, list[tuple[float, float]]] = {name: [] for name in contenders}
    for r in range(args.rounds):
        for name, run in contenders.items():
            rates[name].append(run())
        print(f"round {r + 1}: " + ", ".join(f"{n} {v[-1][0]:,.0f}/s wall, {v[-1][1]:,.0f}/s "
                                             "CPU" for n, v in rates.items()), flush=True)
    base_wall = max(w for w, _ in rates["pure-core wrapper"])
    base_cpu = max(c for _, c in rates["pure-core wrapper"])
    results, figures = {}, []
    for name, values in rates.items():
        wall, cpu = max(w for w, _ in values), max(c for _, c in values)
        results[name] = {"best_steps_per_wall_s": round(wall),
                         "best_steps_per_cpu_s": round(cpu),
                         "rounds_wall": [round(w) for w, _ in values],
                         "rounds_cpu": [round(c) for _, c in values],
                         "ratio_to_pure_core_wall": round(wall / base_wall, 1),
                         "ratio_to_pure_core_cpu": round(cpu / base_cpu, 1)}
        print(f"{name:>24}: {cpu:>10,.0f} steps/CPU-s ({cpu / base_cpu:6.1f}x), "
              f"{wall:>10,.0f} steps/wall-s ({wall / base_wall:6.1f}x the pure core)")
        figures.append({"figure": f"GarbiTargetReaching-v0 steps per CPU-second, {name}",
                        "value": f"{cpu:,.0f} ({cpu / base_cpu:.1f}x pure core; wall "
                                 f"{wall:,.0f}/s, {wall / base_wall:.1f}x)",
                        "target": "" if name == "pure-core wrapper" else ">= 20x pure core"})
    if args.json:
        write_result(args.json, "gym_speed", argv if argv is not None else sys.argv[1:],
                     {"contenders": results, "seconds": args.seconds, "rounds": args.rounds,
                      "lanes": args.lanes, "actions": "uniform random, seed 0"}, figures,
                     indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
