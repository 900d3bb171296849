"""Direct policy search with CMA-ES over common random numbers (issue 19 §3).

The 4-3-4 network of the paper, unchanged (so the agent runs the result as it is), searched
by CMA-ES (the `cma` package) on a fixed set of training targets: every candidate is scored
by its mean greedy return on the same ``--train-targets`` starts (common random numbers), so
two candidates differ only by their weights, and the search sees differences of a fraction of
a step. The training targets have their own seed, disjoint from the protocol's planner and
held-out sets, which are used only to report (`studies.protocol.run`).

    python -m studies.policy_search.cmaes --start shipped --evaluations 6000 --out runs/cmaes
    python -m studies.protocol.run --shipped --policy cmaes=runs/cmaes/policy.npz \\
        --baseline shipped --out runs/cmaes/protocol
"""

from __future__ import annotations

import csv
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from garbi_hil.cli_common import OneLineParser, atomic_save, fail
from garbi_hil.core.params import GarbiParams
from garbi_hil.policy_file import (
    Policy,
    PolicyFileError,
    load_policy,
    save_policy,
    shipped_policy_path,
)
from garbi_hil.provenance import code_version, environment, machine
from garbi_hil.train import fastmodel
from garbi_hil.train.evaluate import params_for
from studies.protocol.run import TARGET_SETS, band_starts

PROG = "studies.policy_search.cmaes"
TRAIN_SEED = 31337
"""Seed of the training targets; must differ from every protocol set's."""
assert TRAIN_SEED not in TARGET_SETS.values()
POPULATION = 24
SIGMA0 = 0.05
"""Initial step size from trained weights (their magnitudes are ~0.1 to ~3)."""
SIGMA0_SCRATCH = 0.5


def greedy_returns(params: GarbiParams, obs_scale, theta: np.ndarray,
                   targets: np.ndarray) -> np.ndarray:
    rewards, offsets = fastmodel.run_rollouts(params, obs_scale, theta, 0, len(targets),
                                              fastmodel.MODE_GREEDY, targets=targets)
    return np.add.reduceat(rewards, offsets[:-1])


def objective(params, obs_scale, targets: np.ndarray, band: np.ndarray, band_weight: float):
    """Mean greedy return on the training targets, band starts weighted ``band_weight``
    times (1 = the reset distribution as it is)."""
    weights = np.where(band, band_weight, 1.0)
    weights = weights / weights.sum()

    def score(theta: np.ndarray) -> float:
        return float(greedy_returns(params, obs_scale, theta, targets) @ weights)
    return score


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog=PROG, description=__doc__)
    ap.add_argument("--start", default="shipped",
                    help="'shipped', 'scratch' (zero weights) or a policy file")
    ap.add_argument("--evaluations", type=int, default=6000, help="candidate evaluations")
    ap.add_argument("--popsize", type=int, default=POPULATION)
    ap.add_argument("--sigma", type=float, help="initial step size")
    ap.add_argument("--train-targets", type=int, default=1000)
    ap.add_argument("--band-weight", type=float, default=1.0,
                    help="weight of band starts in the objective (stratification)")
    ap.add_argument("--seed", type=int, default=1, help="CMA-ES's own seed")
    ap.add_argument("--jobs", type=int, default=2, help="threads evaluating candidates")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.evaluations < args.popsize or args.popsize < 4 or args.jobs < 1:
        ap.error("need --popsize >= 4, --evaluations >= --popsize and --jobs >= 1")
    try:
        import cma
    except ImportError:
        return fail(PROG, "needs the 'cma' package: pip install -e '.[studies]'", 2)
    try:
        base = load_policy(shipped_policy_path() if args.start in ("shipped", "scratch")
                           else args.start)
    except (PolicyFileError, OSError) as exc:
        return fail(PROG, str(exc), 2)
    params = params_for(base)
    x0 = np.zeros_like(base.theta) if args.start == "scratch" else base.theta.copy()
    sigma = args.sigma or (SIGMA0_SCRATCH if args.start == "scratch" else SIGMA0)
    targets = fastmodel.common_targets(params, TRAIN_SEED, args.train_targets)
    band = band_starts(targets, params)
    score = objective(params, base.obs_scale, targets, band, args.band_weight)
    args.out.mkdir(parents=True, exist_ok=True)
    es = cma.CMAEvolutionStrategy(x0, sigma, {"popsize": args.popsize, "seed": args.seed,
                                              "verbose": -9})
    best_theta, best_score = x0.copy(), score(x0)
    start_score = best_score
    cpu0, wall0 = time.process_time(), time.perf_counter()
    history = []
    with ThreadPoolExecutor(args.jobs) as pool:
        while es.countevals < args.evaluations:
            xs = es.ask()
            scores = list(pool.map(score, xs))
            es.tell(xs, [-s for s in scores])
            i = int(np.argmax(scores))
            if scores[i] > best_score:
                best_score, best_theta = scores[i], np.array(xs[i])
            history.append({"generation": es.countiter, "evaluations": es.countevals,
                            "best_so_far": best_score, "population_mean": float(np.mean(scores)),
                            "sigma": float(es.sigma), "cpu_s": time.process_time() - cpu0,
                            "wall_s": time.perf_counter() - wall0})
            if es.countiter % 10 == 0:
                print(f"gen {es.countiter:4d} evals {es.countevals:6d} best {best_score:8.3f} "
                      f"mean {np.mean(scores):8.3f} sigma {es.sigma:.4f}", flush=True)
    config = {"start": args.start, "evaluations": args.evaluations, "popsize": args.popsize,
              "sigma0": sigma, "train_seed": TRAIN_SEED, "train_targets": args.train_targets,
              "band_weight": args.band_weight, "cma_seed": args.seed, "objective":
              "mean greedy return on the training targets (common random numbers)",
              "cma_version": cma.__version__}
    run = {"start_score": start_score, "best_score": best_score,
           "cpu_s": time.process_time() - cpu0, "wall_s": time.perf_counter() - wall0}
    policy = Policy(best_theta, base.shape, base.obs_scale, base.actions)
    save_policy(args.out / "policy.npz", policy,
                extra={"training": {"method": "CMA-ES over common random numbers", **config,
                                    **run}})
    with (args.out / "history.csv").open("w", newline="") as handle:
        w = csv.DictWriter(handle, fieldnames=list(history[0]))
        w.writeheader()
        w.writerows(history)
    record = {"command": " ".join([f"python -m {PROG}", *(argv or sys.argv[1:])]),
              "code_version": code_version(), "environment": environment(),
              "machine": machine(), "config": config, "result": run}
    with atomic_save(args.out / "summary.json", "w", durable=False, encoding="utf-8") as f:
        f.write(json.dumps(record, indent=1) + "\n")
    print(f"start {start_score:.3f} -> best {best_score:.3f} on the training targets, "
          f"{run['cpu_s']:.0f} CPU-s; wrote {args.out / 'policy.npz'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
