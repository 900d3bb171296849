"""The figures of the adapt study (``studies.adapt.run``), matplotlib, headless."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from studies.adapt.tables import ORDER  # noqa: E402

COLORS = {"fixed": "0.35"}


def moving_average(r: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` episodes along the last axis (valid part only)."""
    c = np.cumsum(np.pad(r, [(0, 0)] * (r.ndim - 1) + [(1, 0)]), axis=-1)
    return (c[..., window:] - c[..., :-window]) / window


def adapt_figure(path: Path, figure: dict, window: int, modes: set[str] | None = None,
                 title: str = "Shipped policy over the HIL link (lockstep): online learning "
                              "vs fixed; band = range over seeds",
                 ylim: tuple[float, float] | None = None) -> Path:
    """One panel per setting: moving-average return of each mode, mean over seeds, band =
    range over seeds; the dashed line is the simulator on the same targets."""
    curves = {name: {m: r for m, r in c.items() if modes is None or m in modes}
              for name, c in figure["curves"].items()}
    curves = {name: c for name, c in curves.items() if len(c) > (1 if modes else 0)}
    names = [s for s in ORDER if s in curves] + [s for s in curves if s not in ORDER]
    cols = min(3, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.4 * rows), dpi=110,
                             squeeze=False, sharey=True)
    palette = iter(plt.rcParams["axes.prop_cycle"].by_key()["color"])
    colors = dict(COLORS)
    for ax, name in zip(axes.ravel(), names, strict=False):
        for mode, r in curves[name].items():
            ma = moving_average(r, min(window, r.shape[1]))
            x = np.arange(ma.shape[1]) + min(window, r.shape[1])
            if mode not in colors:
                colors[mode] = next(palette)
            ax.plot(x, ma.mean(0), color=colors[mode], lw=1.3,
                    label=f"{mode} ({r.shape[0]} seeds)")
            ax.fill_between(x, ma.min(0), ma.max(0), color=colors[mode], alpha=0.15, lw=0)
        ax.axhline(figure["sim"][name], color="k", ls="--", lw=0.9, label="simulator")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("episode")
        if ylim is not None:
            ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel(f"return (moving mean of {window})")
    axes.ravel()[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def scratch_figure(path: Path, s: dict) -> Path:
    """HIL learning from scratch (one line per seed) over the fast trainer's mean and
    2.5–97.5 % spread over runs, in bins of episodes."""
    x = np.array(s["bin_end"])
    fig, ax = plt.subplots(figsize=(8, 4.6), dpi=110)
    ax.fill_between(x, s["trainer_p2_5"], s["trainer_p97_5"], color="C0", alpha=0.15, lw=0,
                    label=f"garbi-train faithful: 2.5–97.5 % of {s['trainer_runs']} runs")
    ax.plot(x, s["trainer_mean"], color="C0", lw=1.5, label="garbi-train faithful: mean")
    for i in range(len(s["seeds"])):
        ax.plot(x, s["hil_bins"][i], color="C3", lw=1.2, marker="o", ms=3,
                label="HIL (lockstep), same initial weights" if i == 0 else None)
        same = s.get("trainer_same_seed_bins")
        if same is not None:
            ax.plot(x, same[i], color="C0", lw=0.9, ls=":",
                    label="garbi-train, same seed" if i == 0 else None)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (mean of bins of {s['bin']})")
    ax.set_title("From scratch: OLPOMDP over the HIL link vs the fast trainer "
                 "(faithful, α = 1e-4, β = 0.95)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def diff_figure(path: Path, figure: dict, window: int) -> Path:
    """Learning − fixed, paired per episode (same target, same seed): its moving mean over
    seeds (band = range over seeds), one line per setting; the gap to the simulator would be
    closed where a line reaches that setting's dashed level (simulator − fixed)."""
    fig, ax = plt.subplots(figsize=(8, 4.6), dpi=110)
    names = [s for s in ORDER if s in figure["curves"]]
    for i, name in enumerate(names):
        c = figure["curves"][name]
        if "fixed" not in c or "learn" not in c:
            continue
        d = c["learn"] - c["fixed"][:c["learn"].shape[0], :c["learn"].shape[1]]
        ma = moving_average(d, window)
        x = np.arange(ma.shape[1]) + window
        color = f"C{i}"
        ax.plot(x, ma.mean(0), color=color, lw=1.2, label=name)
        ax.fill_between(x, ma.min(0), ma.max(0), color=color, alpha=0.08, lw=0)
        gap = figure["gap"].get(name)
        if gap is not None and gap > 1.5:
            ax.axhline(gap, color=color, ls="--", lw=0.8)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"learning − fixed (moving mean of {window})")
    ax.set_title("Online learning (α = 1e-4) minus the same dives without it; dashed: the "
                 "gap to the simulator", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left", ncol=3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
