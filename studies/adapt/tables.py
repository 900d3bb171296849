"""The README's tables of the adapt study (``studies.adapt.run``), made from the same numbers
as summary.json."""

from __future__ import annotations

from pathlib import Path

ORDER = ("matched", "latency-100ms", "heavy", "weak-thrusters", "camera-noise")


def _sim_ci(c: dict, key: str) -> str:
    ci = c.get(key + "_ci95")
    text = f"{c[key]:.2f}"
    return text + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def fmt(c: dict | None) -> str:
    if not c or c["mean"] is None:
        return "—"
    lo, hi = c["ci95"]
    return f"{c['mean']:.1f} [{lo:.1f}, {hi:.1f}]"


def write_markdown(path: Path, rows: list[dict], bound: dict, sim_adapt: dict,
                   other_alphas: dict, scratch: dict) -> Path:
    """The README's tables, made from the same numbers as summary.json."""
    order = {name: i for i, name in enumerate(ORDER)}
    rows = sorted(rows, key=lambda r: (order.get(r["setting"], len(order)), r["mode"] != "fixed",
                                       r["mode"]))
    out = ["| setting | mode | seeds × episodes | first K | last K | simulator, same "
           "targets | learning − fixed, first K | learning − fixed, last K | gap closed |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        closed = r.get("gap_closed_last_k")
        out.append(
            f"| {r['setting']} | {r['mode']} | {r['seeds']} × {r['episodes']} | "
            f"{fmt(r['first_k'])} | {fmt(r['last_k'])} | {fmt(r['sim_last_k'])} | "
            f"{fmt(r.get('diff_first_k'))} | {fmt(r.get('diff_last_k'))} | "
            f"{'—' if closed is None else f'{100 * closed:.0f} %'} |")
    k = rows[0]["k"] if rows else 0
    text = [f"K = {k} episodes; means pooled over seeds with Student t 95 % intervals; "
            "learning − fixed is paired per episode (same target, same seed).", "",
            *out, ""]
    if bound:
        text += ["| model | planner bound | shipped policy, core model | HIL, fixed |",
                 "|---|---|---|---|"]
        for name, b in bound.items():
            hil = f"{b['hil_fixed']:.2f}" if "hil_fixed" in b else "—"
            text.append(f"| {name} | {b['planner_bound']:.2f} ({b['planner_solved']}/"
                        f"{b['targets']} solved) | {b['shipped_core']:.2f} | {hil} |")
        text.append("")
    sims = {"training α (agent default)": sim_adapt.get("settings", {}),
            **{f"α = {a}": v for a, v in other_alphas.items()}}
    if sim_adapt:
        text += [f"Fast simulator, {sim_adapt['runs']} runs × {sim_adapt['episodes']} "
                 "episodes from the shipped policy (learning − frozen, same seeds):", "",
                 "| learner | model | frozen | learning − frozen, first 500 | learning − "
                 "frozen, last 1000 | gap to matched |", "|---|---|---|---|---|---|"]
        for label, settings in sims.items():
            for name, c in settings.items():
                text.append(f"| {label} | {name} | {c['fixed_mean']:.2f} | "
                            f"{_sim_ci(c, 'learn_minus_fixed_first')} | "
                            f"{_sim_ci(c, 'learn_minus_fixed_last_1000')} | "
                            f"{c['gap_to_matched']:.2f} |")
        text.append("")
    if scratch:
        s = scratch
        text += [f"From scratch: {s['episodes']} episodes, HIL seeds {s['seeds']}; "
                 f"garbi-train faithful {s['trainer_runs']} runs.", "",
                 f"| curve | mean return over the {s['episodes']} episodes | last "
                 f"{s['gain_window']} − first {s['gain_window']} episodes |",
                 "|---|---|---|"]
        for i, seed in enumerate(s["seeds"]):
            text.append(f"| HIL seed {seed} (trainer's run {seed} initial weights) | "
                        f"{s['hil_mean_return'][i]:.1f} (percentile among the trainer's "
                        f"runs: {100 * s['hil_mean_percentile_in_trainer'][i]:.0f}) | "
                        f"{s['hil_gain'][i]:.1f} (percentile "
                        f"{100 * s['hil_gain_percentile_in_trainer'][i]:.0f}) |")
        text.append(f"| garbi-train faithful, {s['trainer_runs']} runs | "
                    f"{fmt(s['trainer_mean_return'])} (sd over runs "
                    f"{s['trainer_run_mean_sd']:.1f}) | {fmt(s['trainer_gain'])} (sd over "
                    f"runs {s['trainer_gain_sd']:.1f}) |")
        text.append("")
    path.write_text("\n".join(text))
    return path
