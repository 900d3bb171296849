"""Which processes a test left behind, without psutil: /proc scanned for an environment
marker. A test runs its command with ``GARBI_TEST_MARK=<uuid>`` in the environment; every
emulator and agent started under it inherits the marker, so other suites running on the
same machine at the same time are never mistaken for leftovers."""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path

MARK = "GARBI_TEST_MARK"
PATTERNS = ("firmware_emulator", "garbi_hil.agent", "garbi-agent", "garbi-emulator")


def marked_env() -> tuple[dict[str, str], str]:
    token = uuid.uuid4().hex
    env = dict(os.environ, **{MARK: token})
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env, token


def marked_processes(token: str) -> list[tuple[int, str]]:
    """(pid, command line) of live processes carrying ``token`` (zombies excluded)."""
    needle = f"{MARK}={token}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError):
            continue
        if state != "Z":
            found.append((int(entry.name), cmd.strip()))
    return found


def leftovers(token: str, grace_s: float = 5.0) -> list[tuple[int, str]]:
    """Emulator or agent processes still carrying ``token`` after ``grace_s`` seconds."""
    end = time.monotonic() + grace_s
    while True:
        left = [(pid, cmd) for pid, cmd in marked_processes(token)
                if any(p in cmd for p in PATTERNS)]
        if not left or time.monotonic() > end:
            return left
        time.sleep(0.1)
