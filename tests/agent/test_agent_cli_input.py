"""Bad input to ``garbi-agent`` (issue 16): a bad --link is one line and exit 2, a
MAVSDK-style ``udp://`` URL works, a failed start leaves no junk dive log behind and prints
no summary line before its error, and a SARSA Q-table is refused for what it is."""

from __future__ import annotations

import subprocess
import sys

import pytest
from agent_harness import Link, Processes

from garbi_hil.contract.episodes import episodes
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import environment


def agent(cwd, *args, timeout=60) -> subprocess.CompletedProcess:
    """garbi-agent in ``cwd``, so that its default log folder dives/ is the test's own."""
    return subprocess.run([sys.executable, "-m", "garbi_hil.agent.cli", *args], cwd=cwd,
                          env=environment(), capture_output=True, text=True, timeout=timeout)


def one_line(text: str) -> bool:
    return len(text.strip().splitlines()) == 1 and "Traceback" not in text


def no_dive_logs(folder) -> bool:
    return not list(folder.glob("dives/*.mcap"))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("link", ["udpin:0.0.0.0:99999", "udpout:127.0.0.1:0",
                                  "udpin:127.0.0.1:port", "udpout:127.0.0.1",
                                  "quic://127.0.0.1:14550", "udp://127.0.0.1"])
def test_a_bad_link_is_one_line_and_exit_2(tmp_path, link):
    done = agent(tmp_path, "--link", link, "--connect-timeout", "1", timeout=30)
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert one_line(done.stderr) and "Traceback" not in done.stderr, done.stderr
    assert link in done.stderr
    assert done.stdout == ""  # no "no episode ran; log ..." before (or after) the error
    assert no_dive_logs(tmp_path)


@pytest.mark.timeout(60)
def test_a_start_that_hears_nothing_leaves_no_log(tmp_path):
    """No vehicle at all: exit 3 and one line naming what is missing, and no dive log for
    ``garbi-log summary dives/`` to count."""
    done = agent(tmp_path, *Link().agent_args(), "--connect-timeout", "1.5")
    assert done.returncode == 3, done.stderr
    assert one_line(done.stderr) and "MAVLink heartbeat" in done.stderr
    assert "no episode ran" not in done.stdout
    assert no_dive_logs(tmp_path)


@pytest.mark.timeout(120)
def test_a_mavsdk_style_udp_url_listens(tmp_path):
    """``udp://HOST:PORT`` is how MAVSDK and QGroundControl users write a listening UDP
    link: the agent takes it as pymavlink's udpin: and dives."""
    link = Link()
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "2", log=tmp_path / "emu.log")
        done = agent(tmp_path, *link.agent_args(), "--link", f"udp://127.0.0.1:{link.udp}",
                     "--episodes", "2", "--log", str(tmp_path / "u.mcap"), timeout=90)
    assert done.returncode == 0, done.stderr
    assert f"up on udpin:127.0.0.1:{link.udp}" in done.stdout
    log = read_dive_log(tmp_path / "u.mcap")
    assert len([e for e in episodes(log) if e.ended]) == 2


@pytest.fixture(scope="module")
def sarsa_q(tmp_path_factory):
    """A q.npz as ``garbi-train --learner sarsa`` writes it (a tiny run)."""
    out = tmp_path_factory.mktemp("sarsa") / "run"
    done = subprocess.run(
        [sys.executable, "-m", "garbi_hil.train.cli", "--learner", "sarsa", "--runs", "1",
         "--episodes", "40", "--bin-size", "10", "--eval-episodes", "5", "--jobs", "1",
         "--quiet", "--out", str(out)], env=environment(), capture_output=True, text=True,
        timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return out / "q.npz"


@pytest.mark.timeout(400)
@pytest.mark.parametrize("command", ["garbi_hil.agent.cli", "garbi_hil.train.evaluate_cli"])
def test_a_sarsa_q_table_is_refused_for_what_it_is(tmp_path, sarsa_q, command):
    args = ["--policy", str(sarsa_q)] if command.endswith("agent.cli") else [
        str(sarsa_q), "--episodes", "5", "--out", str(tmp_path / "eval")]
    done = subprocess.run([sys.executable, "-m", command, *args], cwd=tmp_path,
                          env=environment(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert one_line(done.stderr) and "SARSA Q-table" in done.stderr, done.stderr
    assert "policy.npz" in done.stderr  # says what to fly instead
    assert no_dive_logs(tmp_path)
