"""The agent's side of the HIL link (docs/interfaces.md): MAVLink 2 and Zenoh.

Nothing here decides anything: it moves bytes and wakes the control loop. The loop in
``garbi_hil.agent.runner`` owns all state and does all the work.

* MAVLink: ``MAVLINK20=1`` is set before pymavlink is imported, so the connection starts in
  MAVLink 2 and a signing set-up is never thrown away by ``auto_mavlink_version``.
* Zenoh: every subscription hands its samples to a ``SampleRing``, a bounded ring buffer in
  which the newest sample wins. Its callback, which runs on a Zenoh thread, does two O(1)
  non-blocking things: append (sample, arrival time) and poke a wake-up pipe. No decoding,
  no Zenoh calls, no locks. The loop ``select``s on the MAVLink socket and that pipe, so a
  frame is handled within microseconds of its arrival instead of at the next poll.
"""

from __future__ import annotations

import hashlib
import json
import os
import select
import time
from collections import deque
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: see FIELD-NOTES.md

import zenoh  # noqa: E402
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
VEHICLE_SYSID = 1
VEHICLE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1

TELEMETRY = {
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "SERVO_OUTPUT_RAW": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
}


class LinkError(Exception):
    """The link cannot be set up (bad connection string, bad key, bad endpoint)."""


def load_signing_key(path: str | os.PathLike) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file.

    The file holds either the 32 raw key bytes or a passphrase (surrounding whitespace
    stripped), from which the key is sha256(passphrase), as MAVProxy's ``signing setup``
    derives it and as the emulator's ``--signing-key`` reads it."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise LinkError(f"cannot read signing key {path}: {exc.strerror}") from exc
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if not text:
        raise LinkError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


class Wakeup:
    """A self-pipe: any thread may ``signal``; the loop ``select``s on ``fileno``."""

    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)

    def fileno(self) -> int:
        return self._r

    def signal(self) -> None:
        try:
            os.write(self._w, b"\0")
        except (BlockingIOError, OSError):
            pass  # the pipe is full: the loop is already due to wake up

    def drain(self) -> None:
        try:
            while os.read(self._r, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass


class SampleRing:
    """Zenoh handler: a ring of the newest ``capacity`` samples, each with its arrival time.

    Used as ``session.declare_subscriber(key, ring)``. ``overwritten`` counts samples that
    fell out of the ring before the loop took them."""

    def __init__(self, capacity: int, wake: Wakeup):
        self._items: deque[tuple[int, Any]] = deque(maxlen=capacity)
        self._wake = wake
        self.received = 0

    def __call__(self, sample: Any) -> None:  # runs on a Zenoh thread: O(1), never blocks
        self._items.append((time.time_ns(), sample))
        self.received += 1
        self._wake.signal()

    def take_all(self) -> list[tuple[int, Any]]:
        out = []
        items = self._items
        while True:
            try:
                out.append(items.popleft())
            except IndexError:
                return out

    def __len__(self) -> int:
        return len(self._items)


def zenoh_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Keep retrying a lost vehicle quickly (default back-off grows to 4 s).
    conf.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}))
    return conf


class ZenohLink:
    """Subscriptions under ``garbi/<vehicle-id>/``; all feed ``SampleRing``s and one ``Wakeup``."""

    def __init__(self, session: zenoh.Session, vehicle_id: str, wake: Wakeup):
        self.session = session
        self.prefix = f"garbi/{vehicle_id}"
        self.wake = wake
        self.frames = SampleRing(8, wake)
        self.steps = SampleRing(4096, wake)     # lockstep markers: every one matters
        self.states = SampleRing(256, wake)
        self.thrusters = SampleRing(256, wake)
        self.info = SampleRing(4, wake)
        self.alive = SampleRing(64, wake)
        self._subs = [
            session.declare_subscriber(self.key("camera/image"), self.frames),
            session.declare_subscriber(self.key("sim/step"), self.steps),
            session.declare_subscriber(self.key("sim/state"), self.states),
            session.declare_subscriber(self.key("thrusters"), self.thrusters),
            session.declare_subscriber(self.key("camera/info"), self.info),
            session.liveliness().declare_subscriber(self.key("alive"), self.alive, history=True),
        ]

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    def query(self, suffix: str, request: dict | None, timeout_s: float) -> list[bytes]:
        """Ask a queryable; returns the payloads of the good replies (empty if none)."""
        payload = json.dumps(request).encode() if request is not None else None
        out = []
        replies = self.session.get(self.key(suffix), payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
        return out

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._subs = []


class MavLink:
    """The MAVLink connection to the vehicle, as a ground station (255/190)."""

    def __init__(self, url: str, signing_key: bytes | None = None,
                 target_system: int = VEHICLE_SYSID, target_component: int = VEHICLE_COMPID):
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID,
                                                   source_component=GCS_COMPID,
                                                   autoreconnect=True)
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot open MAVLink link {url!r}: {exc}") from exc
        self.url = url
        self.mav = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        self.signed = signing_key is not None
        if signing_key is not None:
            if len(signing_key) != 32:
                raise LinkError("MAVLink signing key must be 32 bytes")
            # No allow_unsigned_callback: unsigned and wrongly signed packets are rejected.
            self.conn.setup_signing(signing_key, sign_outgoing=True)

    def fileno(self) -> int | None:
        return self.conn.fd

    def wait_readable(self, extra_fds: list, timeout_s: float) -> None:
        fds = [f for f in (self.fileno(), *extra_fds) if f is not None]
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except (InterruptedError, OSError, ValueError):
            pass

    def poll(self) -> list[Any]:
        """Every message that has arrived, without blocking (BAD_DATA dropped)."""
        out = []
        while True:
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError):
                break
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                continue
            out.append(msg)
        return out

    def forget_stale_peers(self, max_age_s: float = 2.0) -> None:
        """A restarted vehicle sends from a new UDP port: stop replying to the old one."""
        clients = getattr(self.conn, "clients", None)
        alive = getattr(self.conn, "clients_last_alive", None)
        if not clients or alive is None:
            return
        now = time.time()
        fresh = {a for a in clients if now - alive.get(a, 0.0) <= max_age_s}
        if fresh:
            for a in clients - fresh:
                alive.pop(a, None)
            self.conn.clients = fresh

    def send(self, msg: Any) -> Any:
        self.mav.send(msg)
        return msg

    # Message builders (encode, so the caller can log exactly what went out).
    def heartbeat(self) -> Any:
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                         0, 0, mavlink.MAV_STATE_ACTIVE)

    def manual_control(self, surge: float, yaw: float) -> Any:
        x = int(round(1000.0 * max(-1.0, min(1.0, surge))))
        r = int(round(1000.0 * max(-1.0, min(1.0, yaw))))
        return self.mav.manual_control_encode(self.target_system, x, 0, 500, r, 0)

    def arm(self, armed: bool) -> Any:
        return self.mav.command_long_encode(
            self.target_system, self.target_component,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if armed else 0.0, 0, 0, 0, 0, 0, 0)

    def message_interval(self, message_id: int, rate_hz: float) -> Any:
        interval_us = int(1e6 / rate_hz) if rate_hz > 0 else -1
        return self.mav.command_long_encode(
            self.target_system, self.target_component,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id), float(interval_us),
            0, 0, 0, 0, 0)

    def signing_counts(self) -> dict[str, int]:
        s = self.mav.signing
        return {"goodsig": s.goodsig_count, "badsig": s.badsig_count,
                "unsigned": s.unsigned_count, "reject": s.reject_count}

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


def message_to_json(msg: Any) -> dict[str, Any]:
    """A MAVLink message as a JSON-ready dict, with its header."""
    out: dict[str, Any] = {}
    for key, value in msg.to_dict().items():
        if isinstance(value, bytes | bytearray):
            value = list(value)
        out[key] = value
    header = msg.get_header()
    out["_header"] = {"srcSystem": msg.get_srcSystem(), "srcComponent": msg.get_srcComponent(),
                      "seq": getattr(header, "seq", 0), "msgId": msg.get_msgId(),
                      "signed": bool(getattr(msg, "_signed", False)
                                     or getattr(header, "incompat_flags", 0)
                                     & mavlink.MAVLINK_IFLAG_SIGNED)}
    return out
