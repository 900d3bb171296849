"""Real processes on a real loopback link: the emulator and the agent, on free ports.

Used by the agent tests and by bench/dive_rate.py and bench/link_latency.py. Every process
started through ``Processes`` is stopped (SIGTERM, then SIGKILL) when the block exits,
whatever happens inside it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Link:
    """A fresh pair of ports: MAVLink UDP (the agent listens) and Zenoh TCP (the emulator
    listens)."""

    def __init__(self) -> None:
        self.udp = free_port(socket.SOCK_DGRAM)
        self.tcp = free_port(socket.SOCK_STREAM)

    def emulator_args(self) -> list[str]:
        return ["--mavlink", f"udpout:127.0.0.1:{self.udp}",
                "--zenoh-listen", f"tcp/127.0.0.1:{self.tcp}"]

    def agent_args(self) -> list[str]:
        return ["--link", f"udp:127.0.0.1:{self.udp}", "--zenoh", f"tcp/127.0.0.1:{self.tcp}"]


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
