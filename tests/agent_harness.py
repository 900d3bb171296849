"""Real processes on a real loopback link: the emulator and the agent, on free ports.

Used by the agent tests and by bench/dive_rate.py and bench/link_latency.py. Every process
started through ``Processes`` is stopped (SIGTERM, then SIGKILL) when the block exits,
whatever happens inside it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from garbi_hil.loopback import LoopbackLink, free_port  # noqa: F401

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


Link = LoopbackLink


def environment() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


class Processes:
    """Context manager owning the processes it starts."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Processes:
        return self

    def start(self, args: list[str], log: Path | None = None) -> subprocess.Popen:
        out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115
        proc = subprocess.Popen([PYTHON, *args], cwd=REPO, env=environment(), stdout=out,
                                stderr=subprocess.STDOUT if log else subprocess.DEVNULL)
        if log:
            out.close()
        self.procs.append(proc)
        return proc

    def emulator(self, link: Link, *extra: str, log: Path | None = None) -> subprocess.Popen:
        return self.start(["-m", "firmware_emulator", *link.emulator_args(), *extra], log)

    def agent(self, link: Link, *extra: str, log: Path | None = None) -> subprocess.Popen:
        return self.start(["-m", "garbi_hil.agent.cli", *link.agent_args(), *extra], log)

    @staticmethod
    def stop(proc: subprocess.Popen, timeout: float = 10.0) -> int:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return proc.returncode

    def __exit__(self, *exc) -> None:
        for proc in reversed(self.procs):
            self.stop(proc, timeout=5.0)


def run_agent(link: Link, *extra: str, timeout: float = 60.0,
              log: Path | None = None) -> subprocess.CompletedProcess:
    """The agent to completion (it ends by itself: --episodes or --duration)."""
    return subprocess.run([PYTHON, "-m", "garbi_hil.agent.cli", *link.agent_args(), *extra],
                          cwd=REPO, env=environment(), capture_output=True, text=True,
                          timeout=timeout)


def wait_for(predicate, timeout: float, interval: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()
