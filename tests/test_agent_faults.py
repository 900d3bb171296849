"""What goes wrong, over the real link: bad input, no vehicle, signals, SIGKILL, a vehicle
that disappears and comes back, and MAVLink signing."""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest
from agent_harness import Link, Processes, run_agent, wait_for
from test_agent_dive import rule_policy

from garbi_hil.dive_log import read_dive_log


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
    assert one_line(done.stderr) and "heartbeat" in done.stderr
    assert time.monotonic() - started < 15
    assert read_dive_log(tmp_path / "x.mcap").complete  # even then the log is finished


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
    assert log.metadata["garbi-agent-summary"]["stop_reason"] == "SIGTERM"
    last_cmd = log.data("/mavlink/out/MANUAL_CONTROL")[-1]
    assert (last_cmd["x"], last_cmd["r"]) == (0, 0)
    assert log.data("/mavlink/out/COMMAND_LONG")[-1]["param1"] == 0.0
    disarm = [e for e in log.data("/agent/link") if e["event"] == "disarmed"]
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
    assert "garbi-agent" in log.metadata
    last = max(m.log_time_ns for m in log.messages)
    assert killed_ns - last < 1_000_000_000, "more than the last second was lost"
    assert len(log.data("/camera/image")) > 50 and len(log.data("/agent/command")) > 50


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
    events = [e["event"] for e in log.data("/agent/link")]
    assert events.index("vehicle_lost") < events.index("reconnected")
    lost_at = next(e["wall_time_ns"] for e in log.data("/agent/link")
                   if e["event"] == "vehicle_lost")
    back_at = next(e["wall_time_ns"] for e in log.data("/agent/link")
                   if e["event"] == "reconnected")
    # thrusters neutral at the loss, and commands again after the reconnection
    cmds = log.on("/mavlink/out/MANUAL_CONTROL")
    at_loss = [c for c in cmds if c.log_time_ns >= lost_at][0].data
    assert (at_loss["x"], at_loss["r"]) == (0, 0)
    assert sum(c.log_time_ns > back_at for c in cmds) > 20
    assert int(log.metadata["garbi-agent-summary"]["reconnects"]) == 1
    rewards_after = [m for m in log.on("/agent/reward") if m.log_time_ns > back_at]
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
    hb = log.data("/mavlink/in/HEARTBEAT")
    assert hb and all(m["_header"]["signed"] for m in hb)
    assert all(m["_header"]["signed"] for m in log.data("/mavlink/out/MANUAL_CONTROL"))
    assert np.isfinite(len(log.data("/agent/reward")))


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
