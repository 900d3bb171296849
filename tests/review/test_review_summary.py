"""garbi-log summary on real dive logs (finished and SIGKILLed), and on small synthetic logs
that hold what a lockstep dive on loopback never shows: failsafes, reconnects, dropped
frames."""

from __future__ import annotations

import json
import math

import pytest
import review_harness
from mcap.reader import make_reader

from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.contract import log_topics as topics
from garbi_hil.review import cli
from garbi_hil.review.reader import read_dive_log
from garbi_hil.review.summary import format_summary, frame_drops, summarize


def percentile(values, q):
    """Linear interpolation between closest ranks (numpy's default), written out here."""
    ordered = sorted(values)
    rank = q / 100 * (len(ordered) - 1)
    low = math.floor(rank)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (rank - low)


def official_counts(path):
    """Messages per topic, from the mcap library's indexed reader (a finished log)."""
    counts = {}
    with open(path, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


@pytest.mark.timeout(120)
def test_summary_agrees_with_the_agent(learn, capsys):
    s = summarize(learn.log)
    agent = s["agent_summary"]  # what the agent itself counted, written at exit
    d, k = s["dive"], s["link"]
    assert s["log"]["complete"] and s["log"]["error"] is None
    assert d["episodes"] == int(agent["episodes"]) == review_harness.LEARN_EPISODES
    assert d["successes"] == int(agent["successes"])
    assert math.isclose(d["mean_return"], float(agent["mean_return"]), abs_tol=1e-9)
    assert d["steps"] == int(agent["steps"])
    assert k["frames_received"] == int(agent["frames"])
    assert k["frames_dropped"] == int(agent["frames_dropped"]) == 0
    assert math.isclose(k["latency_ms"]["p50"], float(agent["latency_ms_median"]), rel_tol=1e-9)
    # p50, p99 and max recomputed from the raw records
    full = read_dive_log(learn.log)
    raw = [x["arrival_to_command_ms"] for x in full.data(topics.LATENCY)]
    assert k["latency_ms"]["n"] == len(raw) == d["steps"]
    assert k["latency_ms"]["p50"] == pytest.approx(percentile(raw, 50), rel=1e-12)
    assert k["latency_ms"]["p99"] == pytest.approx(percentile(raw, 99), rel=1e-12)
    assert k["latency_ms"]["max"] == max(raw)
    age = [x["capture_to_command_ms"] for x in full.data(topics.LATENCY)]
    assert k["frame_age_ms"]["p99"] == pytest.approx(percentile(age, 99), rel=1e-12)
    assert k["reconnects"] == int(agent["reconnects"]) == 0 and k["failsafes"] == 0
    assert d["clock"] == "lockstep" and d["learn"] is True
    assert d["steps_time_s"] == pytest.approx(d["steps"] * 0.1)
    # time lost: the steps whose reward event says the agent did not see the target
    lost = sum(r["event"] == "lost" for r in full.data(topics.REWARD))
    assert d["target_lost_steps"] == lost
    times = [m.log_time_ns for m in full.messages]
    assert d["duration_s"] == (max(times) - min(times)) / 1e9
    # every topic counted, as the mcap library's own indexed reader counts them
    assert s["log"]["topics"] == official_counts(learn.log)
    assert s["log"]["messages"] == len(full.messages) == sum(s["log"]["topics"].values())
    assert d["steps"] == s["log"]["topics"][topics.REWARD]

    assert cli.main(["summary", str(learn.log)]) == 0
    table = capsys.readouterr().out
    for label in ("duration", "episodes", "successes", "mean return", "time with target lost",
                  "frames received", "frames dropped", "command latency p50 / p99",
                  "failsafes", "reconnects", "finished"):
        assert label in table, label
    assert cli.main(["summary", str(learn.log), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["dive"] == d


@pytest.mark.timeout(120)
def test_summary_of_a_sigkilled_dive_says_truncated(killed, capsys):
    assert cli.main(["summary", str(killed.log)]) == 0
    out = capsys.readouterr().out
    assert "TRUNCATED" in out and "garbi-log recover" in out
    s = summarize(killed.log)
    assert not s["log"]["complete"] and s["agent_summary"] is None
    assert s["dive"]["stop_reason"] == "crash (log truncated)"
    full = read_dive_log(killed.log)
    assert s["log"]["messages"] == len(full.messages) and full.undecodable == 0
    rewards = full.data(topics.REWARD)
    assert s["dive"]["steps"] == len(rewards) > 20
    assert [r["step"] for r in rewards] == list(range(rewards[0]["step"],
                                                      rewards[0]["step"] + len(rewards)))
    assert s["link"]["frames_received"] == len(full.data(topics.DETECTION)) > 20


def synthetic(path):
    """What the agent logs around a failsafe, a lost vehicle and a reconnection."""
    log = DiveLogWriter(path)
    log.add_metadata("garbi-agent", {"config": {"target_system": 1, "learn": False},
                                     "params": {"task": {"control_period_s": 0.1}}})
    t = 1_000_000_000_000

    def hb(status, src=1, dt=0):
        log.write_json(topics.mavlink_in("HEARTBEAT"), {"system_status": status, "_header": {
            "srcSystem": src}}, t + dt)

    hb(4)
    hb(5, dt=1)   # failsafe: CRITICAL
    hb(5, dt=2)
    hb(4, dt=3)
    hb(5, src=7, dt=4)  # another system: ignored
    log.write_json(topics.mavlink_in("STATUSTEXT"), {"severity": 2, "text":
                   "Lost manual control, thrusters neutral", "_header": {"srcSystem": 1}}, t)
    log.write_json(topics.mavlink_in("STATUSTEXT"), {"severity": 6, "text": "Arming motors",
                                              "_header": {"srcSystem": 1}}, t)
    for event in ("connected", "vehicle_lost", "reconnected", "vehicle_lost", "reconnected"):
        log.write_json(topics.LINK, {"event": event, "detail": "{}"}, t)
    for seq in (0, 1, 2, 5, 6, 0, 1, 3):  # 2 + 1 dropped; the new vehicle starts again at 0
        log.write_json(topics.DETECTION, {"seq": seq}, t)
    log.write_json(topics.EPISODE, {"event": "start", "episode": 0, "step": 0}, t)
    for i, event in enumerate(("step", "lost", "lost", "step")):
        log.write_json(topics.REWARD, {"step": i, "event": event}, t + i)
    log.write_json(topics.EPISODE, {"event": "aborted", "episode": 0, "return": -4.0,
                                      "success": False, "steps": 4}, t + 5)
    log.write_json(topics.EPISODE, {"event": "start", "episode": 1, "step": 4}, t + 6)
    log.write_json(topics.EPISODE, {"event": "end", "episode": 1, "return": -10.0,
                                      "success": True, "steps": 10, "reason": "success"}, t + 7)
    log.write_json(topics.EPISODE, {"event": "start", "episode": 2, "step": 14}, t + 8)
    log.finish()
    return path


@pytest.mark.timeout(30)
def test_failsafes_reconnects_drops_and_episode_outcomes(tmp_path):
    s = summarize(synthetic(tmp_path / "s.mcap"))
    k, d = s["link"], s["dive"]
    assert k["failsafes"] == 1 and k["failsafe_texts"] == ["Lost manual control, thrusters neutral"]
    assert k["heartbeat_critical_entries"] == 1
    assert k["reconnects"] == 2 and k["vehicle_lost"] == 2
    assert k["frames_received"] == 8 and k["frames_dropped"] == 3
    assert d["episodes"] == 1 and d["successes"] == 1 and d["mean_return"] == -10.0
    assert d["episodes_aborted"] == 1 and d["episodes_unfinished"] == 1
    assert d["target_lost_steps"] == 2 and d["target_lost_s"] == pytest.approx(0.2)
    table = format_summary(s)
    assert "Lost manual control" in table and "1 aborted" in table
    assert frame_drops([]) == 0 and frame_drops([3, 4, 9]) == 4


@pytest.mark.timeout(120)
def test_a_long_dive_is_summarized_without_holding_its_step_records(tmp_path):
    """A million-step learning dive has over three million per-step records (reward,
    latency, detection); held decoded they would need gigabytes. The summary folds them
    as it reads: its memory must not grow with them, and its figures must still be exact."""
    import tracemalloc

    steps = 8_000
    path = tmp_path / "long.mcap"
    log = DiveLogWriter(path)
    log.add_metadata("garbi-agent", {"config": {"target_system": 1, "clock": "lockstep"},
                                     "params": {"task": {"control_period_s": 0.1}}})
    t = 1_000_000_000_000
    log.write_json(topics.EPISODE, {"event": "start", "episode": 0, "step": 0}, t)
    arrivals, seq = [], 0
    for i in range(steps):
        now = t + i * 1_000_000
        seq += 2 if i % 1000 == 999 else 1  # one frame dropped every thousand
        log.write_json(topics.DETECTION, {
            "seq": seq, "found": True, "visible": True, "u_px": 160.5 + i % 7,
            "v_px": 120.25, "radius_px": 11.5, "area_px": 415.0, "truncated": False,
            "fx": 0.2, "fy": -0.05, "capture_ns": now, "arrival_ns": now + 300_000,
            "processing_us": 812.5, "reset_count": 1, "sim_time_s": i * 0.1}, now)
        arrival = 0.5 + (i % 97) / 10
        arrivals.append(arrival)
        log.write_json(topics.LATENCY, {
            "seq": seq, "capture_to_command_ms": arrival + 1.0,
            "arrival_to_command_ms": arrival, "marker_to_command_ms": 0.4,
            "lockstep": True, "sent_ns": now + 900_000}, now)
        log.write_json(topics.REWARD, {"step": i, "reward": -1.0,
                                       "event": "lost" if i % 10 == 0 else "step",
                                       "success": False, "timeout": False}, now)
    log.write_json(topics.EPISODE, {"event": "end", "episode": 0, "return": -float(steps),
                                    "success": False, "steps": steps, "reason": "timeout"},
                   t + steps * 1_000_000)
    log.finish()

    tracemalloc.start()
    try:
        s = summarize(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    d, k = s["dive"], s["link"]
    assert d["steps"] == steps and d["target_lost_steps"] == steps // 10
    assert d["clock"] == "lockstep" and d["episodes"] == 1
    assert k["frames_received"] == steps and k["frames_dropped"] == steps // 1000
    assert k["latency_ms"]["n"] == steps
    assert k["latency_ms"]["p50"] == pytest.approx(percentile(arrivals, 50))
    assert k["latency_ms"]["p99"] == pytest.approx(percentile(arrivals, 99))
    assert k["frame_age_ms"]["max"] == pytest.approx(max(arrivals) + 1.0)
    # 24,000 records held decoded take about 30 MB (seen: 111 MB for 90,000); folded, the
    # summary peaked under 1 MB
    assert peak < 8e6, f"summary peaked at {peak / 1e6:.1f} MB for {3 * steps} step records"
