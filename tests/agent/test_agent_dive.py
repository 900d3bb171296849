"""The agent and the emulator as real processes on a real loopback link (lockstep).

One seeded dive per policy; its MCAP log is read back with the mcap library and checked
for every topic, every message decoding, perception accuracy against the emulator's
ground truth, latency records and the metadata record.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from agent_harness import Link, Processes, run_agent
from mcap.reader import make_reader
from rule_dive import RULE_EPISODES, RULE_OUTCOMES, outcomes, rule_policy

from garbi_hil.agent import perception
from garbi_hil.contract import log_topics as topics
from garbi_hil.io.policy_file import shipped_policy_path
from garbi_hil.review.reader import read_dive_log

ALWAYS_TOPICS = {
    topics.CAMERA_IMAGE, topics.CAMERA_INFO, topics.DETECTION, topics.FEATURES,
    topics.ACTION_PROBABILITIES, topics.ACTION, topics.COMMAND, topics.REWARD,
    topics.EPISODE, topics.LATENCY, topics.LINK, topics.VEHICLE_POSE, topics.SIM_STATE,
    topics.SIM_POSE, topics.SIM_STEP, topics.SIM_RESET, topics.SIM_THRUSTERS,
    *map(topics.mavlink_in, ("HEARTBEAT", "COMMAND_ACK", "ATTITUDE", "LOCAL_POSITION_NED",
                             "SERVO_OUTPUT_RAW", "SYS_STATUS", "SYSTEM_TIME")),
    *map(topics.mavlink_out, ("HEARTBEAT", "COMMAND_LONG", "MANUAL_CONTROL")),
}
LEARN_TOPICS = {topics.WEIGHTS, topics.LEARNER}

SHIPPED_EPISODES = 20
SHIPPED_OUTCOMES = [(-33, 15), (-11, 12), (-19, 20), (-72, 16), (-13, 14), (-12, 13),
                    (-17, 18), (-13, 14), (-11, 12), (-9, 10), (-19, 20), (-11, 12), (-11, 12),
                    (-74, 18), (-7, 8), (-14, 15), (-14, 15), (-18, 19), (-17, 18), (0, 1)]
"""The same for the shipped policy, greedy, seed 21: 20 of 20 successes (the fast simulator
gives 100 % over 1,000 episodes, policies/README.md)."""


def dive(tmp_path: Path, policy: Path, episodes: int, seed: int = 11, *extra: str):
    link = Link()
    log = tmp_path / "dive.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", str(seed), log=tmp_path / "emu.log")
        done = run_agent(link, "--policy", str(policy), "--episodes", str(episodes),
                         "--seed", str(seed), "--log", str(log), *extra, timeout=90)
    assert done.returncode == 0, done.stderr
    return done, read_dive_log(log), log


def check_log(log, path: Path, episodes: int) -> dict:
    assert log.complete and log.error is None
    assert log.undecodable == 0
    missing = ALWAYS_TOPICS - log.topics
    assert not missing, f"topics missing from the dive log: {sorted(missing)}"
    # the official indexed reader agrees on the finished file, and every message decodes
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(log.messages)
    assert log.channels[topics.CAMERA_IMAGE] == "foxglove.CompressedImage"
    assert log.channels[topics.VEHICLE_POSE] == "foxglove.PoseInFrame"
    frame = log.data(topics.CAMERA_IMAGE)[0]
    assert frame.format == "jpeg" and frame.data[:2] == b"\xff\xd8"
    meta = log.metadata[topics.AGENT_METADATA]
    assert len(meta["policy_sha256"]) == 64
    assert log.meta_json(topics.AGENT_METADATA, "config")["episodes"] == episodes
    assert "pymavlink" in log.meta_json(topics.AGENT_METADATA, "versions")
    ends = [e for e in log.data(topics.EPISODE) if e["event"] == "end"]
    assert len(ends) == episodes
    # each step: one set of features, probabilities, action, reward, latency
    n = len(log.data(topics.REWARD))
    for topic in (topics.FEATURES, topics.ACTION_PROBABILITIES, topics.ACTION,
                  topics.LATENCY):
        assert len(log.data(topic)) == n
    for p in log.data(topics.ACTION_PROBABILITIES):
        assert math.isclose(sum(p["probabilities"]), 1.0, rel_tol=1e-9)
    return {"ends": ends, "steps": n}


def perception_errors(log) -> np.ndarray:
    """Detections at the sim times where the emulator's ground truth was also taken."""
    truth = {(round(s["sim_time_s"], 6), s["reset_count"]): s for s in log.data(topics.SIM_STATE)}
    rows = []
    for d in log.data(topics.DETECTION):
        s = truth.get((round(d["sim_time_s"], 6), d["reset_count"]))
        if s is not None:
            rows.append((d["visible"], s["visible"], d["fx"], s["fx"], d["fy"], s["fy"]))
    return rows


@pytest.mark.timeout(120)
def test_lockstep_dive_with_rule_policy(tmp_path):
    policy = rule_policy(tmp_path / "rule.npz")
    done, log, path = dive(tmp_path, policy, RULE_EPISODES)
    check_log(log, path, RULE_EPISODES)
    assert outcomes(log) == RULE_OUTCOMES
    assert "episodes" in done.stdout and "logging to" in done.stdout
    # perception against the emulator's ground truth
    rows = perception_errors(log)
    assert len(rows) >= 30
    both = [r for r in rows if r[0] and r[1]]
    assert sum(r[0] != r[1] for r in rows) <= 0.02 * len(rows)
    fx_err = np.abs([r[2] - r[3] for r in both])
    fy_err = np.abs([r[4] - r[5] for r in both])
    assert fx_err.max() <= perception.FX_TOLERANCE
    assert fy_err.max() <= perception.FY_TOLERANCE
    # lockstep: one command per marker, and the agent saw every frame
    summary = log.metadata[topics.SUMMARY_METADATA]
    assert int(summary["frames_dropped"]) == 0 and int(summary["marker_timeouts"]) == 0
    # the dive ended with thrusters neutral and a disarm
    last_cmd = log.data(topics.mavlink_out("MANUAL_CONTROL"))[-1]
    assert (last_cmd["x"], last_cmd["r"], last_cmd["z"]) == (0, 0, 500)
    assert log.data(topics.mavlink_out("COMMAND_LONG"))[-1]["param1"] == 0.0


@pytest.mark.timeout(120)
def test_lockstep_dive_with_shipped_policy(tmp_path):
    policy = shipped_policy_path()
    assert policy.is_file(), f"the shipped policy {policy} is missing"
    _, log, path = dive(tmp_path, policy, SHIPPED_EPISODES, 21, "--greedy")
    check_log(log, path, SHIPPED_EPISODES)
    assert outcomes(log) == SHIPPED_OUTCOMES


@pytest.mark.timeout(60)
def test_help_lists_every_option():
    out = subprocess.run([sys.executable, "-m", "garbi_hil.agent.cli", "--help"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0
    for flag in ("--link", "--zenoh", "--vehicle-id", "--learn", "--alpha", "--beta",
                 "--checkpoint", "--resume", "--greedy", "--log", "--episodes", "--duration",
                 "--signing-key"):
        assert flag in out.stdout


@pytest.mark.timeout(60)
def test_realtime_10hz_and_frame_age(tmp_path):
    """Real time: a command every 100 ms, each from a frame at most one camera period
    (80 ms) plus the processing latency old."""
    link = Link()
    log_path = tmp_path / "rt.mcap"
    with Processes() as procs:
        procs.emulator(link, "--seed", "2", log=tmp_path / "emu.log")
        done = run_agent(link, "--policy", str(rule_policy(tmp_path / "rule.npz")),
                         "--duration", "3", "--log", str(log_path), timeout=40)
    assert done.returncode == 0, done.stderr
    log = read_dive_log(log_path)
    assert log.complete
    lat = log.data(topics.LATENCY)
    assert len(lat) >= 25 and not any(x["lockstep"] for x in lat)
    sent = np.array([c["sent_ns"] for c in log.data(topics.COMMAND)[:-1]]) / 1e6
    period = np.diff(sent)
    assert abs(np.median(period) - 100.0) < 3.0
    age = np.array([x["capture_to_command_ms"] for x in lat])
    camera_period_ms = 1000.0 / 12.5
    assert np.median(age) < camera_period_ms
    assert np.percentile(age, 95) <= camera_period_ms + 15.0


@pytest.mark.timeout(150)
def test_lockstep_dive_is_deterministic_for_a_seed(tmp_path):
    """Same seeds, same dive: every feature, action and reward, step for step. The agent
    waits for the frames a sim/step marker names, so callback order cannot change it."""
    runs = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        _, log, _ = dive(tmp_path / name, shipped_policy_path(), 6, 5)
        runs.append([(f["frame_seq"], f["f_x"], f["f_y"], a["action"], r["reward"])
                     for f, a, r in zip(log.data(topics.FEATURES), log.data(topics.ACTION),
                                        log.data(topics.REWARD), strict=True)])
    assert len(runs[0]) > 30
    assert runs[0] == runs[1]
