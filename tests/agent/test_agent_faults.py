"""What goes wrong, over the real link: bad input, no vehicle, signals, SIGKILL, a vehicle
that disappears and comes back, and MAVLink signing."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from agent_harness import REPO, Link, Processes, run_agent, wait_for
from rule_dive import rule_policy

from garbi_hil.agent.cli import main as agent_main
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes
from garbi_hil.io.policy_file import load_policy, save_policy, shipped_policy_path
from garbi_hil.link.pymavlink_adapter import mavlink2
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import PYTHON, environment, free_port


def one_line(text: str) -> bool:
    return len(text.strip().splitlines()) == 1 and "Traceback" not in text


@pytest.mark.timeout(60)
def test_corrupt_policy_file_exits_2(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 this is not a zip archive at all")
    done = run_agent(Link(), "--policy", str(bad), "--log", str(tmp_path / "x.mcap"),
                     timeout=30)
    assert done.returncode == 2
    assert one_line(done.stderr) and "bad.npz" in done.stderr
    # a valid policy truncated in the middle
    good = rule_policy(tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    done = run_agent(Link(), "--policy", str(cut), timeout=30)
    assert done.returncode == 2 and one_line(done.stderr)


@pytest.mark.timeout(60)
def test_bad_arguments_exit_2(tmp_path):
    for args in (["--beta", "1.5"], ["--clock", "sometimes"], ["--episodes", "many"],
                 ["--resume", "--learn"], ["--alpha", "-1"]):
        done = run_agent(Link(), "--policy", str(rule_policy(tmp_path / "p.npz")), *args,
                         timeout=30)
        assert done.returncode == 2, (args, done.stderr)
        assert one_line(done.stderr), done.stderr


@pytest.mark.timeout(60)
def test_no_vehicle_exits_3(tmp_path):
    started = time.monotonic()
    done = run_agent(Link(), "--policy", str(rule_policy(tmp_path / "p.npz")),
                     "--connect-timeout", "1.5", "--log", str(tmp_path / "x.mcap"), timeout=30)
    assert done.returncode == 3
    assert one_line(done.stderr)
    # everything that is missing is named
    for missing in ("MAVLink heartbeat", "camera frame", "liveliness token"):
        assert missing in done.stderr, done.stderr
    assert "0 episodes" not in done.stdout and "no episode ran" not in done.stdout
    assert time.monotonic() - started < 15
    # nothing came from the link: no dive log to count (a vehicle of the wrong type, which
    # was heard, keeps its log: test_a_quadrotor_is_not_driven)
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.timeout(60)
def test_sigterm_neutral_disarm_and_finished_log(tmp_path):
    link = Link()
    log_path = tmp_path / "t.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "4", log=tmp_path / "emu.log")
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--log", str(log_path), log=tmp_path / "agent.log")
        assert wait_for(lambda: "logging to" in (tmp_path / "agent.log").read_text(), 30)
        time.sleep(1.0)
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=20) == 0
    log = read_dive_log(log_path)
    assert log.complete and log.undecodable == 0
    assert log.metadata[topics.SUMMARY_METADATA]["stop_reason"] == "SIGTERM"
    last_cmd = log.data(topics.mavlink_out("MANUAL_CONTROL"))[-1]
    assert (last_cmd["x"], last_cmd["r"]) == (0, 0)
    assert log.data(topics.mavlink_out("COMMAND_LONG"))[-1]["param1"] == 0.0
    disarm = [e for e in log.data(topics.LINK) if e["event"] == "disarmed"]
    assert disarm and '"accepted": true' in disarm[-1]["detail"]


@pytest.mark.timeout(60)
def test_sigkill_log_is_recoverable(tmp_path):
    link = Link()
    log_path = tmp_path / "k.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "6", log=tmp_path / "emu.log")
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--log", str(log_path), log=tmp_path / "agent.log")
        assert wait_for(lambda: "logging to" in (tmp_path / "agent.log").read_text(), 30)
        time.sleep(2.0)
        killed_ns = time.time_ns()
        agent.send_signal(signal.SIGKILL)
        agent.wait(timeout=10)
    log = read_dive_log(log_path)
    assert not log.complete and log.undecodable == 0
    assert topics.AGENT_METADATA in log.metadata
    last = max(m.log_time_ns for m in log.messages)
    assert killed_ns - last < 1_000_000_000, "more than the last second was lost"
    assert len(log.data(topics.CAMERA_IMAGE)) > 50 and len(log.data(topics.COMMAND)) > 50


@pytest.mark.timeout(90)
def test_vehicle_disappears_and_comes_back(tmp_path):
    link = Link()
    log_path = tmp_path / "r.mcap"
    out = tmp_path / "agent.log"
    with Processes() as procs:
        emu = procs.emulator(link, "--lockstep", "--seed", "7", log=tmp_path / "emu1.log")
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--log", str(log_path), log=out)
        assert wait_for(lambda: "logging to" in out.read_text(), 30)
        time.sleep(1.0)
        emu.send_signal(signal.SIGKILL)
        emu.wait(timeout=10)
        assert wait_for(lambda: "vehicle lost" in out.read_text(), 10)
        time.sleep(0.5)
        procs.emulator(link, "--lockstep", "--seed", "8", log=tmp_path / "emu2.log")
        assert wait_for(lambda: "vehicle back" in out.read_text(), 30), out.read_text()
        time.sleep(1.5)
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=20) == 0
    log = read_dive_log(log_path)
    events = [e["event"] for e in log.data(topics.LINK)]
    assert events.index("vehicle_lost") < events.index("reconnected")
    lost_at = next(e["wall_time_ns"] for e in log.data(topics.LINK)
                   if e["event"] == "vehicle_lost")
    back_at = next(e["wall_time_ns"] for e in log.data(topics.LINK)
                   if e["event"] == "reconnected")
    # thrusters neutral at the loss, and commands again after the reconnection
    cmds = log.on(topics.mavlink_out("MANUAL_CONTROL"))
    at_loss = [c for c in cmds if c.log_time_ns >= lost_at][0].data
    assert (at_loss["x"], at_loss["r"]) == (0, 0)
    assert sum(c.log_time_ns > back_at for c in cmds) > 20
    assert int(log.metadata[topics.SUMMARY_METADATA]["reconnects"]) == 1
    rewards_after = [m for m in log.on(topics.REWARD) if m.log_time_ns > back_at]
    assert rewards_after


@pytest.mark.timeout(60)
def test_signed_link(tmp_path):
    key = tmp_path / "key.txt"
    key.write_text("garbi hil test passphrase\n")
    wrong = tmp_path / "wrong.txt"
    wrong.write_text("another passphrase\n")
    policy = str(rule_policy(tmp_path / "p.npz"))
    link = Link()
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "9", "--signing-key", str(key),
                       log=tmp_path / "emu.log")
        good = run_agent(link, "--policy", policy, "--signing-key", str(key),
                         "--episodes", "2", "--log", str(tmp_path / "s.mcap"), timeout=60)
        assert good.returncode == 0, good.stderr
        bad = run_agent(link, "--policy", policy, "--signing-key", str(wrong),
                        "--connect-timeout", "2", "--log", str(tmp_path / "w.mcap"),
                        timeout=60)
        assert bad.returncode == 3 and one_line(bad.stderr)
    log = read_dive_log(tmp_path / "s.mcap")
    hb = log.data(topics.mavlink_in("HEARTBEAT"))
    assert hb and all(m["_header"]["signed"] for m in hb)
    assert all(m["_header"]["signed"] for m in log.data(topics.mavlink_out("MANUAL_CONTROL")))
    ended = [e for e in episodes(log) if e.ended]
    assert len(ended) == 2 and sum(e.steps for e in ended) == len(log.data(topics.REWARD))
    assert json.loads(log.metadata[topics.SUMMARY_METADATA]["signing"])["badsig"] == 0


def quadrotor(port: int, stop) -> None:
    """HEARTBEATs of a QUADROTOR claiming to be system 1 / component 1."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while not stop():
            msg = mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR,
                                       mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                       mavlink2.MAV_STATE_STANDBY)
            s.sendto(msg.pack(mav), ("127.0.0.1", port))
            time.sleep(0.1)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("any_type", [False, True])
def test_a_quadrotor_is_not_driven(tmp_path, any_type):
    link = Link()
    out = tmp_path / "agent.log"
    extra = ["--any-vehicle-type"] if any_type else []
    with Processes() as procs:
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--connect-timeout", "2", "--log", str(tmp_path / "q.mcap"),
                            *extra, log=out)
        quadrotor(link.udp, lambda: agent.poll() is not None)
        assert agent.wait(20) == 3
    text = out.read_text()
    log = read_dive_log(tmp_path / "q.mcap")
    assert log.complete
    if any_type:  # accepted as the vehicle: only Zenoh is missing
        assert "MAVLink heartbeat" not in text and "camera frame" in text, text
    else:
        assert "QUADROTOR" in text and "not a submarine" in text and "Traceback" not in text
        assert not log.data(topics.mavlink_out("COMMAND_LONG")), "it was sent commands"


def good_checkpoint(tmp_path):
    policy = load_policy(shipped_policy_path())
    state = {"trace": [0.0] * policy.shape.n_params, "baseline": 0.0, "steps_total": 10,
             "episodes": 2, "rng_state": np.random.default_rng(1).bit_generator.state,
             "learner": {"alpha": 1e-4, "beta": 0.95, "reset_trace_each_episode": False,
                         "baseline_rate": 0.0, "entropy_weight": 0.0}}
    return policy, state


BAD_STATES = {
    "baseline NaN": {"baseline": float("nan")},
    "baseline inf": {"baseline": float("inf")},
    "baseline text": {"baseline": "0"},
    "trace NaN": {"trace": [float("nan")] * 31},
    "trace short": {"trace": [0.0] * 3},
    "negative steps": {"steps_total": -1},
    "fractional episodes": {"episodes": 1.5},
    "other generator": {"rng_state": {"bit_generator": "MT19937", "state": {}}},
    "no generator": {"rng_state": None},
    "negative generator state": {"rng_state": {"bit_generator": "PCG64", "has_uint32": 0,
                                               "uinteger": 0,
                                               "state": {"state": -1, "inc": 1}}},
}


@pytest.mark.parametrize("case", sorted(BAD_STATES))
def test_bad_checkpoint_state_is_refused(tmp_path, capsys, case):
    policy, state = good_checkpoint(tmp_path)
    import garbi_hil.io.policy_file as policy_file
    with pytest.MonkeyPatch.context() as m:  # save_policy itself refuses to write these
        m.setattr(policy_file, "validate_checkpoint_state", lambda state, *a, **k: state)
        path = save_policy(tmp_path / "ckpt.npz", policy,
                           extra={"checkpoint": {**state, **BAD_STATES[case]}})
    code = agent_main(["--learn", "--resume", "--checkpoint", str(path),
                       "--log", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err
    assert code == 2 and one_line(err) and "checkpoint" in err, (case, err)
    assert not (tmp_path / "x.mcap").exists()


def test_good_checkpoint_state_is_accepted(tmp_path):
    from garbi_hil.agent.cli import parse_config
    from garbi_hil.agent.startup import prepare

    policy, state = good_checkpoint(tmp_path)
    path = save_policy(tmp_path / "ckpt.npz", policy, extra={"checkpoint": state})
    setup = prepare(parse_config(["--learn", "--resume", "--checkpoint", str(path)]))
    assert setup.resume.steps_total == 10 and setup.resume.episodes == 2


@pytest.mark.timeout(30)
def test_log_on_a_full_disk_exits_4(tmp_path):
    done = run_agent(Link(), "--policy", str(rule_policy(tmp_path / "p.npz")),
                     "--connect-timeout", "2", "--log", "/dev/full", timeout=20)
    assert done.returncode == 4, done.stderr
    assert one_line(done.stderr) and "dive log" in done.stderr
    assert "No space left" in done.stderr and "no vehicle was being driven" in done.stderr


def _limit_file_size(limit: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes then fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.mark.timeout(90)
def test_disk_filling_mid_dive_leaves_the_vehicle_safe(tmp_path):
    """The log hits a file-size limit (as a disk filling up) in the middle of a dive: the
    agent says so in one line, exits 4, and the vehicle is disarmed."""
    link = Link()
    watch = free_port(__import__("socket").SOCK_DGRAM)
    log_path = tmp_path / "full.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "4", "--mavlink",
                       f"udpin:127.0.0.1:{watch}", log=tmp_path / "emu.log")
        done = subprocess.run(
            [PYTHON, "-m", "garbi_hil.agent.cli", *link.agent_args(), "--policy",
             str(shipped_policy_path()), "--log", str(log_path)], cwd=REPO,
            env=environment(), capture_output=True, text=True, timeout=60,
            preexec_fn=_limit_file_size(600_000))
        armed = watch_armed(watch)
    assert done.returncode == 4, done.stderr
    assert one_line(done.stderr) and "dive log" in done.stderr, done.stderr
    assert "vehicle left neutral and disarmed" in done.stderr
    assert armed is False
    log = read_dive_log(log_path)  # what reached the disk is readable
    assert not log.complete and topics.AGENT_METADATA in log.metadata
    assert len(log.data(topics.COMMAND)) > 10
    assert any(e["event"] == "armed" for e in log.data(topics.LINK))


def watch_armed(port: int) -> bool | None:
    """Whether the emulator says it is armed (its HEARTBEAT), asked as another GCS."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=250)
    try:
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                    0, 0, 0)
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1):
                return bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        return None
    finally:
        conn.close()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
