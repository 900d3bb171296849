"""Figures in the paper's style (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def learning_curves(path: Path, curves: dict[str, dict[str, np.ndarray]], bin_size: int,
                    title: str, reference_level: float | None = -40.0,
                    xscale: str = "linear") -> Path:
    """Fig. 8 style: mean over runs of the binned return, with a band per curve.

    ``curves[label]`` holds ``episode`` (bin ends), ``mean``, ``low`` and ``high``."""
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=120)
    ax.set_xscale(xscale)
    for label, c in curves.items():
        line, = ax.plot(c["episode"], c["mean"], lw=1.2, label=label, color=c.get("color"),
                        ls=c.get("ls", "-"))
        ax.fill_between(c["episode"], c["low"], c["high"], color=line.get_color(),
                        alpha=c.get("band_alpha", 0.15), lw=0)
    if reference_level is not None:
        ax.axhline(reference_level, color="0.4", ls="--", lw=0.8,
                   label=f"paper's best ≈ {reference_level:g}")
    ax.set_xlabel("episode")
    ax.set_ylabel(f"total reward per episode (mean of bins of {bin_size})")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def trajectories(path: Path, episodes: list[dict], title: str,
                 goal_window_m: tuple[float, float] | None = None) -> Path:
    """Fig. 9 style: robot paths to fixed targets, seen from above (x north up, y east right).

    Each item has ``xy`` (N x 2 robot positions), ``target`` (x, y), ``label`` and optional
    ``style`` (a matplotlib line style)."""
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, ep in enumerate(episodes):
        color = ep.get("color", colors[i % len(colors)])
        xy = np.asarray(ep["xy"])
        ax.plot(xy[:, 1], xy[:, 0], ep.get("style", "-"), color=color, lw=1.2,
                label=ep.get("label"))
        ax.plot(xy[-1, 1], xy[-1, 0], "o", color=color, ms=3)
        tx, ty = ep["target"]
        ax.plot(ty, tx, "o", ms=9, mfc="red", mec="darkred")
        # A faint line from where the robot stopped to its target shows the stand-off.
        ax.plot([xy[-1, 1], ty], [xy[-1, 0], tx], ":", color=color, lw=0.6)
    ax.plot(0, 0, marker=(3, 0, 0), ms=12, color="k")
    ax.set_aspect("equal")
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    if goal_window_m is not None:
        title += f"\n(success: target centred at {goal_window_m[0]:.2f}–{goal_window_m[1]:.2f} m)"
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if labels:
        unique = dict(zip(labels, handles, strict=False))
        ax.legend(unique.values(), unique.keys(), fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
