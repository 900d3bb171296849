"""Light tuning of the value-function learners: a few step sizes on a few short runs.

Each configuration is one ``garbi-train`` call (in-process) with ``--runs`` runs x
``--episodes`` episodes at beta 0.95 on the open-choices set-up; the table reports the
final return (last 1,000 episodes, mean over runs), success, and episodes to -50.

    nice -n 10 python -m studies.learners.tune --runs 4 --episodes 20000 \\
        --out runs/learners/tune --json docs/results/learners/tune.json
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

from garbi_hil.provenance import write_result
from garbi_hil.train import cli

GRID: dict[str, list[list[str]]] = {
    "sarsa": [["--q-alpha", a, "--epsilon", e] for a in ("0.05", "0.1", "0.3")
              for e in ("0.01", "0.05")],
    "actor-critic": [["--alpha", a, "--critic-alpha", c] for a in ("1e-4", "1e-3")
                     for c in ("0.02", "0.1", "0.5")],
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=20_000)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--learner", choices=sorted(GRID), nargs="+", default=sorted(GRID))
    ap.add_argument("--out", type=Path, default=Path("runs/learners/tune"),
                    help="the runs' folders (default: runs/learners/tune, ignored by git)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for learner in args.learner:
        for flags in GRID[learner]:
            name = learner + "".join(f"{f.lstrip('-')}={v}," for f, v in zip(flags[::2],
                                                                         flags[1::2],
                                                                         strict=True))
            out = args.out / name.rstrip(",").replace("=", "").replace(",", "_")
            cmd = ["--learner", learner, "--variant", "open-choices", "--runs",
                   str(args.runs), "--episodes", str(args.episodes), "--beta", "0.95",
                   "--jobs", str(args.jobs), "--eval-episodes", "200", "--quiet",
                   "--out", str(out), *flags]
            with contextlib.redirect_stdout(io.StringIO()):
                code = cli.main(cmd)
            if code != 0:
                return code
            s = json.loads((out / "summary.json").read_text())
            b = s["per_beta"]["0.95"]
            row = {"learner": learner, "flags": " ".join(flags),
                   "final_mean_return": round(b["final_mean_return"], 2),
                   "final_std_across_runs": round(b["final_std_across_runs"], 2),
                   "final_success_rate": round(b["final_success_rate"], 4),
                   "episodes_to_minus_50": b["episodes_to_minus_50"],
                   "wall_time_s": s["wall_time_s"], "command": "garbi-train " + " ".join(cmd)}
            rows.append(row)
            print(f"{learner:13s} {row['flags']:32s} final {row['final_mean_return']:8.1f} "
                  f"± {row['final_std_across_runs']:6.1f}  success "
                  f"{100 * row['final_success_rate']:5.1f} %  to -50: "
                  f"{row['episodes_to_minus_50']}  ({row['wall_time_s']:.0f} s)", flush=True)
    if args.json:
        figures = [{"figure": f"{r['learner']} {r['flags']}: final return",
                    "value": r["final_mean_return"], "target": None} for r in rows]
        write_result(args.json, "learners_tune", sys.argv[1:] if argv is None else argv, rows,
                     figures, indent=2, module="studies.learners.tune")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
