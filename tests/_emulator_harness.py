"""Shared helpers for the emulator tests: a real emulator process and real peers on
127.0.0.1 (free ports found by binding port 0), each wait bounded in time."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import zenoh  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from garbi_hil.loopback import free_port  # noqa: F401  (re-exported to the tests)

REPO = Path(__file__).resolve().parents[1]
GCS_SYSID, GCS_COMPID = 255, 190


def emulator_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "firmware_emulator", *args]


class EmulatorProcess:
    """``python -m firmware_emulator`` serving MAVLink on udpin:127.0.0.1:<free port> and
    Zenoh on tcp/127.0.0.1:<free port>; started on construction, stopped by :meth:`stop`."""

    def __init__(self, *args: str, ready_timeout: float = 20.0, mavlink: list[str] | None = None,
                 zenoh_args: list[str] | None = None):
        """``zenoh_args`` replace the default ``--zenoh-listen`` on a free port."""
        self.mav_port = free_port(socket.SOCK_DGRAM)
        self.zenoh_port = free_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        urls = mavlink or [f"udpin:127.0.0.1:{self.mav_port}"]
        if zenoh_args is None:
            zenoh_args = ["--zenoh-listen", self.zenoh_endpoint]
        cmd = emulator_command(*sum((["--mavlink", u] for u in urls), []), *zenoh_args, *args)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.stderr_lines: list[str] = []
        # drained all along, so that a chatty emulator can never block on a full pipe
        self._stderr_reader = threading.Thread(target=self._drain_stderr, daemon=True)
        self._stderr_reader.start()
        self.startup_line = self._read_line(ready_timeout)

    def _drain_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr_lines.append(line.rstrip("\n"))

    def stderr_text(self) -> str:
        return "\n".join(self.stderr_lines)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _read_line(self, timeout: float) -> str:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            self.stop()
            raise RuntimeError("emulator did not print its start-up line in time")
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait(5)
            self._stderr_reader.join(2.0)
            err = self.stderr_text()
            self.stop()
            raise RuntimeError(f"emulator exited before starting: {err}")
        return line.rstrip("\n")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._stderr_reader.join(2.0)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                stream.close()
        return self.proc.returncode


def mav_client(port: int, source_system: int = GCS_SYSID, source_component: int = GCS_COMPID,
               key: bytes | None = None):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=source_system,
                                      source_component=source_component)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn


def gcs_heartbeat(conn) -> None:
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                            0, 0, 0)


def from_vehicle(msg, component: int = 1) -> bool:
    """From the vehicle (system 1); a HEARTBEAT also from ``component`` (the autopilot by
    default: the camera component, 100, has its own)."""
    return msg.get_srcSystem() == 1 and (msg.get_type() != "HEARTBEAT"
                                         or msg.get_srcComponent() == component)


def wait_msg(conn, kind, timeout: float = 3.0, cond=None, keepalive=None,
             component: int = 1):
    """The first message of type ``kind`` (str or list) satisfying ``cond``, else None.
    ``keepalive`` is called every 0.2 s while waiting (e.g. to send heartbeats)."""
    deadline = time.monotonic() + timeout
    next_keep = 0.0
    while (now := time.monotonic()) < deadline:
        if keepalive is not None and now >= next_keep:
            keepalive()
            next_keep = now + 0.2
        msg = conn.recv_match(type=kind, blocking=True, timeout=min(0.1, deadline - now))
        if msg is not None and from_vehicle(msg, component) and (cond is None or cond(msg)):
            return msg
    return None


def connect_client(port: int, **kw):
    """A GCS client that the emulator has heard from (it answers udpin senders)."""
    conn = mav_client(port, **kw)
    hb = wait_msg(conn, "HEARTBEAT", 5.0, keepalive=lambda: gcs_heartbeat(conn))
    assert hb is not None, "no heartbeat from the emulator"
    return conn


def command(conn, cmd: int, *params: float, timeout: float = 2.0):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait_msg(conn, "COMMAND_ACK", timeout, cond=lambda m: m.command == cmd)


def arm(conn, value: float = 1.0):
    return command(conn, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, value)


def zenoh_session(endpoint: str):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def zenoh_get_json(session, key: str, payload: dict | None = None, timeout: float = 5.0):
    """The first reply to a query as (ok, JSON)."""
    body = json.dumps(payload).encode() if payload is not None else None
    for reply in session.get(key, payload=body, timeout=timeout):
        if reply.ok is not None:
            return True, json.loads(reply.ok.payload.to_bytes())
        return False, json.loads(reply.err.payload.to_bytes())
    raise AssertionError(f"no reply to {key}")


def latest(conn, kind: str, duration: float, keepalive=None):
    """The newest message of type ``kind`` received from the vehicle within ``duration``."""
    deadline = time.monotonic() + duration
    newest = None
    next_keep = 0.0
    while (now := time.monotonic()) < deadline:
        if keepalive is not None and now >= next_keep:
            keepalive()
            next_keep = now + 0.2
        msg = conn.recv_match(type=kind, blocking=True, timeout=min(0.05, deadline - now))
        if msg is not None and from_vehicle(msg):
            newest = msg
    return newest


def drain(conn) -> None:
    while conn.recv_match(blocking=False) is not None:
        pass


class InProcessEmulator:
    """An :class:`firmware_emulator.emulator.Emulator` in this process, serving MAVLink on
    udpin:127.0.0.1:<free port> and Zenoh on tcp/127.0.0.1:<free port>. Nothing runs until
    the test calls :meth:`run`, so a test can act between loop turns; use it as a context
    manager (it closes every socket and the Zenoh session)."""

    def __init__(self, **config):
        from firmware_emulator.emulator import Emulator, EmulatorConfig
        from firmware_emulator.zenoh_io import ZenohOptions

        self.mav_port = free_port(socket.SOCK_DGRAM)
        self.zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
        config.setdefault("mavlink", [f"udpin:127.0.0.1:{self.mav_port}"])
        config.setdefault("zenoh", ZenohOptions(listen=[self.zenoh_endpoint]))
        self.emu = Emulator(EmulatorConfig(**config))

    def run(self, seconds: float) -> None:
        self.emu.run(duration_s=seconds)

    def __enter__(self) -> InProcessEmulator:
        return self

    def __exit__(self, *exc) -> None:
        self.emu.close()


def pump(emu: InProcessEmulator, conn, kind, seconds: float, cond=None, step: float = 0.05,
         each=None):
    """Run the emulator in short turns (calling ``each()`` before each) until ``conn`` gets
    a message of ``kind`` satisfying ``cond``; returns it, or None after ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if each is not None:
            each()
        emu.run(step)
        while (msg := conn.recv_match(type=kind, blocking=False)) is not None:
            if from_vehicle(msg) and (cond is None or cond(msg)):
                return msg
    return None


def count_messages(conn, kind: str, seconds: float) -> int:
    """How many ``kind`` messages arrive in the next ``seconds``."""
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        if conn.recv_match(type=kind, blocking=True, timeout=0.05) is not None:
            n += 1
    return n
