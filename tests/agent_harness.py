"""Real processes on a real loopback link: the emulator and the agent, on free ports.

A thin layer over ``garbi_hil.rig.loopback`` (the one process harness), kept so that tests,
review fixtures and benchmarks import from one place. Every process started through
``Processes`` is stopped (SIGINT, SIGTERM, then SIGKILL) when the block exits, whatever
happens inside it.
"""

from __future__ import annotations

import time
from pathlib import Path

from garbi_hil.rig.loopback import Children, LoopbackLink, free_port, run_agent

REPO = Path(__file__).resolve().parent.parent

Link = LoopbackLink
Processes = Children

__all__ = ["Link", "Processes", "REPO", "free_port", "run_agent", "wait_for"]


def wait_for(predicate, timeout: float, interval: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()
