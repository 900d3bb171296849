"""The transfer test's outputs: one table (printed, markdown, CSV), JSON, and Fig. 9 plots."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from garbi_hil.transfer.stats import EpisodeResult
from garbi_hil.transfer.targets import Target
from garbi_hil.view.plots import trajectories

SETTING_COLUMNS = ("setting", "targets", "success rate", "mean return", "steps to target",
                   "truth agrees", "status")
"""``truth agrees``: the share of the agent's successes (and failures) that the emulator's
ground truth confirms at the episode's last step; the simulator's features are the truth."""
GAP_COLUMNS = ("gap to (a)", "paired", "Δ success (pp)", "Δ return", "Δ steps to target",
               "HIL/sim success")


def _ci(value, ci, fmt: str, scale: float = 1.0, unit: str = "") -> str:
    if value is None:
        return "—"
    text = f"{value * scale:{fmt}}{unit}"
    if ci is not None:
        text += f" [{ci[0] * scale:{fmt}}, {ci[1] * scale:{fmt}}]"
    return text


def _signed(value, ci, fmt: str, scale: float = 1.0) -> str:
    if value is None:
        return "—"
    text = f"{value * scale:+{fmt}}"
    if ci is not None:
        text += f" [{ci[0] * scale:+{fmt}}, {ci[1] * scale:+{fmt}}]"
    return text


def setting_rows(result: dict) -> list[list[str]]:
    """One row per setting, human-readable, 95 % intervals in brackets."""
    rows = []
    for s in result["settings"]:
        st = s["summary"]
        rows.append([
            s["label"], f"{st['episodes']}/{result['targets']['seeded']}",
            _ci(st["success_rate"], st["success_rate_ci95"], ".1f", 100, " %"),
            _ci(st["mean_return"], st["mean_return_ci95"], ".1f"),
            _ci(st["mean_steps_to_success"], st["mean_steps_to_success_ci95"], ".1f"),
            "—" if st.get("truth_agreement") is None else f"{100 * st['truth_agreement']:.1f} %",
            s["status"]])
    return rows


def gap_rows(result: dict) -> list[list[str]]:
    """One row per HIL setting: HIL minus simulator, paired per target."""
    rows = []
    for s in result["settings"]:
        gap = s.get("gap")
        if not gap:
            continue
        ratio = gap["success_ratio"]
        rows.append([
            s["label"], str(gap["paired_targets"]),
            _signed(gap["success_rate_gap"], gap["success_rate_gap_ci95"], ".1f", 100),
            _signed(gap["mean_return_gap"], gap["mean_return_gap_ci95"], ".1f"),
            _signed(gap["steps_to_target_gap"], gap["steps_to_target_gap_ci95"], ".1f"),
            "—" if ratio is None else f"{ratio:.3f}"])
    return rows


def _text(columns, rows) -> str:
    rows = [list(columns)] + rows
    widths = [max(len(r[i]) for r in rows) for i in range(len(columns))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _markdown(columns, rows) -> str:
    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def text_table(result: dict) -> str:
    return (_text(SETTING_COLUMNS, setting_rows(result)) + "\n\n"
            + _text(GAP_COLUMNS, gap_rows(result)))


def markdown_table(result: dict) -> str:
    return (_markdown(SETTING_COLUMNS, setting_rows(result)) + "\n\n"
            + _markdown(GAP_COLUMNS, gap_rows(result)))


CSV_FIELDS = ("setting", "mismatch", "status", "episodes", "planned", "successes",
              "success_rate", "success_rate_lo", "success_rate_hi",
              "mean_return", "mean_return_lo", "mean_return_hi",
              "mean_steps_to_success", "mean_steps_to_success_lo", "mean_steps_to_success_hi",
              "success_rate_gap", "success_rate_gap_lo", "success_rate_gap_hi",
              "mean_return_gap", "mean_return_gap_lo", "mean_return_gap_hi",
              "steps_to_target_gap", "steps_to_target_gap_lo", "steps_to_target_gap_hi",
              "true_success_rate", "truth_agreement", "false_successes", "wall_s",
              "steps_per_s")


def _flat(prefix: str, source: dict | None, key: str, row: dict) -> None:
    if not source:
        return
    row[prefix] = source.get(key)
    ci = source.get(key + "_ci95")
    if ci:
        row[prefix + "_lo"], row[prefix + "_hi"] = ci


def write_csv(path: Path, result: dict) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, restval="")
        w.writeheader()
        for s in result["settings"]:
            st, gap = s["summary"], s.get("gap")
            row = {"setting": s["name"], "mismatch": s.get("mismatch") or "",
                   "status": s["status"], "episodes": st["episodes"],
                   "planned": result["targets"]["seeded"], "successes": st["successes"],
                   "true_success_rate": st.get("true_success_rate", ""),
                   "truth_agreement": st.get("truth_agreement", ""),
                   "false_successes": st.get("false_successes", ""),
                   "wall_s": s.get("wall_s", ""), "steps_per_s": s.get("steps_per_s") or ""}
            for key in ("success_rate", "mean_return", "mean_steps_to_success"):
                _flat(key, st, key, row)
            for key in ("success_rate_gap", "mean_return_gap", "steps_to_target_gap"):
                _flat(key, gap, key, row)
            w.writerow(row)
    return path


def write_episodes_csv(path: Path, plan: list[Target],
                       per_setting: dict[str, list[EpisodeResult]]) -> Path:
    """Every episode of every setting, one row each: the raw material of the table."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["setting", "index", "kind", "x_m", "y_m", "bearing_deg", "distance_m",
                    "return", "steps", "success", "true_success"])
        for name, episodes in per_setting.items():
            for e in episodes:
                t = plan[e.index]
                w.writerow([name, e.index, t.kind, f"{t.x_m:.6f}", f"{t.y_m:.6f}",
                            f"{t.bearing_deg:.3f}", f"{t.distance_m:.4f}", f"{e.ret:g}",
                            e.steps, int(e.success),
                            "" if e.true_success is None else int(e.true_success)])
    return path


def write_json(path: Path, result: dict) -> Path:
    path.write_text(json.dumps(result, indent=2) + "\n")
    return path


def fig9_overlay(path: Path, plan: list[Target], sim: list[EpisodeResult],
                 hil: list[EpisodeResult], hil_label: str, title: str,
                 goal_window_m: tuple[float, float]) -> Path:
    """Fig. 9 style: simulator paths solid, HIL paths dashed, one colour per target."""
    import matplotlib.pyplot as plt

    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    hil_by = {e.index: e for e in hil if e.xy is not None}
    episodes = []
    for i, e in enumerate(x for x in sim if x.xy is not None):
        t, colour = plan[e.index], colours[i % len(colours)]
        h = hil_by.get(e.index)
        h_text = ("not run" if h is None else
                  f"{h.steps}{'' if h.success else ' (no success)'}")
        label = (f"{t.bearing_deg:+.0f}°, {t.distance_m:.1f} m: sim {e.steps}"
                 f"{'' if e.success else ' (no success)'} / {hil_label} {h_text} steps")
        episodes.append({"xy": e.xy, "target": t.xy, "label": label, "color": colour,
                         "style": "-"})
        if h is not None:
            episodes.append({"xy": h.xy, "target": t.xy, "label": None, "color": colour,
                             "style": "--"})
    return trajectories(path, episodes, title, goal_window_m)
