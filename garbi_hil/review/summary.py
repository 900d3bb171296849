"""``garbi-log summary``: one table for a dive, from its MCAP log.

What each figure is, and where it comes from:

Dive
    duration          wall clock from the first to the last message of the log.
    control steps     ``/agent/reward`` records (one per completed step), and the dive time
                      they stand for: steps x the control period (simulated time in
                      lockstep, wall time in real time).
    episodes          ``/agent/episode`` ``end`` events; ``aborted`` (vehicle lost) and a
                      started but unfinished last episode are counted apart.
    successes, mean return   over the ended episodes.
    time target lost  steps whose reward event is ``lost`` (the agent's own perception did
                      not see the target) x the control period.
Link
    frames received   ``/perception/detection`` records (one per frame the agent decoded).
    frames dropped    gaps in the frame sequence numbers, counted as the agent counts them.
    command latency   ``/agent/latency`` ``arrival_to_command_ms``: frame arrival at the
                      agent -> MANUAL_CONTROL sent; ``capture_to_command_ms`` is the frame
                      age at the command.
    failsafes         the vehicle's STATUSTEXTs of severity CRITICAL or worse (ArduSub and
                      the emulator announce every failsafe so), and how often its HEARTBEAT
                      entered MAV_STATE_CRITICAL/EMERGENCY.
    reconnects        ``/agent/link`` ``reconnected`` events (and ``vehicle_lost``).
Pilot (what the pilot, or a second ground station, did; ``/agent/link`` events)
    pilot disarms     ``disarmed_by_pilot``: disarms the agent did not ask for and no
                      failsafe explains; the dive ended there. ``disarmed_by_failsafe``
                      are the failsafe's (also counted in failsafes).
    mode changes      ``mode_changed``: the vehicle's mode as its HEARTBEAT reported it;
                      ``paused`` counts the times the agent held off in another mode.
    overrides         ``override``: the vehicle's reported outputs stopped showing the
                      agent's commands (another GCS or RC override won the thrusters).

Only these topics are decoded (``reader.iter_messages``), so a one-hour log takes seconds.
The per-step topics (reward, latency, detection: three or more records a step) are folded
into a few numbers each as they are read (:class:`StepStats`), not kept: decoded, a record
holds about 1.4 kB, and a million-step learning dive has over three million of them. Every
field is read through ``fields``: a record or value of the wrong type (a log from another
tool, a damaged file) counts as missing, it never stops the summary.
"""

from __future__ import annotations

import os
import time
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes as contract_episodes
from garbi_hil.contract.messages import MAX_FRAME_SEQ_GAP
from garbi_hil.review.fields import integer, number, record, records, text
from garbi_hil.review.reader import ReviewLog, iter_messages

TOPICS = (topics.EPISODE, topics.REWARD, topics.LATENCY, topics.DETECTION,
          topics.LINK, topics.mavlink_in("HEARTBEAT"), topics.mavlink_in("STATUSTEXT"))
STEP_TOPICS = frozenset((topics.REWARD, topics.LATENCY, topics.DETECTION))
"""Topics with a record (or more) per step: folded into :class:`StepStats`, not kept."""
MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 5, 6
MAV_SEVERITY_CRITICAL = 2
DEFAULT_CONTROL_PERIOD_S = 0.1


def _percentiles(values: array) -> dict[str, Any]:
    arr = np.frombuffer(values, dtype=float) if len(values) else np.empty(0)
    if not arr.size:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(arr, [50, 99])
    return {"n": int(arr.size), "p50": float(p50), "p99": float(p99), "max": float(arr.max())}


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(ns / 1e9))


def control_period_s(log: ReviewLog) -> float:
    task = record(log.agent_meta_dict("params").get("task"))
    period = number(task.get("control_period_s"))
    return period if period is not None and period > 0 else DEFAULT_CONTROL_PERIOD_S


def episodes(log: ReviewLog) -> list[dict[str, Any]]:
    """One item per episode, in log order (``garbi_hil.contract.episodes``, as dicts): start
    and end (log time and step), outcome (``success``, ``timeout``, ``aborted`` or
    ``unfinished``), return and steps."""
    return [e.to_dict() for e in contract_episodes(log)]


def frame_drops(seqs: list[int], last: int | None = None) -> int:
    """Gaps in the frame sequence numbers, as the agent counts them: a sequence that goes
    back is a new vehicle, and a jump of more than MAX_FRAME_SEQ_GAP a discontinuity (a
    forged frame, another vehicle), not dropped frames. ``last`` is the number before
    ``seqs``, if any."""
    dropped = 0
    for seq in seqs:
        if last is not None and last + 1 < seq <= last + 1 + MAX_FRAME_SEQ_GAP:
            dropped += seq - last - 1
        last = seq
    return dropped


LATENCY_FIELDS = ("arrival_to_command_ms", "capture_to_command_ms")
"""The ``/agent/latency`` fields the review keeps, as packed floats."""


def latency_arrays() -> dict[str, array]:
    return {name: array("d") for name in LATENCY_FIELDS}


def add_latencies(into: dict[str, array], data: Any) -> None:
    """Append the finite :data:`LATENCY_FIELDS` of one latency record (if it is an object)."""
    if isinstance(data, dict):
        for name, values in into.items():
            value = number(data.get(name))
            if value is not None:
                values.append(value)


@dataclass
class StepStats:
    """What the summary needs of the per-step topics, one record at a time: counts, the
    frame-drop tally as the agent keeps it, and the two latencies as packed floats (8 bytes
    each, for their percentiles)."""

    steps: int = 0
    lost_steps: int = 0
    latency_records: int = 0
    lockstep: bool = False
    latency: dict[str, array] = field(default_factory=latency_arrays)
    frames: int = 0
    frames_dropped: int = 0
    _last_seq: int | None = None

    def add(self, topic: str, data: Any) -> None:
        if not isinstance(data, dict):
            return  # a record that is not an object counts as missing
        if topic == topics.REWARD:
            self.steps += 1
            self.lost_steps += data.get("event") == "lost"
        elif topic == topics.LATENCY:
            self.latency_records += 1
            self.lockstep = self.lockstep or bool(data.get("lockstep"))
            add_latencies(self.latency, data)
        elif topic == topics.DETECTION:
            self.frames += 1
            seq = integer(data.get("seq"))
            if seq is not None:
                self.frames_dropped += frame_drops([seq], self._last_seq)
                self._last_seq = seq


def read_for_summary(path: str | os.PathLike) -> tuple[ReviewLog, StepStats]:
    """The summary's topics of the log at ``path``: the per-step ones folded into
    :class:`StepStats` as they are read, the others (episodes, link events, the vehicle's
    HEARTBEAT and STATUSTEXT: a few per episode or per second) kept in the log."""
    log, stats = ReviewLog(path=Path(path)), StepStats()
    for m in iter_messages(path, TOPICS, log):
        if m.topic in STEP_TOPICS:
            stats.add(m.topic, m.data)
        else:
            log.messages.append(m)
    return log, stats


def step_stats(log: ReviewLog) -> StepStats:
    """:class:`StepStats` of a log already in memory."""
    stats = StepStats()
    for m in log.messages:
        if m.topic in STEP_TOPICS:
            stats.add(m.topic, m.data)
    return stats


def summarize(path: str | os.PathLike, log: ReviewLog | None = None) -> dict[str, Any]:
    """The summary of a dive log as a JSON-ready dict (see the module docstring). ``log``,
    if given, is the log already read (with at least :data:`TOPICS`)."""
    path = Path(path)
    if log is None:
        log, stats = read_for_summary(path)
    else:
        stats = step_stats(log)
    rep = log.report
    config = log.agent_meta_dict("config")
    period = control_period_s(log)
    eps = episodes(log)
    ended = [e for e in eps if e["outcome"] not in ("unfinished", "aborted")]
    returns = [float(e["return"]) for e in ended if e["return"] is not None]
    lockstep = stats.lockstep if stats.latency_records else (
        config.get("clock") == "lockstep")
    target = integer(config.get("target_system"), 1)
    statustexts = [s for s in records(log.data(topics.mavlink_in("STATUSTEXT")))
                   if record(s.get("_header")).get("srcSystem", target) == target]
    critical_texts = [str(s.get("text", "")) for s in statustexts
                      if integer(s.get("severity"), 7) <= MAV_SEVERITY_CRITICAL]
    critical_entries, was_critical = 0, False
    for hb in records(log.data(topics.mavlink_in("HEARTBEAT"))):
        if record(hb.get("_header")).get("srcSystem", target) != target:
            continue
        critical = integer(hb.get("system_status"), 0) in (MAV_STATE_CRITICAL,
                                                           MAV_STATE_EMERGENCY)
        critical_entries += critical and not was_critical
        was_critical = critical
    link_events = [e.get("event") for e in records(log.data(topics.LINK))]
    agent_summary = log.metadata.get("garbi-agent-summary")
    return {
        "log": {
            "path": str(path), "size_bytes": rep.size_bytes, "complete": rep.complete,
            "state": rep.state(), "read_bytes": rep.read_bytes, "error": rep.error,
            "messages": rep.messages, "salvaged_messages": rep.salvaged_messages,
            "bad_chunks": rep.bad_chunks, "bad_records": rep.bad_records,
            "undecodable": log.undecodable,
            "topics": dict(sorted(rep.message_counts.items())),
        },
        "dive": {
            "start_utc": _utc(rep.start_ns), "end_utc": _utc(rep.end_ns),
            "duration_s": rep.duration_s,
            "clock": "lockstep" if lockstep else "realtime",
            "learn": bool(config.get("learn", False)),
            "vehicle_id": text(config.get("vehicle_id")) or None,
            "policy": log.metadata.get("garbi-agent", {}).get("policy_path") or (
                "from scratch" if config.get("from_scratch") else None),
            "control_period_s": period,
            "steps": stats.steps,
            "steps_time_s": stats.steps * period,
            "episodes": len(ended),
            "episodes_aborted": sum(e["outcome"] == "aborted" for e in eps),
            "episodes_unfinished": sum(e["outcome"] == "unfinished" for e in eps),
            "successes": sum(e["success"] for e in ended),
            "success_rate": (sum(e["success"] for e in ended) / len(ended)) if ended else None,
            "mean_return": float(np.mean(returns)) if returns else None,
            "return_min": min(returns) if returns else None,
            "return_max": max(returns) if returns else None,
            "target_lost_steps": stats.lost_steps,
            "target_lost_s": stats.lost_steps * period,
            "target_lost_fraction": stats.lost_steps / stats.steps if stats.steps else None,
            "stop_reason": (agent_summary or {}).get("stop_reason") or (
                None if rep.complete else "crash (log truncated)"),
        },
        "link": {
            "frames_received": stats.frames,
            "frames_dropped": stats.frames_dropped,
            "latency_ms": _percentiles(stats.latency["arrival_to_command_ms"]),
            "frame_age_ms": _percentiles(stats.latency["capture_to_command_ms"]),
            "failsafes": len(critical_texts) if statustexts else critical_entries,
            "failsafe_texts": critical_texts,
            "heartbeat_critical_entries": critical_entries,
            "reconnects": link_events.count("reconnected"),
            "vehicle_lost": link_events.count("vehicle_lost"),
            "marker_timeouts": link_events.count("marker_timeout"),
            "pilot_disarms": link_events.count("disarmed_by_pilot"),
            "failsafe_disarms": link_events.count("disarmed_by_failsafe"),
            "mode_changes": link_events.count("mode_changed"),
            "paused": link_events.count("paused"),
            "overrides": link_events.count("override"),
        },
        "agent_summary": agent_summary,
    }


def _num(value: Any, fmt: str = "{:.1f}", none: str = "n/a") -> str:
    return none if value is None else fmt.format(value)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    total = int(round(seconds))
    h, rest = divmod(total, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d} ({total} s)"


def format_summary(s: dict[str, Any]) -> str:
    """The summary as one plain-text table."""
    lg, d, k = s["log"], s["dive"], s["link"]
    size_mb = lg["size_bytes"] / 1e6
    lines = [f"{lg['path']}: {size_mb:.1f} MB, {lg['messages']:,} messages, {lg['state']}"]
    if not lg["complete"]:
        extra = f", {lg['salvaged_messages']:,} of them from the cut chunk" \
            if lg["salvaged_messages"] else ""
        lines.append(f"  (figures below cover the readable part{extra}; "
                     "`garbi-log recover` rewrites it as a valid file)")
    mode = d["clock"] + (", online learning" if d["learn"] else "")
    if d["policy"]:
        mode += f", policy {Path(d['policy']).name}"
    lat, age = k["latency_ms"], k["frame_age_ms"]
    frames = k["frames_received"]
    drop_pct = 100.0 * k["frames_dropped"] / (frames + k["frames_dropped"]) if frames else 0.0
    ended = d["episodes"]
    extra_eps = ", ".join(x for x in (
        f"{d['episodes_aborted']} aborted" if d["episodes_aborted"] else "",
        f"{d['episodes_unfinished']} unfinished" if d["episodes_unfinished"] else "") if x)
    failsafe = str(k["failsafes"])
    if k["failsafe_texts"]:
        texts = sorted(set(k["failsafe_texts"]))
        failsafe += " (" + "; ".join(texts[:3]) + (" ..." if len(texts) > 3 else "") + ")"
    rows = [
        ("Dive", "start (UTC)", d["start_utc"] or "n/a"),
        ("", "duration (wall clock)", _duration(d["duration_s"])),
        ("", "mode", mode),
        ("", "control steps", f"{d['steps']:,} x {d['control_period_s']:g} s = "
                               f"{_duration(d['steps_time_s'])} of dive"),
        ("", "episodes", f"{ended}" + (f" ended ({extra_eps})" if extra_eps else "")),
        ("", "successes", f"{d['successes']}" + (
            f" ({100 * d['success_rate']:.1f} %)" if d["success_rate"] is not None else "")),
        ("", "mean return", _num(d["mean_return"]) + (
            f" (min {d['return_min']:.0f}, max {d['return_max']:.0f})"
            if d["return_min"] is not None else "")),
        ("", "time with target lost", f"{_duration(d['target_lost_s'])}" + (
            f" ({100 * d['target_lost_fraction']:.1f} % of steps)"
            if d["target_lost_fraction"] is not None else "")),
        ("Link", "frames received", f"{frames:,}"),
        ("", "frames dropped", f"{k['frames_dropped']:,} ({drop_pct:.2f} %)"),
        ("", "command latency p50 / p99",
         f"{_num(lat['p50'], '{:.2f}')} / {_num(lat['p99'], '{:.2f}')} ms "
         f"(frame arrival -> MANUAL_CONTROL sent, n={lat['n']:,})"),
        ("", "frame age p50 / p99",
         f"{_num(age['p50'], '{:.2f}')} / {_num(age['p99'], '{:.2f}')} ms "
         "(capture -> command)"),
        ("", "failsafes", failsafe),
        ("", "reconnects", f"{k['reconnects']} (vehicle lost {k['vehicle_lost']}x)"),
        ("Pilot", "pilot disarms", str(k["pilot_disarms"]) + (
            f" (and {k['failsafe_disarms']} by a failsafe)" if k["failsafe_disarms"] else "")),
        ("", "mode changes", f"{k['mode_changes']} (agent paused {k['paused']}x)"),
        ("", "overrides", f"{k['overrides']} (vehicle outputs not the agent's commands)"),
    ]
    w1 = max(len(r[0]) for r in rows)
    w2 = max(len(r[1]) for r in rows)
    lines += [f"  {a:<{w1}}  {b:<{w2}}  {c}" for a, b, c in rows]
    return "\n".join(lines)


def summarize_folder(folder: str | os.PathLike) -> dict[str, Any]:
    """Every ``*.mcap`` below ``folder`` (a season of dives, a fleet's logs): one summary
    each, and the totals. A file that cannot be read gets a row with its error instead of
    stopping the rest."""
    from garbi_hil.review.mcap_records import LogError

    paths = sorted(Path(folder).rglob("*.mcap"))
    dives, failed = [], []
    for path in paths:
        try:
            dives.append(summarize(path))
        except LogError as exc:
            failed.append({"path": str(path), "error": str(exc)})
    ended = sum(d["dive"]["episodes"] for d in dives)
    successes = sum(d["dive"]["successes"] for d in dives)
    returns = [d["dive"]["mean_return"] * d["dive"]["episodes"] for d in dives
               if d["dive"]["mean_return"] is not None]
    weights = sum(d["dive"]["episodes"] for d in dives if d["dive"]["mean_return"] is not None)
    return {"folder": str(folder), "dives": dives, "unreadable": failed,
            "totals": {"logs": len(paths), "read": len(dives), "episodes": ended,
                       "successes": successes,
                       "success_rate": successes / ended if ended else None,
                       "mean_return": sum(returns) / weights if weights else None,
                       "steps": sum(d["dive"]["steps"] for d in dives),
                       "failsafes": sum(d["link"]["failsafes"] for d in dives),
                       "pilot_disarms": sum(d["link"]["pilot_disarms"] for d in dives),
                       "overrides": sum(d["link"]["overrides"] for d in dives),
                       "vehicle_lost": sum(d["link"]["vehicle_lost"] for d in dives)}}


def format_folder(result: dict[str, Any]) -> str:
    """One row per dive, then the totals."""
    head = ("log", "vehicle", "state", "duration", "episodes", "success", "mean return",
            "frames dropped", "latency p50 ms", "failsafes", "lost")
    rows = [head]
    for s in result["dives"]:
        d, k = s["dive"], s["link"]
        name = str(Path(s["log"]["path"]).relative_to(result["folder"]))
        rows.append((name, d.get("vehicle_id") or "-", s["log"]["state"].split(" (")[0],
                     _duration(d["duration_s"]), str(d["episodes"]),
                     "n/a" if d["success_rate"] is None else f"{100 * d['success_rate']:.1f} %",
                     _num(d["mean_return"]), f"{k['frames_dropped']:,}",
                     _num(k["latency_ms"].get("p50"), "{:.2f}"), str(k["failsafes"]),
                     str(k["vehicle_lost"])))
    for f in result["unreadable"]:
        rows.append((str(Path(f["path"]).relative_to(result["folder"])), "-", "unreadable",
                     *["-"] * 8))
    t = result["totals"]
    rows.append(("total", f"{t['read']}/{t['logs']} logs", "", "", str(t["episodes"]),
                 "n/a" if t["success_rate"] is None else f"{100 * t['success_rate']:.1f} %",
                 _num(t["mean_return"]), "", "", str(t["failsafes"]), str(t["vehicle_lost"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
