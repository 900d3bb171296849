"""The emulator and the agent as child processes on free 127.0.0.1 ports, always stopped.

``garbi-transfer`` and ``make demo`` run a whole HIL dive on one machine. The pattern is
the one of ``tests/agent_harness.py`` in library form:

* a fresh pair of ports per dive (:class:`LoopbackLink`): MAVLink over UDP, where the
  emulator sends (``udpout:``) and the agent binds (``udp:``), and Zenoh over TCP, where
  the emulator listens and the agent connects, with multicast scouting off;
* :class:`Children` owns every process it starts. Leaving the ``with`` block, by return,
  exception or Ctrl-C, stops them: SIGINT (the agent then closes its log), SIGTERM, and
  SIGKILL as a last resort, each wait bounded. On Linux each child also gets
  ``PR_SET_PDEATHSIG`` = SIGTERM, so even a parent killed with SIGKILL leaves nothing
  behind (the kernel ties it to the *thread* that started the child, so start and stop
  children from the same thread, as the ``with`` block does).

:func:`terminate_on_sigterm` turns a SIGTERM to the parent into ``KeyboardInterrupt``, so
the same clean-up runs when a CI runner cancels the job.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

PYTHON = sys.executable
STOP_WAIT_S = 5.0
"""How long each stop stage (SIGINT, then SIGTERM) waits before the next one."""
_PR_SET_PDEATHSIG = 1


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that was free on 127.0.0.1 a moment ago (bind to port 0, read it, release)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LoopbackLink:
    """A fresh pair of ports for one emulator and one agent on this machine."""

    def __init__(self) -> None:
        self.udp = free_port(socket.SOCK_DGRAM)
        self.tcp = free_port(socket.SOCK_STREAM)

    def emulator_args(self) -> list[str]:
        return ["--mavlink", f"udpout:127.0.0.1:{self.udp}",
                "--zenoh-listen", f"tcp/127.0.0.1:{self.tcp}"]

    def agent_args(self) -> list[str]:
        return ["--link", f"udp:127.0.0.1:{self.udp}", "--zenoh", f"tcp/127.0.0.1:{self.tcp}"]


try:  # looked up once here: the child between fork and exec should only make the call
    _PRCTL = ctypes.CDLL(None).prctl if sys.platform.startswith("linux") else None
except (OSError, AttributeError):
    _PRCTL = None


def _die_with_parent() -> None:
    """Runs in the child before exec: SIGTERM it when the thread that started it dies."""
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def environment() -> dict[str, str]:
    """The environment of a child: unbuffered output, and this checkout on the path."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    # A checkout that is not installed still finds its own packages.
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


class Child:
    """One child process; its output goes to ``log`` and, line by line, to ``on_line``."""

    def __init__(self, name: str, args: list[str], log: Path | None,
                 on_line: Callable[[str], None] | None = None, cwd: Path | None = None,
                 prefix: Sequence[str] = ()):
        self.name = name
        self.log = log
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
        self._log_file = open(log if log is not None else os.devnull, "w",  # noqa: SIM115
                              encoding="utf-8")  # closed in stop
        # ``prefix`` runs Python through a command that execs it in place, e.g.
        # ``ip netns exec NS env PYTHONPATH=...``: the pid stays the Python process's.
        self.proc = subprocess.Popen(
            [*prefix, PYTHON, *args], cwd=cwd, env=environment(), stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            preexec_fn=_die_with_parent if _PRCTL is not None else None)
        self._on_line = on_line
        self._reader = threading.Thread(target=self._pump, name=f"{name}-output", daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.returncode

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._log_file.write(line)
            self._log_file.flush()
            if self._on_line is not None:
                try:
                    self._on_line(line.rstrip("\n"))
                except Exception:  # noqa: BLE001 - a progress printer must not kill the pump
                    pass

    def poll(self) -> int | None:
        return self.proc.poll()

    def wait(self, timeout: float | None) -> int | None:
        """The exit code, or None if still running after ``timeout`` seconds."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, first_signal: int = signal.SIGINT) -> int:
        """Stop it for sure: ``first_signal``, then SIGTERM, then SIGKILL."""
        for sig in dict.fromkeys((first_signal, signal.SIGTERM)):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            if self.wait(STOP_WAIT_S) is not None:
                break
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log_file.close()
        return self.proc.returncode

    def tail(self, lines: int = 5) -> str:
        """The last lines of its output, for error messages."""
        if self.log is None:
            return ""
        try:
            text = self.log.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return " | ".join(line for line in text.strip().splitlines()[-lines:])


class Children:
    """Context manager owning the processes it starts; they are all stopped at exit, the
    agent (started last) first so that it can still disarm the vehicle and close its log."""

    def __init__(self) -> None:
        self.children: list[Child] = []

    def __enter__(self) -> Children:
        return self

    def start(self, args: list[str], log: Path | None = None,
              on_line: Callable[[str], None] | None = None, name: str | None = None,
              prefix: Sequence[str] = ()) -> Child:
        """``python ARGS...`` (after ``prefix``); its output goes to ``log`` (discarded when
        None)."""
        child = Child(name or Path(args[0]).stem, args, log, on_line, prefix=prefix)
        self.children.append(child)
        return child

    def named(self, name: str, args: list[str], log: Path | None,
              on_line: Callable[[str], None] | None = None,
              prefix: Sequence[str] = ()) -> Child:
        """:meth:`start` with a name first (bench and namespace set-ups name each role)."""
        return self.start(args, log, on_line, name=name, prefix=prefix)

    def emulator(self, link: LoopbackLink, *extra: str, log: Path | None = None,
                 on_line: Callable[[str], None] | None = None) -> Child:
        return self.start(["-m", "firmware_emulator", *link.emulator_args(), *extra], log,
                          on_line, "emulator")

    def agent(self, link: LoopbackLink, *extra: str, log: Path | None = None,
              on_line: Callable[[str], None] | None = None) -> Child:
        return self.start(["-m", "garbi_hil.agent.cli", *link.agent_args(), *extra], log,
                          on_line, "agent")

    def stop_all(self) -> None:
        while self.children:
            self.children.pop().stop()

    def __exit__(self, *exc) -> None:
        # A second Ctrl-C during clean-up must not leave orphans: hold it off until done.
        previous = signal.getsignal(signal.SIGINT) if _main_thread() else None
        if previous is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            self.stop_all()
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def terminate_on_sigterm() -> Callable[[], None]:
    """SIGTERM raises KeyboardInterrupt in the main thread; returns the undo function."""
    if not _main_thread():
        return lambda: None

    def on_term(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, on_term)
    return lambda: signal.signal(signal.SIGTERM, previous)


def wait_for_exit(child: Child, deadline: float, also: list[Child] = ()) -> int | None:
    """Wait for ``child`` to exit until the monotonic ``deadline``; returns its exit code,
    or None at the deadline. Returns early (None) if one of ``also`` dies first."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        code = child.wait(min(left, 0.2))
        if code is not None:
            return code
        if any(other.poll() is not None for other in also):
            return child.wait(0.5)


def running_children_pids(pids: list[int]) -> list[int]:
    """Which of ``pids`` still exist as processes (not zombies)."""
    alive = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", encoding="ascii") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z":
            alive.append(pid)
    return alive


def run_agent(link: LoopbackLink, *extra: str, timeout: float = 60.0,
              log: Path | None = None) -> subprocess.CompletedProcess:
    """The agent to completion (it ends by itself: --episodes or --duration)."""
    return subprocess.run([PYTHON, "-m", "garbi_hil.agent.cli", *link.agent_args(), *extra],
                          cwd=Path(__file__).resolve().parents[2], env=environment(),
                          capture_output=True, text=True, timeout=timeout)
