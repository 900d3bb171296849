"""Tables and figures of the adapt study (``studies.adapt.run``), from the dive folders it
leaves under ``--out``.

* Part adapt: per setting and mode, the mean return over the first and the last K episodes
  (pooled over seeds, Student t 95 % intervals from ``garbi_hil.stats``), the paired
  difference learning − fixed on the same targets, per block of K episodes (how fast), and
  the fraction of the gap to the simulator it closes. The simulator figure is the shipped
  policy in the core model (``garbi_hil.transfer.fast.run_fast``) on the very same targets.
* Part scratch: the HIL learning curve beside ``garbi-train --variant faithful``'s curve
  over the same number of episodes (100 runs, runs 0.. sharing the HIL dives' initial
  weights).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from garbi_hil import stats
from garbi_hil.core.params import GarbiParams
from garbi_hil.policy_file import load_policy, shipped_policy_path
from studies.adapt.dives import Dive, targets_of

MOVING = 50
"""Moving-average window of the adapt figure, in episodes."""
SCRATCH_BIN = 20
TRAINER_RUNS = 100
GAP_MIN = 1.5
"""Below this gap (return points) the fraction of it closed is not reported: noise."""


def load_dives(out: Path) -> list[dict]:
    """Every finished dive under ``out``: its record plus its episode columns."""
    dives = []
    for path in sorted(out.glob("*/*/seed*/*/dive.json")):
        rec = json.loads(path.read_text())
        if rec.get("status") not in ("complete", "time limit", "stopped"):
            continue
        with open(path.parent / "episodes.csv", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        rows.sort(key=lambda r: int(r["episode"]))
        rec["returns"] = np.array([float(r["return"]) for r in rows])
        rec["steps_arr"] = np.array([int(r["steps"]) for r in rows])
        rec["success_arr"] = np.array([r["success"] == "1" for r in rows])
        rec["episode_arr"] = np.array([int(r["episode"]) for r in rows])
        dives.append(rec)
    return dives


def _ci(values) -> dict:
    values = np.asarray(values, dtype=float)
    return {"mean": stats.mean_or_none(values), "ci95": stats.t_interval(values),
            "n": int(len(values))}


def sim_returns(seeds: list[int], episodes: int) -> dict[int, np.ndarray]:
    """The shipped policy in the fast simulator on each seed's adapt targets."""
    from garbi_hil.transfer.fast import run_fast

    policy = load_policy(shipped_policy_path())
    params = GarbiParams().replace(actions=policy.actions)
    out = {}
    for s in seeds:
        plan = targets_of(Dive("adapt", "matched", s, False, None, episodes), params)
        out[s] = np.array([e.ret for e in run_fast(policy, plan, s)])
    return out


def adapt_analysis(dives: list[dict], last_k: int) -> tuple[dict, list[dict]]:
    """Per setting and mode: first/last-K returns, and learning − fixed on the same targets
    (by blocks of K, and over the last K); each mode over the episodes all its seeds ran."""
    adapt = [d for d in dives if d["dive"]["part"] == "adapt"]
    if not adapt:
        return {}, []
    n_all = max(len(d["returns"]) for d in adapt)
    seeds = sorted({d["dive"]["seed"] for d in adapt})
    sim = sim_returns(seeds, n_all)
    settings: dict[str, dict[str, dict[int, dict]]] = {}
    for d in adapt:
        settings.setdefault(d["dive"]["setting"], {}).setdefault(d["mode"], {})[
            d["dive"]["seed"]] = d
    rows, curves = [], {}
    for setting, modes in settings.items():
        fixed = modes.get("fixed", {})
        curves[setting] = {}
        for mode, by_seed in sorted(modes.items(), key=lambda m: m[0] != "fixed"):
            common = sorted(s for s in by_seed if s in fixed or mode == "fixed")
            if not common:
                continue
            n = min(len(by_seed[s]["returns"]) for s in common)
            if mode != "fixed":
                n = min([n] + [len(fixed[s]["returns"]) for s in common])
            k = min(last_k, n)
            r = np.array([by_seed[s]["returns"][:n] for s in common])
            sm = np.array([sim[s][:n] for s in common])
            curves[setting][mode] = r
            first = by_seed[common[0]]
            row = {"setting": setting, "mode": mode,
                   "alpha": (first.get("learner") or {}).get("alpha"),
                   "status": sorted({by_seed[s]["status"] for s in common}),
                   "seeds": len(common), "episodes": n, "k": k,
                   "first_k": _ci(r[:, :k].ravel()), "last_k": _ci(r[:, -k:].ravel()),
                   "all": _ci(r.ravel()), "sim_last_k": _ci(sm[:, -k:].ravel()),
                   "sim_all": _ci(sm.ravel()),
                   "success_rate_last_k": float(np.mean(
                       [by_seed[s]["success_arr"][n - k:n] for s in common]))}
            if mode != "fixed" and fixed:
                f = np.array([fixed[s]["returns"][:n] for s in common])
                row["diff_blocks"] = [{"from": b, "to": b + k,
                                       **_ci((r[:, b:b + k] - f[:, b:b + k]).ravel())}
                                      for b in range(0, n - k + 1, k)]
                row["diff_first_k"] = _ci((r[:, :k] - f[:, :k]).ravel())
                row["diff_last_k"] = _ci((r[:, -k:] - f[:, -k:]).ravel())
                gap = float((sm[:, -k:] - f[:, -k:]).mean())
                row["gap_fixed_to_sim_last_k"] = gap
                row["gap_closed_last_k"] = (row["diff_last_k"]["mean"] / gap
                                            if abs(gap) > GAP_MIN else None)
                row["theta_change_norm"] = [by_seed[s].get("theta_change_norm")
                                            for s in common]
            rows.append(row)
    gaps = {}
    for setting, modes in settings.items():
        fixed = modes.get("fixed", {})
        if fixed:
            gaps[setting] = float(np.mean([sim[s][:len(fixed[s]["returns"])].mean()
                                           - fixed[s]["returns"].mean() for s in fixed]))
    figure = {"curves": curves, "gap": gaps,
              "sim": {s: float(np.mean([sim[x][:n_all] for x in seeds])) for s in settings}}
    return {"rows": rows, "figure": figure, "sim_seeds": sim}, adapt


def trainer_curve(episodes: int, runs: int = TRAINER_RUNS):
    """``garbi-train --variant faithful --beta 0.95 --seed 0`` over ``episodes`` episodes."""
    from garbi_hil.train.runner import run_experiment
    from garbi_hil.train.variants import get_variant

    v = get_variant("faithful")
    exp = run_experiment([0.95], runs, episodes, 0, v.params, v.learner, v.policy, jobs=1)
    return exp.returns[0].astype(float), exp.wall_time_s


def _bins(r: np.ndarray, size: int) -> np.ndarray:
    m = r.shape[-1] // size
    return r[..., :m * size].reshape(*r.shape[:-1], m, size).mean(axis=-1)


def scratch_analysis(dives: list[dict]) -> dict:
    scratch = [d for d in dives if d["dive"]["part"] == "scratch"]
    if not scratch:
        return {}
    n = min(len(d["returns"]) for d in scratch)
    n -= n % SCRATCH_BIN
    if n < SCRATCH_BIN:
        return {}
    seeds = sorted(d["dive"]["seed"] for d in scratch)
    hil = np.array([next(d for d in scratch if d["dive"]["seed"] == s)["returns"][:n]
                    for s in seeds])
    trainer, wall = trainer_curve(n)
    hb, tb = _bins(hil, SCRATCH_BIN), _bins(trainer, SCRATCH_BIN)
    t_mean, t_lo, t_hi = tb.mean(0), np.percentile(tb, 2.5, 0), np.percentile(tb, 97.5, 0)
    # Where each HIL seed's bins fall in the trainer's spread over runs (0.5 = median).
    ranks = [[float((tb[:, j] < hb[i, j]).mean()) for j in range(tb.shape[1])]
             for i in range(len(seeds))]
    hil_run_means, tr_run_means = hil.mean(1), trainer.mean(1)
    # Improvement: the last 100 episodes' mean minus the first 100's (single bins are too
    # noisy for one run), and where each HIL seed's falls among the trainer's runs.
    w = min(100, n // 2)
    hil_gain = hil[:, -w:].mean(1) - hil[:, :w].mean(1)
    tr_gain = trainer[:, -w:].mean(1) - trainer[:, :w].mean(1)
    z = float((hil_run_means.mean() - tr_run_means.mean())
              / (tr_run_means.std(ddof=1) / np.sqrt(len(seeds))))
    return {"episodes": n, "bin": SCRATCH_BIN, "seeds": seeds,
            "trainer_runs": int(trainer.shape[0]), "trainer_wall_s": round(wall, 2),
            "hil_steps_per_s": [d.get("steps_per_s") for d in scratch],
            "hil_wall_s": [d.get("wall_s") for d in scratch],
            "bin_end": [SCRATCH_BIN * (j + 1) for j in range(tb.shape[1])],
            "hil_bins": hb.tolist(), "trainer_mean": t_mean.tolist(),
            "trainer_p2_5": t_lo.tolist(), "trainer_p97_5": t_hi.tolist(),
            "trainer_same_seed_bins": tb[:len(seeds)].tolist() if max(seeds) < len(tb)
            else None,
            "hil_bin_percentile_in_trainer": ranks,
            "hil_mean_return": hil_run_means.tolist(),
            "trainer_mean_return": _ci(tr_run_means),
            "trainer_run_mean_sd": float(tr_run_means.std(ddof=1)),
            "z_hil_mean_vs_trainer": z,
            "gain_window": w,
            "hil_gain": hil_gain.tolist(),
            "hil_gain_percentile_in_trainer": [float((tr_gain < g).mean()) for g in hil_gain],
            "trainer_gain": _ci(tr_gain), "trainer_gain_sd": float(tr_gain.std(ddof=1)),
            "hil_mean_percentile_in_trainer": [float((tr_run_means < m).mean())
                                               for m in hil_run_means],
            "theta_change_norm": [d.get("theta_change_norm") for d in scratch]}


def report(out: Path, results: Path | None, json_path: Path | None, argv: list[str],
           last_k: int = 100) -> dict:
    from garbi_hil.provenance import write_result
    from studies.adapt.plots import adapt_figure, scratch_figure

    dives = load_dives(out)
    adapt, adapt_dives = adapt_analysis(dives, last_k)
    scratch = scratch_analysis(dives)
    sim_path = out / "sim" / "sim.json"
    sim_adapt = json.loads(sim_path.read_text()) if sim_path.is_file() else {}
    bound = bound_table(out / "sim" / "bound.json", dives)
    other_alphas = {}
    for path in sorted((out / "sim").glob("sim-a*.json")):
        o = json.loads(path.read_text())
        other_alphas[f"{o['learner']['alpha']:g}"] = {
            name: {k: v for k, v in c.items() if "bin" not in k}
            for name, c in o["settings"].items()}
    files = []
    if results is not None:
        results.mkdir(parents=True, exist_ok=True)
        files.append(write_episodes(results / "episodes.csv", dives, adapt.get("sim_seeds")))
        if adapt:
            modes = {m for c in adapt["figure"]["curves"].values() for m in c}
            from studies.adapt.plots import diff_figure
            files.append(diff_figure(results / "adapt-diff.png", adapt["figure"], MOVING))
            files.append(adapt_figure(results / "adapt.png", adapt["figure"], MOVING,
                                      modes={"fixed", "learn"} if "learn" in modes else None))
            if modes - {"fixed", "learn"}:
                files.append(adapt_figure(
                    results / "step-size.png", adapt["figure"], MOVING, modes=modes,
                    title="Step size of online learning from the shipped policy (HIL, "
                          "lockstep); α = 1e-4 is the training value", ylim=(-650, 0)))
        if scratch:
            files.append(scratch_figure(results / "scratch.png", scratch))
        from studies.adapt.tables import write_markdown
        files.append(write_markdown(results / "table.md", adapt.get("rows", []), bound,
                                    sim_adapt, other_alphas, scratch))
        if sim_adapt:
            from studies.adapt.sim import sim_figure
            files.append(sim_figure(results / "sim-adapt.png", sim_adapt))
    summary = {"adapt": [r for r in adapt.get("rows", [])], "scratch": scratch,
               "sim_adaptation": sim_adapt, "sim_adaptation_other_alphas": other_alphas,
               "bound": bound,
               "dives": [{k: v for k, v in d.items()
                          if not k.endswith("_arr") and k not in ("returns", "theta_initial",
                                                                  "theta_final")}
                         for d in dives]}
    figures = []
    for r in summary["adapt"]:
        if "diff_last_k" in r:
            figures.append({"figure": f"{r['setting']} {r['mode']}: last-{r['k']} return "
                                      f"learning − fixed", "value": r["diff_last_k"]["mean"]})
    if json_path is not None:
        write_result(json_path, "adapt", argv, summary, figures, module="studies.adapt.run")
        files.append(json_path)
    print_tables(summary)
    for f in files:
        print(f"wrote {f}")
    return summary


def bound_table(path: Path, dives: list[dict]) -> dict:
    """Planner bound, shipped policy in the core model and HIL without learning, on the
    same first targets of seed 0, per model mismatch."""
    if not path.is_file():
        return {}
    b = json.loads(path.read_text())
    n = b["targets"]
    out = {}
    for name, c in b["settings"].items():
        row = {"targets": n, "planner_bound": c["mean_return_bound"],
               "planner_solved": c["solved"], "shipped_core": c["shipped_mean_return"]}
        hil = [d for d in dives if d["dive"]["part"] == "adapt" and d["mode"] == "fixed"
               and d["dive"]["setting"] == name and d["dive"]["seed"] == 0
               and len(d["returns"]) >= n]
        if hil:
            row["hil_fixed"] = float(hil[0]["returns"][:n].mean())
        out[name] = row
    return out


def write_episodes(path: Path, dives: list[dict], sim: dict | None) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["part", "setting", "mode", "alpha", "seed", "episode", "return", "steps",
                    "success", "sim_return"])
        for d in dives:
            dv = d["dive"]
            sim_r = sim.get(dv["seed"]) if (sim and dv["part"] == "adapt") else None
            alpha = (d.get("learner") or {}).get("alpha", "")
            for i, e in enumerate(d["episode_arr"]):
                s = f"{sim_r[e]:g}" if sim_r is not None and e < len(sim_r) else ""
                w.writerow([dv["part"], dv["setting"], d["mode"], alpha, dv["seed"], int(e),
                            f"{d['returns'][i]:g}", int(d["steps_arr"][i]),
                            int(d["success_arr"][i]), s])
    return path


def print_tables(summary: dict) -> None:
    from studies.adapt.tables import fmt as _fmt

    for r in summary["adapt"]:
        extra = ""
        if "diff_last_k" in r:
            closed = r["gap_closed_last_k"]
            extra = (f"  Δlast {_fmt(r['diff_last_k'])}  gap {r['gap_fixed_to_sim_last_k']:.1f}"
                     f"  closed {'—' if closed is None else f'{100 * closed:.0f} %'}")
        print(f"{r['setting']:>15} {r['mode']:>14}: first {_fmt(r['first_k'])}  last "
              f"{_fmt(r['last_k'])}  sim {_fmt(r['sim_last_k'])}{extra}")
    for name, c in (summary["sim_adaptation"] or {}).get("settings", {}).items():
        print(f"sim {name}: fixed {c['fixed_mean']:.2f}, gap {c['gap_to_matched']:.2f}, "
              f"learn − fixed first 500 {c['learn_minus_fixed_first']:.2f}, last 1000 "
              f"{c['learn_minus_fixed_last_1000']:.2f}")
    for name, b in (summary["bound"] or {}).items():
        print(f"bound {name}: planner {b['planner_bound']:.2f}, shipped in the core model "
              f"{b['shipped_core']:.2f}, HIL fixed {b.get('hil_fixed', float('nan')):.2f} "
              f"(first {b['targets']} targets of seed 0)")
    s = summary["scratch"]
    if s:
        print(f"scratch: {s['episodes']} episodes, HIL run means {s['hil_mean_return']}, "
              f"trainer {_fmt(s['trainer_mean_return'])} (sd {s['trainer_run_mean_sd']:.1f}),"
              f" z {s['z_hil_mean_vs_trainer']:.2f}")
