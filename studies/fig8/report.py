"""Collect garbi-train result folders into docs/results: one figure, one table, the files.

    python -m studies.fig8.report --run faithful=runs/fig8-faithful \\
        --run trace-reset=runs/fig8-tuned --out docs/results
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np

from garbi_hil.plots import learning_curves, plt


def read_curve(path: Path) -> dict[float, dict[str, np.ndarray]]:
    columns: dict[float, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    with path.open() as handle:
        for row in csv.DictReader(handle):
            beta = float(row["beta"])
            for key in ("episode", "mean", "p10", "p90"):
                columns[beta][key].append(float(row[key]))
    return {b: {"episode": np.array(c["episode"]), "mean": np.array(c["mean"]),
                "low": np.array(c["p10"]), "high": np.array(c["p90"])}
            for b, c in columns.items()}


def fmt_episodes(value) -> str:
    return "not reached" if value is None else f"{value:,}"


def table_rows(label: str, summary: dict) -> list[str]:
    rows = []
    for beta, s in summary["per_beta"].items():
        rows.append(
            f"| {label} | {float(beta):g} | {s['final_mean_return']:.1f} ± "
            f"{s['final_std_across_runs']:.1f} | {s['final_median_return']:.1f} | "
            f"{100 * s['final_success_rate']:.1f} % | {s['best_bin_mean']:.1f} | "
            f"{fmt_episodes(s['episodes_to_minus_100'])} | "
            f"{fmt_episodes(s['episodes_to_minus_50'])} | "
            f"{s.get('runs_final_above_minus_50', '–')} |")
    return rows


TABLE_HEAD = [
    "| set-up | β | final return (mean ± sd across runs) | median run | success | best bin "
    "| episodes to −100 | episodes to −50 | runs ≥ −50 |",
    "|---|---|---|---|---|---|---|---|---|",
]


def collect_run(item: str, family: str, out: Path, curves: dict, band_alpha: float,
                extra_files: tuple[str, ...] = ()) -> tuple[str, Path, dict]:
    """One ``LABEL=FOLDER`` of garbi-train output: copy its summary and curve (and
    ``extra_files``) into ``out`` under the label, add one curve per beta, shaded in the
    colour map ``family``, to ``curves``, and return (label, folder, summary)."""
    label, _, folder_text = item.partition("=")
    folder = Path(folder_text)
    summary = json.loads((folder / "summary.json").read_text())
    shutil.copy(folder / "summary.json", out / f"summary-{label}.json")
    shutil.copy(folder / "curve.csv", out / f"curve-{label}.csv")
    for name in extra_files:
        stem, dot, ext = name.rpartition(".")
        shutil.copy(folder / name, out / f"{stem}-{label}{dot}{ext}")
    per_beta = read_curve(folder / "curve.csv")
    shades = plt.get_cmap(family)(np.linspace(0.55, 0.95, len(per_beta)))
    for shade, (beta, c) in zip(shades, per_beta.items(), strict=True):
        curves[f"{label}, β = {beta:g}"] = {**c, "color": shade, "band_alpha": band_alpha}
    return label, folder, summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", required=True, metavar="LABEL=DIR",
                    help="a garbi-train output folder and its label (repeatable)")
    ap.add_argument("--out", type=Path, default=Path("docs/results"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    curves, lines, bin_size = {}, list(TABLE_HEAD), 40
    families = ("Blues", "Oranges", "Greens", "Purples", "Reds")
    for family, item in zip(families * 4, args.run, strict=False):
        label, _, summary = collect_run(item, family, args.out, curves, 0.08, ("fig8.png",))
        bin_size = summary["config"]["bin_size"]
        lines += table_rows(label, summary)
    learning_curves(args.out / "fig8.png", curves, bin_size,
                    "OLPOMDP on GARBI target reaching: mean over runs, bins of "
                    f"{bin_size} episodes (band: 10–90 % of runs)")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {args.out}/fig8.png, table.md, summary-*.json, curve-*.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
