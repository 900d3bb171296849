"""The agent flies the emulator through BlueOS's Zenoh keys alone (``--link zenoh`` against
``garbi-emulator --blueos``): no MAVLink socket between them, and the dive is the same as
over UDP, episode for episode."""

from __future__ import annotations

import json
import socket
import subprocess

import pytest
from agent_harness import Processes, free_port
from rule_dive import RULE_OUTCOMES, outcomes, rule_policy

from garbi_hil.contract import log_topics as topics
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import PYTHON, environment

EPISODES = 4


@pytest.mark.timeout(150)
def test_agent_flies_the_emulator_over_blueos_zenoh_keys(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the emulator's only socket link serves (udpin:) and nobody talks to it: every
    # MAVLink byte the agent sees comes over Zenoh
    silent = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    log = tmp_path / "dive.mcap"
    with Processes() as procs:
        procs.start(["-m", "firmware_emulator", "--blueos", "--lockstep", "--seed", "11",
                     "--mavlink", silent, "--zenoh-listen", endpoint],
                    tmp_path / "emu.log", name="emulator")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh", endpoint,
             "--policy", str(rule_policy(tmp_path / "rule.npz")), "--episodes",
             str(EPISODES), "--seed", "11", "--log", str(log)],
            env=environment(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "up on Zenoh mavlink_raw/out|in" in done.stdout
    dive = read_dive_log(log)
    assert dive.complete and dive.error is None
    assert outcomes(dive) == RULE_OUTCOMES[:EPISODES]  # as over UDP
    for kind in ("HEARTBEAT", "COMMAND_ACK", "ATTITUDE", "SYS_STATUS"):
        assert dive.data(topics.mavlink_in(kind)), kind
    summary = dive.metadata[topics.SUMMARY_METADATA]
    drops = dive.meta_json(topics.SUMMARY_METADATA, "mavlink_zenoh_drops")
    assert drops == {"oversize": 0, "bad_frame": 0, "unsigned": 0, "overwritten": 0,
                     "tx_errors": 0}, summary


@pytest.mark.timeout(60)
def test_no_vehicle_on_the_blueos_keys_is_a_one_line_link_error(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Processes() as procs:  # an emulator without --blueos: camera yes, MAVLink no
        procs.start(["-m", "firmware_emulator", "--mavlink",
                     f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                     "--zenoh-listen", endpoint], tmp_path / "emu.log", name="emulator")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh", endpoint,
             "--connect-timeout", "3", "--episodes", "1", "--log", str(tmp_path / "d.mcap")],
            env=environment(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 3, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no MAVLink heartbeat" in lines[0], done.stderr


@pytest.mark.timeout(150)
def test_no_reset_dive_over_blueos_keys_follows_the_real_vehicle_protocol(tmp_path):
    """As on a real BlueOS vehicle: MAVLink over Zenoh and nobody asks sim/reset. The first
    episode starts from the world as it is, once the target is in view."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    silent = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    log = tmp_path / "dive.mcap"
    with Processes() as procs:
        procs.start(["-m", "firmware_emulator", "--blueos", "--lockstep", "--seed", "11",
                     "--mavlink", silent, "--zenoh-listen", endpoint],
                    tmp_path / "emu.log", name="emulator")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh", endpoint,
             "--policy", str(rule_policy(tmp_path / "rule.npz")), "--no-reset",
             "--episodes", "1", "--start-frames", "3", "--progress", "--log", str(log)],
            env=environment(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "holding neutral before episode 0" in done.stdout
    dive = read_dive_log(log)
    assert dive.complete and dive.error is None
    records = dive.data(topics.EPISODE)
    assert [(e["event"], e["reset"]) for e in records] == [("start", False), ("end", False)]
    assert records[-1]["reason"] in ("success", "timeout", "lost")
    assert not dive.data(topics.SIM_RESET)  # never asked
    events = [e["event"] for e in dive.data(topics.LINK)]
    assert events.count("episode_hold") == 1 and events.count("episode_ready") == 1
    summary = dive.metadata[topics.SUMMARY_METADATA]
    assert dive.meta_json(topics.SUMMARY_METADATA, "marker_timeouts") == 0, summary
    assert dive.meta_json(topics.SUMMARY_METADATA, "bad_input_total") == 0, summary


@pytest.mark.timeout(150)
def test_signed_dive_over_blueos_keys(tmp_path):
    """MAVLink 2 signing on the Zenoh link: both ends keyed, every message checked."""
    key = tmp_path / "key"
    key.write_text("a passphrase for the tether")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    silent = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    log, stats = tmp_path / "dive.mcap", tmp_path / "stats.json"
    with Processes() as procs:
        emu = procs.start(["-m", "firmware_emulator", "--blueos", "--lockstep", "--seed",
                           "11", "--mavlink", silent, "--zenoh-listen", endpoint,
                           "--signing-key", str(key), "--stats-json", str(stats)],
                          tmp_path / "emu.log", name="emulator")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh", endpoint,
             "--policy", str(rule_policy(tmp_path / "rule.npz")), "--episodes", "2",
             "--seed", "11", "--signing-key", str(key), "--log", str(log)],
            env=environment(), capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert emu.stop() == 0
    assert "(signed)" in done.stdout
    dive = read_dive_log(log)
    assert outcomes(dive) == RULE_OUTCOMES[:2]
    signing = dive.meta_json(topics.SUMMARY_METADATA, "signing")
    assert signing["replayed"] == 0
    zenoh_link = json.loads(stats.read_text())["links"][-1]
    assert zenoh_link["handled"] > 20 and zenoh_link["unsigned"] == 0
    assert zenoh_link["bad_signature"] == 0 and zenoh_link["replayed"] == 0


@pytest.mark.timeout(150)
def test_a_pilot_disarm_over_mavlink_in_during_a_hold_ends_the_dive(tmp_path):
    """A BlueOS-style pilot: a second ground station speaking the crate's JSON on mavlink/in
    disarms the vehicle while the agent holds before an episode (waiting for a go button
    that never comes). The dive ends, no episode starts, and the vehicle stays disarmed."""
    import time

    import zenoh
    from blueos_json import GCS_HEARTBEAT, Inbox, arm_json, put_json

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    silent = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    log, out = tmp_path / "dive.mcap", tmp_path / "agent.log"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with Processes() as procs:
        procs.start(["-m", "firmware_emulator", "--blueos", "--seed", "5", "--mavlink", silent,
                     "--zenoh-listen", endpoint], tmp_path / "emu.log", name="emulator")
        agent = procs.start(["-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh",
                             endpoint, "--no-reset", "--go-button", "3", "--progress",
                             "--policy", str(rule_policy(tmp_path / "rule.npz")),
                             "--log", str(log)], out, name="agent")
        end = time.monotonic() + 60
        while time.monotonic() < end and not (out.exists() and "holding neutral"
                                              in out.read_text()):
            time.sleep(0.1)
        assert "holding neutral" in out.read_text(), out.read_text()
        with zenoh.open(conf) as s:
            beats = Inbox(s, "mavlink/1/1/HEARTBEAT")
            put_json(s, GCS_HEARTBEAT)
            put_json(s, arm_json(0.0))  # the pilot's disarm
            assert agent.wait(20) == 0, out.read_text()
            time.sleep(1.5)  # the agent is gone; nobody re-arms

            def disarmed(_key, data):
                return "MAV_MODE_FLAG_SAFETY_ARMED" not in json.loads(data)["message"][
                    "base_mode"]
            assert beats.wait(disarmed, 5.0, keepalive=lambda: put_json(s, GCS_HEARTBEAT))
            beats.sub.undeclare()
    dive = read_dive_log(log)
    assert dive.complete
    assert not [e for e in dive.data(topics.EPISODE) if e["event"] == "start"]
    events = [e["event"] for e in dive.data(topics.LINK)]
    assert "episode_hold" in events and "disarmed_by_pilot" in events, events
    assert "episode_ready" not in events
    assert [m for m in dive.data(topics.COMMAND) if (m["x"], m["r"]) != (0, 0)] == []


@pytest.mark.timeout(150)
def test_agent_flies_through_the_blueos_keys_alone_camera_and_mavlink(tmp_path):
    """Issue 17: nothing but BlueOS's keys between the two: MAVLink on mavlink_raw/out|in
    and the camera as H.264 CompressedVideo on video/<vehicle-id>/stream, which --blueos
    turns on by itself. Real time, as a real vehicle runs."""
    from video_dives import NEAR, check_dive
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    silent = f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    log = tmp_path / "dive.mcap"
    plan = tmp_path / "resets.json"
    plan.write_text(NEAR)
    with Processes() as procs:
        procs.start(["-m", "firmware_emulator", "--blueos", "--seed", "11",
                     "--mavlink", silent, "--zenoh-listen", endpoint],
                    tmp_path / "emu.log", name="emulator")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", "--link", "zenoh", "--zenoh", endpoint,
             "--camera", "blueos:video/garbi/stream", "--resets", str(plan),
             "--policy", str(rule_policy(tmp_path / "rule.npz")), "--connect-timeout", "15",
             "--log", str(log)],
            env=environment(), capture_output=True, text=True, timeout=120)
    back = check_dive(done, log, 2)
    assert "up on Zenoh mavlink_raw/out|in" in done.stdout
    assert "frame size 320x240 from the stream" in done.stdout
    dive = read_dive_log(log)
    assert not dive.data(topics.CAMERA_IMAGE), "a JPEG frame: the contract's camera was used"
    assert back["summary"]["camera"]["decoded"] > 10
