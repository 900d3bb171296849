"""garbi-eval: success rate, mean return and steps of a policy file in the fast simulator,
plus a Fig. 9 style plot of its paths to fixed targets.

    garbi-eval policies/garbi_target_reaching.npz --episodes 1000 --out runs/eval
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from garbi_hil.cli_common import (
    EXIT_OK,
    OneLineParser,
    exit_code,
    fail,
    positive_int,
    prepare_out,
)
from garbi_hil.errors import GarbiError
from garbi_hil.io.policy_file import load_policy, shipped_policy_path
from garbi_hil.io.provenance import code_version
from garbi_hil.train.evaluate import (
    evaluate_hand_rule,
    evaluate_policy,
    fig9_episodes,
    goal_window,
)
from garbi_hil.view.plots import trajectories

PROG = "garbi-eval"


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("policy", nargs="?", type=Path, default=None,
                   help="policy .npz [the shipped policies/garbi_target_reaching.npz]")
    p.add_argument("--episodes", type=positive_int, default=1000,
                   help="random episodes to evaluate [%(default)s]")
    p.add_argument("--seed", type=int, default=12345, help="evaluation seed [%(default)s]")
    p.add_argument("--hand-rule", action="store_true",
                   help="evaluate docs/task.md's hand-written rule instead of a policy (baseline)")
    p.add_argument("--greedy", action="store_true",
                   help="take the most probable action instead of sampling")
    p.add_argument("--out", type=Path, default=Path("runs/eval"),
                   help="where eval.json and fig9.png go [%(default)s]")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.hand_rule:
        stats = evaluate_hand_rule(args.episodes, args.seed)
        print(f"hand-written rule: success {100 * stats['success_rate']:.1f} %, mean return "
              f"{stats['mean_return']:.1f}, mean steps {stats['mean_steps']:.1f} over "
              f"{stats['episodes']} episodes (seed {args.seed})")
        return EXIT_OK
    try:
        path = args.policy or shipped_policy_path()
        policy = load_policy(path)
        prepare_out(args.out)
        stats = evaluate_policy(policy, args.episodes, args.seed, args.greedy)
        paths = fig9_episodes(policy, greedy=args.greedy)
        trajectories(args.out / "fig9.png", paths,
                     f"{path.name}: paths to fixed targets "
                     f"({'greedy' if args.greedy else 'sampled'} actions)", goal_window())
        record = {"policy": str(path), "code_version": code_version(),
                  "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                  "evaluation": stats,
                  "fixed_targets": [{k: p[k] for k in ("label", "return", "steps", "success")}
                                    for p in paths]}
        (args.out / "eval.json").write_text(json.dumps(record, indent=2) + "\n")
    except GarbiError as exc:  # a policy file refused, or a CommandError
        return fail(PROG, str(exc), exit_code(exc))
    lo, hi = stats["success_rate_ci95"]
    print(f"{path}: success {100 * stats['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"
          f", mean return {stats['mean_return']:.1f}, mean steps {stats['mean_steps']:.1f} over "
          f"{stats['episodes']} episodes (seed {args.seed}); wrote {args.out}/eval.json, "
          f"{args.out}/fig9.png")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
