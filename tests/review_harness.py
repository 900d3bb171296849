"""Real dive logs for the garbi-log tests, made once per test session and shared.

Each log comes from a real run: the emulator in lockstep and the agent as processes on
loopback (``agent_harness``), so the review tools are tested on exactly what the agent
writes. The logs are cached in this module, so the test files that import it share them.
"""

from __future__ import annotations

import signal
import time
from dataclasses import dataclass
from pathlib import Path

from agent_harness import Link, Processes, run_agent, wait_for
from rule_dive import rule_policy

LEARN_EPISODES = 6
_cache: dict[str, object] = {}


@dataclass(frozen=True)
class Dive:
    log: Path
    policy: Path
    stdout: str


def _folder(factory, name: str) -> Path:
    return factory.mktemp(name)


def learn_dive(factory) -> Dive:
    """A finished learn-mode dive: the hand-written rule as the starting policy, OLPOMDP on,
    weight snapshots every 20 steps and at each episode end."""
    if "learn" not in _cache:
        tmp = _folder(factory, "review-learn")
        policy = rule_policy(tmp / "rule.npz")
        log = tmp / "learn.mcap"
        link = Link()
        with Processes() as procs:
            emu = procs.emulator(link, "--lockstep", "--seed", "12", log=tmp / "emu.log")
            done = run_agent(link, "--policy", str(policy), "--learn", "--alpha", "0.001",
                             "--weights-every", "20", "--episodes", str(LEARN_EPISODES),
                             "--seed", "12", "--log", str(log), timeout=90)
        assert emu.poll() is not None, "the emulator was left running"
        assert done.returncode == 0, done.stderr
        _cache["learn"] = Dive(log, policy, done.stdout)
    return _cache["learn"]  # type: ignore[return-value]


def killed_dive(factory) -> Dive:
    """A learn-mode dive whose agent was SIGKILLed mid-dive: no index, no footer."""
    if "killed" not in _cache:
        tmp = _folder(factory, "review-killed")
        policy = rule_policy(tmp / "rule.npz")
        log = tmp / "killed.mcap"
        out = tmp / "agent.log"
        link = Link()
        with Processes() as procs:
            emu = procs.emulator(link, "--lockstep", "--seed", "13", log=tmp / "emu.log")
            agent = procs.agent(link, "--policy", str(policy), "--learn", "--alpha", "0.001",
                                "--weights-every", "20", "--seed", "13", "--log", str(log),
                                log=out)
            assert wait_for(lambda: "logging to" in out.read_text(), 30), out.read_text()
            time.sleep(1.5)
            agent.send_signal(signal.SIGKILL)
            agent.wait(timeout=10)
        assert emu.poll() is not None and agent.poll() is not None
        _cache["killed"] = Dive(log, policy, out.read_text())
    return _cache["killed"]  # type: ignore[return-value]
