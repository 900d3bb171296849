"""The peers' figure and table: SB3 PPO and DQN (``studies.peers.run``) beside OLPOMDP
(``studies.peers.olpomdp``), return against env-steps and against wall time.

Reads ``RUNS/curves.csv``, ``RUNS/summary.json`` and the OLPOMDP CSV, and writes into
``--results``: ``curves.csv``, ``olpomdp.csv``, ``summary.json`` (config, code versions and
the table's numbers), ``peers.png`` and the table between the ``<!-- generated: peers -->``
markers of ``README.md``.

    .venv/bin/python -m studies.peers.report --runs runs/peers \\
        --olpomdp runs/peers-olpomdp/olpomdp.csv --results docs/results/peers
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from garbi_hil.provenance import code_version

LEVEL = -50.0
"""The table's threshold: env-steps and wall time until an evaluation reaches it."""
START, END = "<!-- generated: peers -->", "<!-- end -->"


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def series(rows, y_key, success_key):
    """{learner: {run: [(env-steps, return, wall, cpu, success)]}} sorted by env-steps."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for r in rows:
        out[r["learner"]][r["run"]].append(
            (float(r["env_steps"]), float(r[y_key]), float(r["train_wall_s"]),
             float(r["train_cpu_s"]), float(r[success_key])))
    for runs in out.values():
        for pts in runs.values():
            pts.sort()
    return out


def to_level(pts):
    """(env-steps, wall, cpu) of the first evaluation at or above LEVEL, else None."""
    for x, y, t, c, _ in pts:
        if y >= LEVEL:
            return x, t, c
    return None


def table_rows(groups: dict) -> list[dict]:
    out = []
    for name, runs in groups.items():
        finals = [pts[-1] for pts in runs.values()]
        reached = [to_level(pts) for pts in runs.values()]
        hit = [r for r in reached if r is not None]
        out.append({
            "learner": name, "runs": len(runs),
            "final_env_steps": float(np.mean([f[0] for f in finals])),
            "final_return_mean": float(np.mean([f[1] for f in finals])),
            "final_return_sd": float(np.std([f[1] for f in finals], ddof=1))
            if len(finals) > 1 else 0.0,
            "final_success_mean": float(np.mean([f[4] for f in finals])),
            "train_wall_s": float(np.mean([f[2] for f in finals])),
            "train_cpu_s": float(np.mean([f[3] for f in finals])),
            "runs_reaching_level": len(hit),
            "env_steps_to_level_median": float(np.median([h[0] for h in hit])) if hit else None,
            "wall_s_to_level_median": float(np.median([h[1] for h in hit])) if hit else None,
            "cpu_s_to_level_median": float(np.median([h[2] for h in hit])) if hit else None})
    return out


def markdown(rows: list[dict]) -> str:
    def f(v, fmt):
        return "—" if v is None else format(v, fmt)
    lines = ["| learner | runs | env-steps | final return (mean ± sd over runs) | success | "
             "train wall / CPU s | runs reaching −50 | env-steps to −50 (median) | "
             "wall / CPU s to −50 (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['learner']} | {r['runs']} | {r['final_env_steps']:,.0f} | "
            f"{r['final_return_mean']:.1f} ± {r['final_return_sd']:.1f} | "
            f"{100 * r['final_success_mean']:.1f} % | {r['train_wall_s']:,.0f} / "
            f"{r['train_cpu_s']:,.0f} | {r['runs_reaching_level']}/{r['runs']} | "
            f"{f(r['env_steps_to_level_median'], ',.0f')} | "
            f"{f(r['wall_s_to_level_median'], ',.1f')} / "
            f"{f(r['cpu_s_to_level_median'], ',.1f')} |")
    return "\n".join(lines)


def plot(path: Path, groups: dict) -> None:
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ci, (name, runs) in enumerate(groups.items()):
        c = colours[ci % len(colours)]
        for ai, col in enumerate((0, 2, 3)):
            ax = axes[ai]
            for pts in runs.values():
                p = [q for q in pts if q[0] > 0]  # step 0 has no place on a log axis
                ax.plot([q[col] for q in p], [q[1] for q in p], color=c, alpha=0.25, lw=0.8)
            n = min(len(p) for p in runs.values())
            xs = np.mean([[q[col] for q in p[:n]] for p in runs.values()], axis=0)
            ys = np.mean([[q[1] for q in p[:n]] for p in runs.values()], axis=0)
            steps = np.mean([[q[0] for q in p[:n]] for p in runs.values()], axis=0)
            keep = steps > 0
            ax.plot(xs[keep], ys[keep], color=c, lw=2, marker="o", ms=3,
                    label=f"{name} ({len(runs)} runs)")
    for ax, label in zip(axes, ("env-steps", "training wall time [s] (shared, loaded machine)",
                                "training CPU time [s] (the process's own)"), strict=True):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.axhline(LEVEL, color="grey", ls=":", lw=1)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean return, garbi-eval's 1,000 episodes")
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle("GarbiTargetReaching-v0: SB3 peers (deterministic) and OLPOMDP (greedy); "
                 "thin lines = runs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, nargs="+", default=[Path("runs/peers")],
                   help="studies.peers.run output folders (each one budget)")
    p.add_argument("--olpomdp", type=Path, nargs="+", default=[],
                   help="studies.peers.olpomdp's CSVs (one learner per variant name)")
    p.add_argument("--drop", nargs="*", default=[], metavar="LEARNER",
                   help="learners to leave out of the figure and table (e.g. a shorter "
                        "budget whose runs are the prefix of a longer one's)")
    p.add_argument("--results", type=Path, default=Path("docs/results/peers"))
    args = p.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)
    peers, summaries = [], []
    for folder in args.runs:
        summary = json.loads((folder / "summary.json").read_text())
        summaries.append(summary)
        budget = summary["config"]["env_steps"]
        for r in read_csv(folder / "curves.csv"):
            r["budget"] = budget[r["algo"]]
            r["run"] = r["seed"]
            r["learner"] = f"SB3 {r['algo'].upper()} to {int(r['budget']):,}"
            peers.append(r)
    peers.sort(key=lambda r: (r["learner"], int(r["seed"]), int(r["env_steps"])))
    groups = dict(series(peers, "mean_return", "success_rate"))
    with (args.results / "curves.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["learner", "budget", *[k for k in peers[0]
                                          if k not in ("learner", "budget", "run")]])
        w.writeheader()
        w.writerows([{k: v for k, v in r.items() if k != "run"} for r in peers])
    olp = [r for path in args.olpomdp for r in read_csv(path)]
    if olp:
        with (args.results / "olpomdp.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(olp[0]))
            w.writeheader()
            w.writerows(olp)
        for r in olp:
            r["learner"] = f"OLPOMDP {r['variant']}"
        groups.update(series(olp, "eval_greedy_return", "eval_greedy_success"))
    groups = {k: v for k, v in groups.items() if k not in args.drop}
    rows = table_rows(groups)
    plot(args.results / "peers.png", groups)
    record = {"made_by": "studies/peers/report.py", "report_code_version": code_version(),
              "peers_configs": [s["config"] for s in summaries],
              "peer_runs": [run for s in summaries for run in s["runs"]],
              "olpomdp_source": "studies/peers/olpomdp.py" if olp else None,
              "level": LEVEL, "table": rows}
    (args.results / "summary.json").write_text(json.dumps(record, indent=2) + "\n")
    readme = args.results / "README.md"
    text = readme.read_text() if readme.exists() else f"{START}\n{END}\n"
    head, rest = text.split(START, 1)
    tail = rest.split(END, 1)[1]
    readme.write_text(f"{head}{START}\n{markdown(rows)}\n{END}{tail}")
    print(markdown(rows))
    print(f"wrote {args.results}/peers.png, summary.json, README.md table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
