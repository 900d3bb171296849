"""The learners beside OLPOMDP: one Fig. 8-style figure, one table, the files.

Every run's final weights are evaluated on the planner's 1,000 common targets
(``docs/results/optimum.csv``), the same targets ``studies.optimum.gap`` uses, and reported
as a return and as the fraction of the random-to-bound gap closed (``gap.fraction_closed``,
uniform random's return from ``docs/results/gap.json``). Stochastic policies (the
actor-critic) run ``--repeats`` times per target with action seeds 12345, 12346, ...;
SARSA's greedy policy is deterministic and runs once.

    python -m studies.learners.report --run sarsa=runs/learners/sarsa \\
        --run actor-critic=runs/learners/actor-critic \\
        --reference open-choices --reference entropy --out docs/results/learners
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from garbi_hil.core.td import ActorCriticConfig, SarsaConfig, TileConfig
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.train.learners.experiment import Setup, one_run
from garbi_hil.train.variants import get_variant
from garbi_hil.view.plots import learning_curves, plt
from studies.fig8 import report
from studies.optimum import gap
from studies.optimum.objective import write_csv

FAMILIES = ("Greens", "Reds", "Purples", "Greys", "PuRd", "copper")
REFERENCE_FAMILIES = ("Blues", "Oranges", "GnBu")


def setup_of(summary: dict) -> Setup:
    """The run's set-up; an OLPOMDP run (no ``learner_kind``) is evaluated as the
    actor-critic with a zero critic, which is the same policy (bit for bit)."""
    c = summary["config"]
    v = get_variant(c["variant"])
    tiles = TileConfig(**{k: tuple(x) if isinstance(x, list) else x
                          for k, x in c.get("tiles", {}).items()})
    return Setup(c.get("learner_kind", "actor-critic"), v.params, tiles,
                 SarsaConfig(**c.get("sarsa", {})),
                 ActorCriticConfig(**c.get("actor_critic", {})), v.learner, v.policy)


def final_policy_returns(folder: Path, summary: dict, targets: np.ndarray,
                         repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean return and success rate per target of every run's final policy, each shaped
    (n_beta, runs, targets)."""
    setup = setup_of(summary)
    thetas = np.load(folder / "final_thetas.npy") if setup.learner != "sarsa" else None
    values = (np.load(folder / "final_values.npy") if (folder / "final_values.npy").exists()
              else np.zeros((*thetas.shape[:2], setup.n_weights())))
    returns = np.zeros((*values.shape[:2], len(targets)))
    success = np.zeros_like(returns)
    for bi, beta in enumerate(summary["config"]["betas"]):
        for r in range(values.shape[1]):
            theta = None if thetas is None else thetas[bi, r]
            outs = [one_run(setup, gap.ACTION_SEED + k, len(targets), beta, theta=theta,
                            w=values[bi, r], frozen=True, greedy=thetas is None,
                            targets=targets)
                    for k in range(1 if thetas is None else repeats)]
            returns[bi, r] = np.mean([o["returns"] for o in outs], axis=0)
            success[bi, r] = np.mean([o["successes"] for o in outs], axis=0)
    return returns, success


def rows_for(label: str, summary: dict, per_target: np.ndarray, success: np.ndarray,
             random: float, bound: float) -> list[dict]:
    rows = []
    for bi, beta in enumerate(summary["config"]["betas"]):
        s = summary["per_beta"][str(beta)]
        run_means = per_target[bi].mean(axis=1)
        fractions = [gap.fraction_closed(m, random, bound) for m in run_means]
        mean = float(run_means.mean())
        rows.append({
            "set-up": label, "beta": beta, "runs": len(run_means),
            "final_training_return": round(s["final_mean_return"], 2),
            "final_training_sd_across_runs": round(s["final_std_across_runs"], 2),
            "final_training_success": round(s["final_success_rate"], 4),
            "episodes_to_minus_50": s["episodes_to_minus_50"],
            "targets_return": round(mean, 2),
            "targets_success": round(float(success[bi].mean()), 4),
            "fraction_of_gap_closed": round(gap.fraction_closed(mean, random, bound), 4),
            "fraction_min": round(min(fractions), 4), "fraction_max": round(max(fractions), 4),
            "runs_final_above_minus_50": s["runs_final_above_minus_50"],
            "wall_time_s": summary["wall_time_s"], "agent_steps": summary["agent_steps"]})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| set-up | β | runs | final return in training (mean ± sd across runs) | "
             "success in training | episodes to −50 | final policies on the 1,000 targets "
             "| success there | fraction of the gap closed (min–max across runs) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        to50 = "not reached" if r["episodes_to_minus_50"] is None else \
            f"{r['episodes_to_minus_50']:,}"
        targets = "–" if r["targets_return"] is None else f"{r['targets_return']:.1f}"
        succ = "–" if r.get("targets_success") is None else \
            f"{100 * r['targets_success']:.1f} %"
        frac = "–" if r["fraction_of_gap_closed"] is None else (
            f"{100 * r['fraction_of_gap_closed']:.1f} % ({100 * r['fraction_min']:.1f}–"
            f"{100 * r['fraction_max']:.1f} %)")
        lines.append(f"| {r['set-up']} | {r['beta']:g} | {r['runs']} | "
                     f"{r['final_training_return']:.1f} ± "
                     f"{r['final_training_sd_across_runs']:.1f} | "
                     f"{100 * r['final_training_success']:.1f} % | {to50} | {targets} | "
                     f"{succ} | {frac} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=DIR",
                    help="a garbi-train --learner output folder (repeatable)")
    ap.add_argument("--reference", action="append", default=[], metavar="SET-UP",
                    help="a committed OLPOMDP set-up of docs/results (curve-SET-UP.csv)")
    ap.add_argument("--reference-beta", type=float, nargs="+", default=None,
                    help="plot only these betas of the references [all]")
    ap.add_argument("--results", type=Path, default=Path("docs/results"))
    ap.add_argument("--repeats", type=int, default=2,
                    help="rollouts per target of each stochastic final policy [2]")
    ap.add_argument("--out", type=Path, default=Path("docs/results/learners"))
    args = ap.parse_args(argv)
    argv_list = sys.argv[1:] if argv is None else list(argv)
    version, t0 = code_version(), time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    opt = gap.read_optimum(args.results / "optimum.csv")
    random = json.loads((args.results / "gap.json").read_text())["summary"]["uniform_random"]
    bound = float(opt["bound"].mean())
    curves, rows, bin_size = {}, [], 40
    with (args.results / "gap.csv").open() as handle:
        gap_rows = {r["group"]: r for r in csv.DictReader(handle) if "runs, mean" in r["policy"]}
    for family, ref in zip(REFERENCE_FAMILIES, args.reference, strict=False):
        s = json.loads((args.results / f"summary-{ref}.json").read_text())
        per_beta = {b: c for b, c in report.read_curve(args.results / f"curve-{ref}.csv").items()
                    if args.reference_beta is None or b in args.reference_beta}
        shades = plt.get_cmap(family)(np.linspace(0.55, 0.95, len(per_beta)))
        for shade, (beta, c) in zip(shades, per_beta.items(), strict=True):
            curves[f"OLPOMDP {ref}, β = {beta:g}"] = {**c, "color": shade, "band_alpha": 0.05,
                                                      "ls": "--"}
        for beta, b in s["per_beta"].items():
            g = gap_rows.get(ref) if float(beta) == 0.95 else None
            rows.append({"set-up": f"OLPOMDP {ref} ({s['config']['runs']} runs, committed)",
                         "beta": float(beta), "runs": s["config"]["runs"],
                         "final_training_return": round(b["final_mean_return"], 2),
                         "final_training_sd_across_runs": round(b["final_std_across_runs"], 2),
                         "final_training_success": round(b["final_success_rate"], 4),
                         "episodes_to_minus_50": b["episodes_to_minus_50"],
                         "runs_final_above_minus_50": b["runs_final_above_minus_50"],
                         "wall_time_s": s["wall_time_s"], "agent_steps": s["agent_steps"],
                         # gap.csv: 8 other runs of the set-up (objective.json), beta 0.95
                         "targets_return": float(g["mean_return"]) if g else None,
                         "fraction_of_gap_closed": float(g["fraction_of_gap_closed"])
                         if g else None,
                         "fraction_min": float(g["fraction_min"]) if g else None,
                         "fraction_max": float(g["fraction_max"]) if g else None})
    for family, item in zip(FAMILIES, args.run, strict=False):
        label, folder, summary = report.collect_run(item, family, args.out, curves, 0.1)
        bin_size = summary["config"]["bin_size"]
        per_target, success = final_policy_returns(folder, summary, opt["targets"],
                                                   args.repeats)
        rows += rows_for(label, summary, per_target, success, random, bound)
    title = (f"GARBI target reaching: mean over runs, bins of {bin_size} episodes\n"
             "(band: 10–90 % of runs; dashed: committed OLPOMDP, docs/results)")
    learning_curves(args.out / "learners.png", curves, bin_size, title)
    learning_curves(args.out / "learners-log.png", curves, bin_size, title, xscale="log")
    write_csv(args.out / "table.csv", rows, digits=4)
    (args.out / "table.md").write_text(markdown(rows))
    meta = {"command": "python -m studies.learners.report " + " ".join(argv_list),
            "code_version": version, "environment": environment(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "wall_time_s": round(time.perf_counter() - t0, 1),
            "gap": {"uniform_random": random, "bound": bound,
                    "targets": "docs/results/optimum.csv (1,000)",
                    "repeats_per_target_stochastic": args.repeats,
                    "fraction_of_gap_closed": "(mean return - random) / (bound - random)"},
            "rows": rows}
    (args.out / "learners.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(markdown(rows), end="")
    if not math.isfinite(bound):
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
