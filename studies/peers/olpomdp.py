"""OLPOMDP on the peers' axes: return against env-steps and wall time, same evaluation.

The committed Fig. 8 curves count episodes, and their returns are the training episodes'
own. To put OLPOMDP beside ``studies.peers.run`` honestly, this reruns the first ``--seeds``
runs of each variant (garbi-train's seeds ``run_seed(0, r)``, beta = 0.95) in the compiled
kernel to each checkpoint of ``--checkpoints`` episodes, each checkpoint a fresh run from
the start (the kernel's runs are deterministic, so the run to n episodes is the prefix of
the run to m > n). That gives, exactly, the env-steps (the sum of the episodes' steps),
the wall and CPU time of one single-lane run to that point, and its weights, which are
evaluated with garbi-eval's evaluation (1,000 episodes, seed 12345) twice: sampled
(garbi-eval's default) and greedy (the protocol the SB3 peers get).

    .venv/bin/python -m studies.peers.olpomdp --out docs/results/peers/olpomdp.csv
    .venv/bin/python -m studies.peers.olpomdp --variants entropy \\
        --checkpoints 0 10000 100000 200000 400000 800000 1600000 \\
        --label "to 1.6 M episodes" --out runs/peers-olpomdp/olpomdp-long.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from garbi_hil.provenance import code_version
from garbi_hil.train import runner
from garbi_hil.train.evaluate import evaluate_policy
from garbi_hil.train.variants import VARIANTS

CHECKPOINTS = (0, 100, 300, 1000, 3000, 10000, 20000, 50000, 100000)
FAITHFUL_MAX = 20000
"""The faithful runs stay near -450 (docs/results/curve-faithful.csv) at ~500 steps an
episode; past this many episodes they cost minutes of a shared machine and show nothing."""
FIELDS = ("variant", "run", "seed", "episodes", "env_steps", "train_wall_s", "train_cpu_s",
          "train_mean_return_last", "eval_sampled_return", "eval_sampled_success",
          "eval_greedy_return", "eval_greedy_success", "code_version")


def evaluate_theta(variant, theta, greedy: bool) -> dict:
    from garbi_hil.policy_file import Policy
    policy = Policy(theta=theta, shape=variant.policy.shape,
                    obs_scale=tuple(variant.policy.obs_scale), actions=variant.params.actions,
                    metadata={})
    return evaluate_policy(policy, 1000, 12345, greedy=greedy)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", type=int, default=5, help="runs per variant [%(default)s]")
    p.add_argument("--checkpoints", nargs="+", type=int, default=list(CHECKPOINTS))
    p.add_argument("--label", default="",
                   help="added to the variant's name in the CSV, e.g. 'to 1.6 M episodes' "
                        "for a longer budget plotted beside the default one")
    p.add_argument("--out", type=Path, required=True, help="CSV to write")
    args = p.parse_args(argv)
    rows = []
    version = code_version()
    for name in args.variants:
        variant = VARIANTS[name]
        learner = runner._with_beta(variant.learner, 0.95)
        cps = [c for c in args.checkpoints if name != "faithful" or c <= FAITHFUL_MAX]
        for r in range(args.seeds):
            seed = runner.run_seed(0, r)
            for n in cps:
                wall, cpu = time.perf_counter(), time.process_time()
                if n:
                    returns, steps, _, theta = runner.one_run(seed, n, variant.params, learner,
                                                              variant.policy)
                else:
                    from garbi_hil.core.sim import LegacyUniforms
                    from garbi_hil.core.training import initial_theta
                    returns, steps = np.zeros(0), np.zeros(0)
                    theta = initial_theta(LegacyUniforms(seed), variant.policy)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                sampled = evaluate_theta(variant, theta, False)
                greedy = evaluate_theta(variant, theta, True)
                row = {"variant": f"{name} {args.label}".strip(), "run": r, "seed": seed,
                       "episodes": n,
                       "env_steps": int(np.sum(steps, dtype=np.int64)),
                       "train_wall_s": round(wall, 3), "train_cpu_s": round(cpu, 3),
                       "train_mean_return_last": (round(float(np.mean(returns[-40:])), 3)
                                                  if n else ""),
                       "eval_sampled_return": round(sampled["mean_return"], 3),
                       "eval_sampled_success": sampled["success_rate"],
                       "eval_greedy_return": round(greedy["mean_return"], 3),
                       "eval_greedy_success": greedy["success_rate"], "code_version": version}
                rows.append(row)
                print(", ".join(f"{k} {row[k]}" for k in FIELDS[:-1]), flush=True)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                with args.out.open("w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=FIELDS)
                    w.writeheader()
                    w.writerows(rows)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
