"""``garbi-log plot``: PNGs of a dive (matplotlib, headless).

* ``trajectories_NN.png``: one small panel per episode, seen from above (x north up, y east
  right, as Fig. 9): the robot's path and the target. The path is the emulator's ground
  truth (``/sim/state``) when the log has it, else the vehicle's own LOCAL_POSITION_NED
  (``/vehicle/pose``, no target then). 16 panels a page; a long dive draws at most
  ``max_trajectories`` episodes, spread evenly over it (first and last included).
* ``trajectories_overview.png``: the same paths overlaid (``garbi_hil.view.plots.trajectories``).
* ``returns.png``: the return of every episode in order, with its moving mean and the
  moving success rate: the learning curve of an online-learning dive.
* ``latency.png``: histograms of frame arrival -> MANUAL_CONTROL sent, and of the frame age
  at the command (capture -> command), with p50 and p99 marked.

The per-step topics (ground truth, vehicle pose, latency) are reduced to the few numbers
the plots draw as they are read (:class:`PlotData`), not kept decoded: a million-step
learning dive has millions of them, at over a kilobyte each decoded.
"""

from __future__ import annotations

import bisect
import math
import os
from array import array
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.ticker import MaxNLocator

from garbi_hil.contract import log_topics as topics
from garbi_hil.io.atomic import atomic_save
from garbi_hil.review.fields import integer, number, record, records
from garbi_hil.review.reader import ReviewLog, iter_messages
from garbi_hil.review.summary import add_latencies, latency_arrays
from garbi_hil.review.summary import episodes as episode_list
from garbi_hil.view import plots as paper_plots

plt = paper_plots.plt  # matplotlib with the Agg backend, set up by garbi_hil.view.plots

TOPICS = (topics.EPISODE, topics.LATENCY, topics.SIM_STATE, topics.SIM_RESET,
          topics.VEHICLE_POSE)
PER_PAGE = 16
MAX_COORDINATE_M = 1e6
"""Positions beyond this are not positions (a damaged or foreign log): left out."""
OUTCOME_COLORS = {"success": "tab:green", "timeout": "tab:orange", "aborted": "tab:red",
                  "unfinished": "0.5"}


def _between(times: list[int], start: int | None, end: int | None) -> tuple[int, int]:
    lo = 0 if start is None else bisect.bisect_left(times, start)
    hi = len(times) if end is None else bisect.bisect_right(times, end)
    return lo, hi


def _plain(value: Any, limit: int = 60) -> str:
    """Text from the log or a file name, cut to fit. (It is drawn with mathtext off, see
    ``write_plots``: a ``$`` in it would otherwise start a formula, and fail on a stray
    one.)"""
    text = str(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _position(x, y) -> tuple[float, float] | None:
    x, y = number(x), number(y)
    if x is None or y is None or max(abs(x), abs(y)) > MAX_COORDINATE_M:
        return None
    return x, y


@dataclass(frozen=True, slots=True)
class StateRow:
    """What the plots use of one ``/sim/state`` object."""

    log_time_ns: int
    reset_count: int | None
    """None unless an integer: the count keys the match with sim/reset replies."""
    robot: tuple[float, float] | None
    target: tuple[float, float] | None

    @classmethod
    def of(cls, log_time_ns: int, state: dict) -> StateRow:
        robot, target = record(state.get("robot")), record(state.get("target"))
        return cls(log_time_ns, integer(state.get("reset_count")),
                   _position(robot.get("x_m"), robot.get("y_m")),
                   _position(target.get("x_m"), target.get("y_m")))


@dataclass
class PlotData:
    """A dive log as the plots need it: ``log`` holds the episodes, the sim/reset replies
    (a few records an episode) and the metadata; the per-step topics are reduced as they
    come (``add``) to state rows, pose positions and packed latency floats."""

    log: ReviewLog
    states: list[StateRow] = field(default_factory=list)
    poses: list[tuple[int, tuple[float, float]]] = field(default_factory=list)
    latency: dict[str, array] = field(default_factory=latency_arrays)

    def add(self, m) -> None:
        if m.topic == topics.SIM_STATE:
            if isinstance(m.data, dict):
                self.states.append(StateRow.of(m.log_time_ns, m.data))
        elif m.topic == topics.VEHICLE_POSE:
            xy = _pose_xy(m.data)
            if xy is not None:
                self.poses.append((m.log_time_ns, xy))
        elif m.topic == topics.LATENCY:
            add_latencies(self.latency, m.data)
        else:
            self.log.messages.append(m)

    @classmethod
    def read(cls, path: str | os.PathLike) -> PlotData:
        """The plots' topics of the log at ``path``, reduced as they are read."""
        data = cls(ReviewLog(path=Path(path)))
        for m in iter_messages(path, TOPICS, data.log):
            data.add(m)
        return data

    @classmethod
    def from_log(cls, log: ReviewLog) -> PlotData:
        """The same from a log already in memory (which is left as it is)."""
        data = cls(replace(log, messages=[]))
        for m in log.messages:
            data.add(m)
        return data


def _xy_target(rows: list[StateRow]) -> tuple[list[tuple[float, float]], tuple | None]:
    xy = [r.robot for r in rows if r.robot is not None]
    targets = [r.target for r in rows if r.target is not None]
    return xy, targets[-1] if targets else None


def _pose_xy(pose) -> tuple[float, float] | None:
    """North and east of a ``foxglove.PoseInFrame``; None for anything else."""
    try:
        position = pose.pose.position
        return _position(position.x, position.y)
    except AttributeError:
        return None


def _states_by_reset(eps: list[dict], resets: list[dict],
                     states: list[StateRow]) -> dict[int, list[StateRow]]:
    """Ground truth per episode, matched by the emulator's ``reset_count``.

    The n-th episode that started with a sim/reset belongs to the n-th /sim/reset reply,
    and its states are the run of /sim/state records with that reply's reset_count. (Log
    times cannot decide this: the agent defers its own records while a command is due.)
    A new emulator starts counting again; runs are therefore taken in order."""
    waiting: dict[int, list[int]] = {}
    reset_eps = [i for i, e in enumerate(eps) if e.get("reset")]
    for i, reply in zip(reset_eps, resets, strict=False):
        if isinstance(reply.get("reset_count"), int):
            waiting.setdefault(reply["reset_count"], []).append(i)
    out: dict[int, list] = {}
    run_count, run = None, []

    def close() -> None:
        queue = waiting.get(run_count)
        if run and queue:
            out[queue.pop(0)] = list(run)

    for s in states:
        count = s.reset_count
        if count != run_count:
            close()
            run_count, run = count, []
        run.append(s)
    close()
    return out


def trajectories(data: PlotData | ReviewLog) -> list[dict[str, Any]]:
    """Per episode: ``xy`` (N x 2, north and east in m), ``target`` (x, y) or None,
    ``source``, plus the episode's outcome, return and steps."""
    if isinstance(data, ReviewLog):
        data = PlotData.from_log(data)
    eps = episode_list(data.log)
    states, poses = data.states, data.poses
    truth = bool(states)
    matched = (_states_by_reset(eps, records(data.log.data(topics.SIM_RESET)), states)
               if truth else {})
    times = [r.log_time_ns for r in states] if truth else [t for t, _ in poses]
    out = []
    for i, e in enumerate(eps):
        target = None
        if i in matched:
            xy, target = _xy_target(matched[i])
        else:  # no sim/reset for this episode: the records logged between start and end
            lo, hi = _between(times, e["start_ns"], e["end_ns"])
            if truth:
                xy, target = _xy_target(states[lo:hi])
            else:
                xy = [xy for _, xy in poses[lo:hi]]
        out.append({**e, "xy": np.asarray(xy, dtype=float).reshape(-1, 2), "target": target,
                    "source": "ground truth (/sim/state)" if truth
                    else "vehicle pose (/vehicle/pose)"})
    return out


def _save(fig, path: Path) -> None:
    """Write a figure as PNG atomically (never into a FIFO or over a device node)."""
    try:
        with atomic_save(path, durable=False) as handle:
            fig.savefig(handle, format="png")
    finally:
        plt.close(fig)


def pick(n: int, limit: int) -> list[int]:
    """At most ``limit`` indices out of ``n``, evenly spread, first and last included."""
    if n <= limit:
        return list(range(n))
    if limit <= 1:
        return [n - 1]
    return sorted({round(i * (n - 1) / (limit - 1)) for i in range(limit)})


def _panel(ax, ep: dict[str, Any]) -> None:
    color = OUTCOME_COLORS.get(ep["outcome"], "tab:blue")
    xy = ep["xy"]
    if len(xy):
        ax.plot(xy[:, 1], xy[:, 0], "-", color=color, lw=1.1)
        ax.plot(xy[0, 1], xy[0, 0], marker="^", color="k", ms=5)
        ax.plot(xy[-1, 1], xy[-1, 0], "o", color=color, ms=3)
    if ep["target"] is not None:
        tx, ty = ep["target"]
        ax.plot(ty, tx, "o", ms=8, mfc="red", mec="darkred")
    ret = ep["return"]
    title = f"ep {ep['episode']}: {_plain(ep['outcome'], 24)}"
    if ret is not None:
        title += f", R={ret:.0f}"
    if ep["steps"] is not None:
        title += f", {ep['steps']} steps"
    ax.set_title(title, fontsize=7)
    ax.set_aspect("equal", adjustable="datalim")
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.3)
    if not len(xy):
        ax.text(0.5, 0.5, "no positions logged", ha="center", va="center", fontsize=7,
                transform=ax.transAxes)


def plot_trajectory_pages(eps: list[dict[str, Any]], out_dir: Path, title: str) -> list[Path]:
    paths = []
    pages = [eps[i:i + PER_PAGE] for i in range(0, len(eps), PER_PAGE)]
    for page_no, page in enumerate(pages, start=1):
        cols = min(4, len(page))
        rows = math.ceil(len(page) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols + 0.6, 2.6 * rows + 0.8),
                                 dpi=110, squeeze=False)
        for ax, ep in zip(axes.flat, page, strict=False):
            _panel(ax, ep)
        for ax in list(axes.flat)[len(page):]:
            ax.set_visible(False)
        fig.suptitle(f"{title}\npage {page_no}/{len(pages)}: x north up, y east right [m]; "
                     f"{page[0]['source']}; ▲ start, red: target", fontsize=8)
        fig.tight_layout()
        path = out_dir / f"trajectories_{page_no:02d}.png"
        _save(fig, path)
        paths.append(path)
    return paths


def plot_overview(eps: list[dict[str, Any]], path: Path, title: str) -> Path | None:
    items = []
    for ep in eps:
        if len(ep["xy"]) < 2:
            continue
        items.append({"xy": ep["xy"], "target": ep["target"] or tuple(ep["xy"][-1]),
                      "label": _plain(ep["outcome"], 24),
                      "color": OUTCOME_COLORS.get(ep["outcome"])})
    if not items:
        return None
    with atomic_save(path, durable=False) as handle:
        paper_plots.trajectories(handle, items, title)
    return path


def _moving(values: np.ndarray, window: int) -> np.ndarray:
    out = np.empty(len(values))
    csum = np.cumsum(np.insert(values, 0, 0.0))
    for i in range(len(values)):
        lo = max(0, i + 1 - window)
        out[i] = (csum[i + 1] - csum[lo]) / (i + 1 - lo)
    return out


def plot_returns(eps: list[dict[str, Any]], path: Path, title: str) -> Path:
    done = [e for e in eps if e["return"] is not None and e["outcome"] != "aborted"]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.6), dpi=110, sharex=True,
                                      gridspec_kw={"height_ratios": [3, 1]})
    if done:
        numbers = [e["episode"] for e in done]
        index = (np.array(numbers) if all(isinstance(n, int) for n in numbers)
                 else np.arange(len(done)))
        returns = np.array([float(e["return"]) for e in done])
        success = np.array([1.0 if e["success"] else 0.0 for e in done])
        window = max(3, min(50, len(done) // 5))
        colors = [OUTCOME_COLORS.get(e["outcome"], "tab:blue") for e in done]
        top.scatter(index, returns, s=14 if len(done) < 500 else 3, c=colors, lw=0,
                    zorder=3, label="episode return (green: success, orange: time-out)")
        top.plot(index, _moving(returns, window), color="k", lw=1.4,
                 label=f"moving mean of the last {window}")
        bottom.plot(index, 100.0 * _moving(success, window), color="tab:green", lw=1.2)
        bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
        top.legend(fontsize=8, loc="best", framealpha=0.8)
    else:
        top.text(0.5, 0.5, "no finished episode in this log", ha="center", va="center",
                 transform=top.transAxes)
    top.set_ylabel("return (total reward)")
    top.set_title(title, fontsize=10)
    top.grid(alpha=0.3)
    bottom.set_ylabel("success [%]\n(moving)", fontsize=8)
    bottom.set_ylim(-5, 105)
    bottom.set_xlabel("episode (the agent's numbering)")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    return path


def plot_latency(latency: dict[str, array], path: Path, title: str) -> Path:
    """``latency``: the finite values of each of ``summary.LATENCY_FIELDS``."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for ax, key, label in ((axes[0], "arrival_to_command_ms",
                            "frame arrival -> MANUAL_CONTROL sent [ms]"),
                           (axes[1], "capture_to_command_ms",
                            "frame age at the command (capture -> sent) [ms]")):
        values = np.array(latency[key], dtype=float)
        ax.set_xlabel(label, fontsize=9)
        ax.grid(alpha=0.3)
        if not values.size:
            ax.text(0.5, 0.5, "no latency records", ha="center", va="center",
                    transform=ax.transAxes)
            continue
        p50, p99, p999 = np.percentile(values, [50, 99, 99.9])
        top = max(p999, p99 * 1.1, 1e-3)
        shown = values[values <= top]
        ax.hist(shown, bins=60, color="tab:blue", alpha=0.8)
        for value, name, style in ((p50, "p50", "--"), (p99, "p99", ":")):
            ax.axvline(value, color="k", ls=style, lw=1.0, label=f"{name} {value:.2f} ms")
        over = values.size - shown.size
        note = f"n={values.size:,}" + (f", {over} above {top:.1f} ms not shown" if over else "")
        ax.set_title(note, fontsize=8)
        ax.set_ylabel("commands")
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return path


def write_plots(path: str | os.PathLike, out_dir: str | os.PathLike,
                max_trajectories: int = 64,
                data: PlotData | ReviewLog | None = None) -> list[Path]:
    """All the PNGs of a dive log into ``out_dir``; returns their paths. ``data``: the log
    already read (``PlotData.read``, or a ``ReviewLog`` with :data:`TOPICS`), if it was."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if data is None:
        data = PlotData.read(path)
    elif isinstance(data, ReviewLog):
        data = PlotData.from_log(data)
    with plt.rc_context({"text.parse_math": False}):  # text from the log is text
        return _write_plots(path, out_dir, max_trajectories, data)


def _write_plots(path, out_dir: Path, max_trajectories: int, data: PlotData) -> list[Path]:
    name = _plain(Path(path).name)
    log = data.log
    config = log.agent_meta_dict("config")
    eps = trajectories(data)
    chosen = [eps[i] for i in pick(len(eps), max(1, max_trajectories))]
    written: list[Path] = []
    if chosen:
        shown = (f"{len(chosen)} of {len(eps)} episodes" if len(chosen) < len(eps)
                 else f"{len(eps)} episodes")
        written += plot_trajectory_pages(chosen, out_dir, f"{name}: trajectories, {shown}")
        overview = plot_overview(chosen, out_dir / "trajectories_overview.png",
                                 f"{name}: {shown}, seen from above")
        if overview is not None:
            written.append(overview)
    mode = "online learning" if config.get("learn") else "fixed policy"
    if config.get("learn"):
        learner = log.agent_meta_dict("learner") or config
        mode += (f" (OLPOMDP alpha {_plain(learner.get('alpha'), 16)}, "
                 f"beta {_plain(learner.get('beta'), 16)})")
    written.append(plot_returns(eps, out_dir / "returns.png",
                                f"{name}: return per episode, {mode}"))
    written.append(plot_latency(data.latency, out_dir / "latency.png",
                                f"{name}: command latency"))
    return written
