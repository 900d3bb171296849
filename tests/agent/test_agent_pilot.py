"""The pilot comes first (issue 16 B, C6): a second ground station on MAVProxy's default ids
(255/190) disarms the vehicle, switches it to SURFACE, or drives it, while the agent dives;
and a camera that stops after a reset. Real processes: the emulator and the agent as
subprocesses, the second GCS as a real pymavlink connection to one more emulator link."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _emulator_harness import command, connect_client, gcs_heartbeat, wait_msg
from agent_harness import Link, Processes, free_port, wait_for
from rule_dive import real_time_rule_dive, rule_policy
from synthetic_frames import render

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.messages import FrameAttachment
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.link.pymavlink_adapter import mavlink2 as m
from garbi_hil.review.reader import read_dive_log
from garbi_hil.review.summary import format_summary, summarize

SURFACE, MANUAL = 9, 19


def events(log, name: str) -> list[dict]:
    return [e for e in log.data(topics.LINK) if e["event"] == name]


def heartbeats(gcs, seconds: float) -> list:
    """Every vehicle HEARTBEAT the second GCS hears for ``seconds`` (it keeps its own
    heartbeat going meanwhile, as MAVProxy does)."""
    out, end, next_hb = [], time.monotonic() + seconds, 0.0
    while (now := time.monotonic()) < end:
        if now >= next_hb:
            gcs_heartbeat(gcs)
            next_hb = now + 0.5
        msg = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == 1:
            out.append(msg)
    return out


def armed(hb) -> bool:
    return bool(hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)


@contextmanager
def dive_with_second_gcs(tmp_path: Path, *agent_args: str):
    """A real-time dive, and a second GCS (255/190, MAVProxy's defaults) on its own
    emulator link, once the agent has armed the vehicle and driven it for a while."""
    with real_time_rule_dive(tmp_path, *agent_args) as (agent, _link, gcs_port, log_path, out):
        gcs = connect_client(gcs_port)
        assert wait_msg(gcs, "HEARTBEAT", 5.0, cond=armed,
                        keepalive=lambda: gcs_heartbeat(gcs)) is not None
        heartbeats(gcs, 2.0)  # mid-dive
        try:
            yield agent, gcs, log_path, out
        finally:
            gcs.close()


@pytest.mark.timeout(120)
def test_a_pilot_disarm_ends_the_dive_and_is_never_undone(tmp_path):
    with dive_with_second_gcs(tmp_path) as (agent, gcs, log_path, out):
        ack = command(gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        after = heartbeats(gcs, 6.0)
        assert len(after) >= 4
        assert not any(armed(hb) for hb in after[1:]), "the agent re-armed the vehicle"
        assert agent.wait(timeout=20) == 0
    text = out.read_text()
    assert "disarmed by the pilot" in text and "not re-arming" in text
    log = read_dive_log(log_path)
    disarms = events(log, "disarmed_by_pilot")
    assert len(disarms) == 1 and "Disarmed by command" in json.loads(
        disarms[0]["detail"])["statustext"]
    assert not events(log, "disarmed_by_failsafe")
    # nothing asked the vehicle to arm after the pilot's disarm
    arm_cmds = [c for c in log.data(topics.mavlink_out("COMMAND_LONG"))
                if c["command"] == m.MAV_CMD_COMPONENT_ARM_DISARM and c["param1"] == 1.0]
    assert len(arm_cmds) == 1
    aborted = [e for e in log.data(topics.EPISODE) if e["event"] == topics.EPISODE_ABORTED]
    assert aborted and aborted[-1]["reason"].startswith("disarmed by the pilot")
    summary = summarize(log_path)
    assert summary["link"]["pilot_disarms"] == 1
    assert summary["dive"]["stop_reason"].startswith("disarmed by the pilot")
    assert int(log.metadata[topics.SUMMARY_METADATA]["pilot_disarms"]) == 1
    assert "pilot disarms" in format_summary(summary)


@pytest.mark.timeout(120)
def test_another_mode_pauses_the_agent_until_its_own_comes_back(tmp_path):
    with dive_with_second_gcs(tmp_path, "--learn") as (agent, gcs, log_path, out):
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SURFACE)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        heartbeats(gcs, 3.0)
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: "going on" in out.read_text(), 10)
        heartbeats(gcs, 2.0)
        agent.send_signal(2)
        assert agent.wait(timeout=20) == 0
    log = read_dive_log(log_path)
    changes = [json.loads(e["detail"]) for e in events(log, "mode_changed")]
    assert [(c["mode"], c["paused"]) for c in changes] == [("SURFACE", True),
                                                            ("MANUAL", False)]
    assert len(events(log, "paused")) == 1 and len(events(log, "resumed")) == 1
    # The pause runs from the first SURFACE heartbeat the agent read to the first MANUAL
    # one after it: at most one command (neutral), no step scored, nothing learned.
    hbs = [m_ for m_ in log.on(topics.mavlink_in("HEARTBEAT"))
           if m_.data["_header"]["srcSystem"] == 1]
    start = next(h.log_time_ns for h in hbs if h.data["custom_mode"] == SURFACE)
    end = next(h.log_time_ns for h in hbs
               if h.log_time_ns > start and h.data["custom_mode"] == MANUAL)
    sent = [c.data for c in log.on(topics.mavlink_out("MANUAL_CONTROL"))
            if start < c.log_time_ns < end]
    assert len(sent) <= 1 and all((c["x"], c["r"]) == (0, 0) for c in sent)
    assert not [r for r in log.on(topics.REWARD) if start < r.log_time_ns < end]
    assert not [w for w in log.on(topics.WEIGHTS) if start < w.log_time_ns < end]
    aborted = [e for e in log.data(topics.EPISODE) if e["event"] == topics.EPISODE_ABORTED]
    assert [e["reason"] for e in aborted] == ["mode SURFACE"]
    # it went on afterwards: steps scored again in MANUAL
    assert [r for r in log.on(topics.REWARD) if r.log_time_ns > end]
    summary = summarize(log_path)
    assert summary["link"]["mode_changes"] == 2 and summary["dive"]["episodes_aborted"] == 1
    assert "mode changes" in format_summary(summary)


@pytest.mark.timeout(120)
def test_a_second_gcs_driving_is_logged_as_an_override(tmp_path):
    with dive_with_second_gcs(tmp_path) as (agent, gcs, log_path, out):
        intruder_ns = time.time_ns()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:  # sticks centred, 25 Hz, as a joystick GCS sends
            gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)
            time.sleep(0.04)
        heartbeats(gcs, 1.5)
        agent.send_signal(2)
        assert agent.wait(timeout=20) == 0
    log = read_dive_log(log_path)
    overrides = [e for e in log.on(topics.LINK) if e.data["event"] == "override"]
    assert overrides, "the second GCS's commands went unnoticed"
    assert all(e.log_time_ns > intruder_ns for e in overrides), "an override without one"
    detail = json.loads(overrides[0].data["detail"])
    # SERVO_OUTPUT_RAW or RC_CHANNELS (the vehicle streams both): either shows centred sticks
    assert detail["source"] in ("servo", "rc") and detail["reported"] == [1500, 1500]
    assert events(log, "override_ended")
    agent_summary = log.metadata[topics.SUMMARY_METADATA]
    assert int(agent_summary["overrides"]) == len(overrides)
    assert int(agent_summary["override_samples"]) > 0
    summary = summarize(log_path)
    assert summary["link"]["overrides"] == len(overrides)
    assert "overrides" in format_summary(summary)


@pytest.mark.timeout(120)
def test_an_episode_without_a_frame_of_its_own_is_never_a_success(tmp_path):
    """C6: the camera stops once the reset is answered; the last frame (of the episode
    before) shows a success. Nothing of the new episode was observed, so no success."""
    keys = VehicleKeys("garbi")
    link, cam_port = Link(), free_port()
    endpoint = f"tcp/127.0.0.1:{cam_port}"
    log_path = tmp_path / "c6.mcap"
    out = tmp_path / "agent.log"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    resets = {"n": 0}
    with zenoh.open(conf) as session, Processes() as procs:
        def on_reset(query):
            resets["n"] += 1
            n = resets["n"]
            asked = json.loads(query.payload.to_bytes()) if query.payload else {}
            query.reply(keys.reset, json.dumps({
                "ok": True, "reset_count": n, "step": 0,
                "query_id": asked.get("query_id"),  # it answers this query, as the emulator
                "state": {"sim_time_s": 0.0, "step": 0, "reset_count": n,
                          "robot": {"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0}}}))

        queryable = session.declare_queryable(keys.reset, on_reset)
        pub = session.declare_publisher(keys.image)
        image = render(1.4, 0.0, np.random.default_rng(0))  # f_x 0.32: a success
        # the vehicle's MAVLink side is the real emulator; its camera is on other keys
        procs.emulator(link, "--vehicle-id", "elsewhere", log=tmp_path / "emu.log")
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--log", str(log_path), "--clock", "realtime", "--episodes", "2",
                            "--zenoh", endpoint, log=out)
        seq, t0 = 0, time.monotonic()
        while agent.poll() is None and time.monotonic() - t0 < 60:
            if resets["n"] == 0:  # frames until the first reset is answered, then none
                seq += 1
                pub.put(image, attachment=FrameAttachment(
                    seq, seq * 0.08, time.time_ns(), 0, 320, 240).to_bytes())
            time.sleep(0.08)
        assert agent.wait(timeout=20) == 0, out.read_text()
        queryable.undeclare()
        pub.undeclare()
    assert resets["n"] >= 2
    log = read_dive_log(log_path)
    assert events(log, "no_frame_after_reset")
    eps = log.data(topics.EPISODE)
    assert not any(e["success"] for e in eps)
    assert not log.data(topics.REWARD), "a step was scored on a frame of another episode"
    summary = summarize(log_path)
    assert summary["dive"]["successes"] == 0 and summary["dive"]["episodes"] == 0
    assert summary["dive"]["episodes_aborted"] == 2
    assert int(log.metadata[topics.SUMMARY_METADATA]["episodes_unobserved"]) == 2


def test_override_watch_tolerates_lag_and_reads_rc_channels():
    """The comparison itself, on both sources: a report one or two commands late is the
    agent's, a report of neutral while it thrusts is not, once 3 of 5 say so."""
    from garbi_hil.agent.pump import OverrideWatch, expected_outputs

    assert expected_outputs(0.5, 0.3, "rc") == (1700, 1620)  # ArduSub: 1500 + 400 x
    assert expected_outputs(0.5, 0.3, "servo") == (1820, 1580)  # port, starboard
    watch, t = OverrideWatch(), 0.0
    commands = [(0.5, 0.3), (-0.5, 0.3), (0.5, -0.3), (-0.5, -0.3)] * 5
    for i, (surge, yaw) in enumerate(commands):  # reports two periods late: no override
        t = i * 0.1
        watch.commanded(t, surge, yaw)
        if i >= 2:
            late = commands[i - 2]
            assert watch.observe(t + 0.05, "rc", expected_outputs(*late, "rc")) is None
    changes = []
    for _ in range(6):  # a second GCS holds the sticks centred
        t += 0.1
        watch.commanded(t, 0.5, 0.3)
        changes.append(watch.observe(t + 0.05, "rc", (1500, 1500)))
    assert changes[:3] == [None, None, "start"] and "end" not in changes
    for _ in range(5):
        t += 0.1
        watch.commanded(t, 0.5, 0.3)
        changes.append(watch.observe(t + 0.05, "rc", (1700, 1620)))
    assert changes[-1] == "end" and watch.mismatched == 6


@pytest.mark.timeout(150)
@pytest.mark.parametrize("rearm", [False, True])
def test_a_failsafe_disarm_is_re_armed_only_when_configured(tmp_path, rearm):
    """The pilot switches to SURFACE; the agent sends nothing, and the vehicle's
    pilot-input failsafe (set to disarm) disarms it. That is a failsafe's disarm, not the
    pilot's: by default the dive ends disarmed; with --rearm-after-failsafe the agent
    re-arms once its mode is back."""
    extra = ("--rearm-after-failsafe",) if rearm else ()
    with dive_with_second_gcs(tmp_path, *extra) as (agent, gcs, log_path, out):
        for name, value in (("FS_PILOT_TIMEOUT", 0.5), ("FS_PILOT_INPUT", 2.0)):
            gcs.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
            assert wait_msg(gcs, "PARAM_VALUE", 3.0, cond=lambda p, n=name, v=value: p.param_id == n
                            and abs(p.param_value - v) < 1e-6) is not None
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SURFACE)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        assert wait_msg(gcs, "HEARTBEAT", 5.0, cond=lambda hb: not armed(hb),
                        keepalive=lambda: gcs_heartbeat(gcs)) is not None
        heartbeats(gcs, 1.5)
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        after = heartbeats(gcs, 4.0)
        assert any(armed(hb) for hb in after) == rearm
        if rearm:
            agent.send_signal(2)
        assert agent.wait(timeout=20) == 0
    log = read_dive_log(log_path)
    failsafe = events(log, "disarmed_by_failsafe")
    assert len(failsafe) == 1 and not events(log, "disarmed_by_pilot")
    assert "Lost manual control" in json.loads(failsafe[0]["detail"])["statustext"]
    summary = summarize(log_path)
    assert summary["link"]["failsafe_disarms"] == 1 and summary["link"]["pilot_disarms"] == 0
    assert summary["link"]["failsafes"] >= 1
    if not rearm:
        assert summary["dive"]["stop_reason"].startswith("disarmed by a vehicle failsafe")
