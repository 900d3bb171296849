"""Every learner against the optimum: its return, and the fraction of the gap between
uniform random and the planner's bound that it closes, all on the same 1,000 targets.

The targets are the planner's (``docs/results/optimum.csv``: the reset distribution, seed
12345, two uniforms per reset, independent of any policy). Each stochastic policy runs
``--repeats`` times to each target with action streams seeded 12345, 12346, ...; the hand
rule and the fixed actions are deterministic. The trained policies are those of
``docs/results/objective.json`` (their weights are stored there).

    python -m studies.optimum.gap --optimum docs/results/optimum.csv \\
        --objective docs/results/objective.json --out docs/results/gap
    python -m studies.optimum.gap --markdown docs/results/gap.csv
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

from garbi_hil.core import sim
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.policy_file import load_policy, shipped_policy_path
from garbi_hil.provenance import code_version, environment
from garbi_hil.train import fastmodel
from garbi_hil.train.evaluate import hand_rule_action, params_for
from garbi_hil.train.variants import get_variant
from studies.optimum.objective import TRAINED_VARIANTS, write_csv

ACTION_SEED = 12345


def read_optimum(path: Path) -> dict:
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    return {
        "targets": np.array([[float(r["target_x_m"]), float(r["target_y_m"])] for r in rows]),
        "bound": np.array([float(r["return_bound"]) for r in rows]),
        "solved": np.array([r["solved"] == "True" for r in rows]),
        "found": np.array([float(r["best_return"]) if r["best_return"] not in ("", "None")
                           else -math.inf for r in rows]),
    }


def per_target_returns(params: GarbiParams, obs_scale, theta, targets: np.ndarray,
                       repeats: int, mode: int = fastmodel.MODE_SAMPLE,
                       fixed_action: int = 0) -> np.ndarray:
    """Returns shaped (repeats, targets)."""
    out = np.zeros((repeats, len(targets)))
    for rep in range(repeats):
        rewards, offsets = fastmodel.run_rollouts(params, obs_scale, theta, ACTION_SEED + rep,
                                                  len(targets), mode, fixed_action,
                                                  targets=targets)
        out[rep] = np.add.reduceat(rewards, offsets[:-1])
    return out


def hand_rule_returns(params: GarbiParams, targets: np.ndarray) -> np.ndarray:
    """The hand rule (deterministic) in the reference core, shaped (1, targets)."""
    out = np.zeros((1, len(targets)))
    for e, xy in enumerate(targets):
        source = sim.LegacyUniforms(0)
        state, done, total = sim.place(VehicleState(), tuple(xy), params, source), False, 0.0
        while not done:
            state, r, done, _ = sim.advance(state, hand_rule_action(state.observation, params),
                                            source, params)
            total += r
        out[0, e] = total
    return out


def policies(objective_json: Path) -> list[dict]:
    """(label, group, how to run it) for every policy of the objective table."""
    params = GarbiParams()
    out = [{"policy": "uniform random", "group": "uniform random", "params": params,
            "scale": (1, 1, 1, 1), "theta": None, "mode": fastmodel.MODE_SAMPLE}]
    for a in range(params.actions.n_actions):
        surge, yaw = params.actions.command(a)
        out.append({"policy": f"always action {a} (surge {surge:+g}, yaw {yaw:+g})",
                    "group": "always one action", "params": params, "scale": (1, 1, 1, 1),
                    "theta": None, "mode": fastmodel.MODE_FIXED, "action": a})
    out.append({"policy": "hand rule (docs/task.md)", "group": "hand rule", "hand": True})
    shipped = load_policy(shipped_policy_path())
    out.append({"policy": "shipped (policies/garbi_target_reaching.npz)", "group": "shipped",
                "params": params_for(shipped), "scale": shipped.obs_scale,
                "theta": shipped.theta, "mode": fastmodel.MODE_SAMPLE})
    trained = json.loads(objective_json.read_text())["trained"]
    for label, entry in trained.items():
        group = label.rsplit(" run ", 1)[0]
        v = get_variant(group)
        out.append({"policy": label, "group": group, "params": v.params,
                    "scale": v.policy.obs_scale, "theta": np.array(entry["theta"]),
                    "mode": fastmodel.MODE_SAMPLE})
    return out


def fraction_closed(value: float, random: float, bound: float) -> float:
    return (value - random) / (bound - random)


def build_rows(opt: dict, objective_json: Path, repeats: int) -> tuple[list[dict], dict]:
    targets = opt["targets"]
    best_known = opt["found"].copy()
    measured = []
    for p in policies(objective_json):
        if p.get("hand"):
            returns = hand_rule_returns(GarbiParams(), targets)
        else:
            reps = 1 if p["mode"] == fastmodel.MODE_FIXED else repeats
            returns = per_target_returns(p["params"], p["scale"], p["theta"], targets, reps,
                                         p["mode"], p.get("action", 0))
        best_known = np.maximum(best_known, returns.max(axis=0))
        measured.append((p, returns))
    if np.any(best_known > opt["bound"]):
        raise SystemExit("a rollout beat the planner's bound: the bound is wrong")
    bound = float(opt["bound"].mean())
    random = float(measured[0][1].mean())
    rows = []
    for p, returns in measured:
        per_target = returns.mean(axis=0)
        rows.append({"policy": p["policy"], "group": p["group"],
                     "rollouts_per_target": returns.shape[0],
                     "mean_return": float(per_target.mean()),
                     "sem": float(per_target.std(ddof=1) / math.sqrt(len(per_target))),
                     "fraction_of_gap_closed": fraction_closed(float(per_target.mean()),
                                                               random, bound)})
    for name in TRAINED_VARIANTS:
        members = [r for r in rows if r["group"] == name]
        if members:
            mean = float(np.mean([m["mean_return"] for m in members]))
            fractions = [m["fraction_of_gap_closed"] for m in members]
            rows.append({"policy": f"{name} ({len(members)} runs, mean)", "group": name,
                         "rollouts_per_target": members[0]["rollouts_per_target"],
                         "mean_return": mean, "sem": None,
                         "fraction_of_gap_closed": fraction_closed(mean, random, bound),
                         "fraction_min": min(fractions), "fraction_max": max(fractions)})
    rows.append({"policy": "best sequence known per target (planner or any rollout above)",
                 "group": "optimum", "mean_return": float(best_known.mean()),
                 "fraction_of_gap_closed": fraction_closed(float(best_known.mean()), random,
                                                           bound)})
    rows.append({"policy": "planner's bound (no policy can do better)", "group": "optimum",
                 "mean_return": bound, "fraction_of_gap_closed": 1.0})
    info = {"targets": len(targets), "solved": int(opt["solved"].sum()),
            "unsolved_mean_bound_minus_best_known": float(
                (opt["bound"] - best_known)[~opt["solved"]].mean()) if (~opt["solved"]).any()
            else 0.0,
            "mean_bound": bound, "mean_best_known": float(best_known.mean()),
            "uniform_random": random}
    return rows, info


def markdown(csv_path: Path) -> str:
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    shown = [r for r in rows if r["group"] not in TRAINED_VARIANTS or "runs, mean" in
             r["policy"]]
    bound = float(next(r["mean_return"] for r in rows if r["policy"].startswith("planner")))
    lines = ["| policy | mean return (same 1,000 targets) | below the bound | fraction of the "
             "gap closed (random = 0, bound = 1) |", "|---|---|---|---|"]
    for r in shown:
        frac = f"{100 * float(r['fraction_of_gap_closed']):.1f} %"
        if r.get("fraction_min"):
            frac += (f" ({100 * float(r['fraction_min']):.1f} to "
                     f"{100 * float(r['fraction_max']):.1f} % across runs)")
        ret = f"{float(r['mean_return']):.1f}"
        if r.get("sem"):
            ret += f" ± {float(r['sem']):.1f}"
        lines.append(f"| {r['policy']} | {ret} | {bound - float(r['mean_return']):.1f} | "
                     f"{frac} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--optimum", type=Path, default=Path("docs/results/optimum.csv"))
    ap.add_argument("--objective", type=Path, default=Path("docs/results/objective.json"))
    ap.add_argument("--repeats", type=int, default=10,
                    help="rollouts per target of each stochastic policy [10]")
    ap.add_argument("--out", type=Path, default=Path("docs/results/gap"))
    ap.add_argument("--markdown", type=Path, metavar="CSV",
                    help="print the docs table from an existing CSV and exit")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(args.markdown), end="")
        return 0
    argv_list = sys.argv[1:] if argv is None else list(argv)
    version = code_version()
    t0 = time.perf_counter()
    opt = read_optimum(args.optimum)
    rows, info = build_rows(opt, args.objective, args.repeats)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(args.out.with_suffix(".csv"), rows, digits=4)
    meta = {"command": "python -m studies.optimum.gap " + " ".join(argv_list),
            "argv": argv_list, "code_version": version, "environment": environment(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "wall_time_s": round(time.perf_counter() - t0, 1),
            "config": {"optimum": str(args.optimum), "objective": str(args.objective),
                       "repeats": args.repeats, "action_seed": ACTION_SEED},
            "definitions": {
                "fraction_of_gap_closed": "(mean return - uniform random's) / (planner's "
                                          "bound - uniform random's), same targets",
                "best sequence known": "per target the better of the planner's sequence and "
                                       "the best single rollout of any policy here: a return "
                                       "some sequence achieves, so the optimum lies between "
                                       "it and the bound"},
            "summary": info, "rows": rows}
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    table = markdown(args.out.with_suffix(".csv"))
    args.out.with_suffix(".md").write_text(table)
    print(table, end="")
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
