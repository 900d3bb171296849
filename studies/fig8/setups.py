"""The convergence study behind docs/study.md: what makes OLPOMDP learn this task.

Every set-up runs the same seeded runs (common random numbers) for beta 0.95 and 0.97 and
reports the mean and median over runs of the last 1,000 episodes' return, how many runs
collapsed (final return below -300) and how many reached the paper's level (above -50).

    python -m studies.fig8.setups --runs 16 --episodes 30000 --out docs/results/study
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from garbi_hil.core.olpomdp import OlpomdpConfig
from garbi_hil.core.params import GarbiParams, TaskParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.provenance import code_version, environment
from garbi_hil.train import runner
from garbi_hil.train.variants import get_variant, with_overrides


@dataclass(frozen=True)
class SetUp:
    name: str
    within_paper: bool
    """True when it only fixes things the paper leaves open."""
    learner: OlpomdpConfig = field(default_factory=OlpomdpConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    params: GarbiParams = field(default_factory=GarbiParams)

    @classmethod
    def of(cls, name: str, within_paper: bool, variant: str, **overrides) -> SetUp:
        """A set-up named ``name``: the variant ``variant`` of ``garbi_hil.train.variants``
        with ``with_overrides(**overrides)`` and an optional ``params``."""
        params = overrides.pop("params", None)
        v = with_overrides(get_variant(variant), **overrides)
        return cls(name, within_paper, v.learner, v.policy, params or v.params)


LOST_COSTS_EDGE = GarbiParams(task=TaskParams(reward_lost=-20.0))
LOST_FAR = GarbiParams(task=TaskParams(lost_fx_far=True))

SET_UPS = (
    SetUp.of("faithful (Algorithm 1, pinned defaults)", True, "faithful"),
    SetUp.of("faithful + average-reward baseline", False, "faithful", baseline_rate=1e-3),
    SetUp.of("faithful + lost target costs -20", False, "faithful", params=LOST_COSTS_EDGE),
    SetUp.of("faithful + entropy 1.0", False, "faithful", entropy_weight=1.0),
    SetUp.of("trace reset", True, "faithful", reset_trace=True),
    SetUp.of("trace reset + average-reward baseline", False, "faithful", reset_trace=True,
             baseline_rate=1e-3),
    SetUp.of("trace reset + lost f_x reported as far (1)", True, "faithful", reset_trace=True,
             params=LOST_FAR),
    SetUp.of("trace reset + inputs x(3,3,1,1)", True, "faithful", reset_trace=True,
             obs_scale=(3, 3, 1, 1)),
    SetUp.of("trace reset + inputs x(6,3,1,1)", True, "faithful", reset_trace=True,
             obs_scale=(6, 3, 1, 1)),
    SetUp.of("open-choices: trace reset + inputs x(3,3,1,1) + init +-0.02", True,
             "open-choices"),
    SetUp.of("trace reset + entropy 0.3 (raw inputs)", False, "faithful", reset_trace=True,
             entropy_weight=0.3),
    SetUp.of("open-choices + entropy 0.3 (shipped)", False, "entropy"),
    SetUp.of("open-choices + entropy 1.0", False, "open-choices", entropy_weight=1.0),
    SetUp.of("open-choices + entropy 3.0", False, "open-choices", entropy_weight=3.0),
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=30_000)
    ap.add_argument("--beta", type=float, nargs="+", default=[0.95, 0.97])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--only", type=int, nargs="*", help="indices of set-ups to run")
    ap.add_argument("--out", type=Path, default=Path("docs/results/study"))
    args = ap.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    version = code_version()
    rows = []
    chosen = [SET_UPS[i] for i in args.only] if args.only else list(SET_UPS)
    for setup in chosen:
        start = time.perf_counter()
        exp = runner.run_experiment(args.beta, args.runs, args.episodes, args.seed,
                                    setup.params, setup.learner, setup.policy, jobs=args.jobs)
        for bi, beta in enumerate(exp.betas):
            final = exp.returns[bi, :, -1000:].astype(np.float64).mean(axis=1)
            curve = runner.binned(exp.returns[bi], args.episodes // 10).mean(axis=0)
            row = {"set_up": setup.name, "within_paper": setup.within_paper, "beta": beta,
                   "final_mean": round(float(final.mean()), 1),
                   "final_median": round(float(np.median(final)), 1),
                   "final_best_run": round(float(final.max()), 1),
                   "runs_collapsed": int((final < -300).sum()),
                   "runs_at_paper_level": int((final > -50).sum()),
                   "curve_tenths": " ".join(str(int(round(v))) for v in curve)}
            rows.append(row)
            print(json.dumps(row), flush=True)
        print(f"  ({time.perf_counter() - start:.0f} s)", flush=True)
    with (args.out.with_suffix(".csv")).open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    argv = sys.argv[1:] if argv is None else list(argv)
    meta = {"command": "python -m studies.fig8.setups " + " ".join(argv), "argv": argv,
            "code_version": version, "environment": environment(),
            "runs": args.runs, "episodes": args.episodes, "betas": args.beta,
            "seed": args.seed, "set_ups": [{**asdict(s)} for s in chosen]}
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
