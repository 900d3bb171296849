"""η, the average reward per step that the never-reset OLPOMDP trace follows, with its
standard error, over many episodes of one stream (issue 19 §1, item 3).

η is a ratio of two sums over episodes (reward over steps), so its standard error is the
delta method's: the standard deviation over episodes of (R_e − η T_e) / mean(T), over √n.

    python -m studies.protocol.eta --episodes 100000 --objective docs/results/objective.json \\
        --out docs/results/protocol/eta.json
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from garbi_hil.cli_common import OneLineParser
from garbi_hil.core.params import GarbiParams
from garbi_hil.provenance import write_result
from garbi_hil.train import fastmodel
from garbi_hil.train.evaluate import hand_rule_action
from studies.optimum.objective import core_stream
from studies.protocol.run import contenders

STREAM_SEED = 12345
"""garbi-eval's evaluation stream: resets and actions drawn from one generator."""


def eta_with_se(returns: np.ndarray, steps: np.ndarray) -> tuple[float, float]:
    """η = ΣR / ΣT and the delta method's standard error over episodes."""
    steps = steps.astype(float)
    eta = float(returns.sum() / steps.sum())
    z = (returns - eta * steps) / steps.mean()
    return eta, float(z.std(ddof=1) / math.sqrt(len(returns)))


def episode_totals(rewards: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.add.reduceat(rewards, offsets[:-1]), np.diff(offsets)


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog="studies.protocol.eta", description=__doc__)
    ap.add_argument("--episodes", type=int, default=100_000)
    ap.add_argument("--objective", type=Path, help="trained runs of an objective JSON")
    ap.add_argument("--out", type=Path, required=True, help="JSON result file")
    args = ap.parse_args(argv)
    if args.episodes < 2:
        ap.error("--episodes must be >= 2")
    rows = {}
    params = GarbiParams()
    stream = core_stream(params, lambda o: hand_rule_action(o, params), STREAM_SEED,
                         args.episodes)
    rows["hand rule"] = eta_with_se(*episode_totals(stream.rewards, stream.offsets))
    for c in contenders(True, False, [], args.objective):
        rewards, offsets = fastmodel.run_rollouts(c.params, c.obs_scale, c.theta, STREAM_SEED,
                                                  args.episodes, fastmodel.MODE_SAMPLE)
        rows[c.label] = eta_with_se(*episode_totals(rewards, offsets))
    groups: dict[str, list[float]] = {}
    for label, (eta, _) in rows.items():
        if " run " in label:
            groups.setdefault(label.rsplit(" run ", 1)[0], []).append(eta)
    results = {"stream_seed": STREAM_SEED, "episodes": args.episodes,
               "eta": {k: {"eta": e, "se": s} for k, (e, s) in rows.items()},
               "group_mean_eta": {g: float(np.mean(v)) for g, v in groups.items()}}
    write_result(args.out, "eta", list(argv or sys.argv[1:]), results, figures=[],
                 module="studies.protocol.eta")
    for label, (eta, se) in rows.items():
        print(f"{label:45s} eta {eta:8.4f} +- {se:.4f}")
    for g, v in results["group_mean_eta"].items():
        print(f"{g + ' (mean of runs)':45s} eta {v:8.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
