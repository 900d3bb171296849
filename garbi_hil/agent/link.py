"""The agent's side of the HIL link (docs/interfaces.md): MAVLink 2 and Zenoh transports.

Nothing here decides anything: it moves bytes and wakes the control loop. The rooms in
``garbi_hil.agent`` own all state and do all the work.

* MAVLink: pymavlink is imported through ``garbi_hil.link.pymavlink_adapter``, which sets
  ``MAVLINK20=1`` first, so the connection starts in MAVLink 2 and a signing set-up is never
  thrown away by ``auto_mavlink_version``. Signing uses ``garbi_hil.link.signing``: the
  signature is checked before a stream's time stamp is recorded, so one forged packet cannot
  lock a stream out (pymavlink's own check records it first).
* Zenoh: every subscription hands its samples to a ``SampleRing``, a bounded ring buffer in
  which the newest sample wins. Its callback, which runs on a Zenoh thread, does two O(1)
  non-blocking things: append (sample, arrival time) and poke a wake-up pipe. No decoding,
  no Zenoh calls, no locks. The loop ``select``s on the MAVLink socket and that pipe, so a
  frame is handled within microseconds of its arrival instead of at the next poll.
"""

from __future__ import annotations

import json
import os
import re
import select
import time
from collections import deque
from collections.abc import Callable
from typing import Any

# isort: off
from garbi_hil.link import pymavlink_adapter, signing  # first: it sets MAVLINK20=1
import zenoh
from pymavlink import mavutil
# isort: on

from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.errors import LinkError
from garbi_hil.contract import zenoh_keys as zk
from garbi_hil.contract.mavlink import AGENT_TELEMETRY, manual_control_fields
from garbi_hil.contract.messages import MAX_JSON_BYTES
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.validation import as_bytes

mavlink = mavutil.mavlink

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
VEHICLE_SYSID = 1
VEHICLE_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
SIGNING_LINK_ID = 0
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
ZENOH_LINK = "zenoh"
"""``--link zenoh``: MAVLink over the agent's Zenoh session, on BlueOS's keys."""
MAX_RAW_SAMPLE_BYTES = 64 * 1024
"""A ``mavlink_raw/out`` sample holds one frame (at most 280 bytes), or a few."""
RAW_RING = 4096
"""Frames waiting for the loop; beyond that the oldest are overwritten (and counted)."""

TELEMETRY = AGENT_TELEMETRY


LISTEN_FORMS = ("udpin", "udp", "tcpin", "mcast")
NETWORK_FORMS = (*LISTEN_FORMS, "udpout", "udpbcast", "tcp")
URL_FORMS = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp",
             "tcpin": "tcpin"}
"""``scheme://HOST:PORT`` as MAVSDK and QGroundControl write it -> pymavlink's ``scheme:``.
MAVSDK's ``udp://`` listens (as pymavlink's ``udp:`` does), so it becomes ``udpin:``."""


def mavlink_url(text: str) -> str:
    """``--link`` as pymavlink takes it, checked before anything is opened: one of
    pymavlink's forms (``udpin:HOST:PORT``, ``udpout:``, ``udp:``, ``tcp:``, ``tcpin:``, a
    serial device ``/dev/ttyUSB0,57600``), or a MAVSDK-style URL (``udp://:14540``,
    ``tcp://HOST:PORT``, ``serial:///dev/ttyUSB0:57600``). Raises LinkError in one line."""
    link = text.strip()
    if link == ZENOH_LINK:
        return link  # MAVLink on the Zenoh session (ZenohMavLink)
    scheme, sep, rest = link.partition("://")
    if sep:
        if scheme == "serial":
            device, _, baud = rest.rpartition(":")
            if not device or not baud.isdigit():
                raise LinkError(f"--link {text}: a serial URL is serial://DEVICE:BAUD, e.g. "
                                "serial:///dev/ttyUSB0:57600")
            return f"{device},{baud}"
        if scheme not in URL_FORMS:
            raise LinkError(f"--link {text}: unknown scheme {scheme}://; use udpin:HOST:PORT, "
                            "udpout:HOST:PORT, udp://HOST:PORT (listens), tcp:HOST:PORT, "
                            "tcpin:HOST:PORT or a serial device")
        host, colon, port = rest.rpartition(":")
        if not colon:
            raise LinkError(f"--link {text}: give a port, as in {scheme}://HOST:PORT")
        form = URL_FORMS[scheme]
        link = f"{form}:{host or ('0.0.0.0' if form in LISTEN_FORMS else '')}:{port}"
    form, colon, address = link.partition(":")
    if colon and form in NETWORK_FORMS:
        host, colon, port = address.rpartition(":")
        if not colon or not host:
            raise LinkError(f"--link {text}: {form}: needs HOST:PORT, e.g. "
                            f"{form}:127.0.0.1:14550")
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            raise LinkError(f"--link {text}: port {port!r} is not a number in 1-65535")
    return link


def load_verifier(path: str | None) -> signing.Verifier | None:
    if path is None:
        return None
    try:
        return signing.Verifier(signing.load_signing_key(path))
    except signing.SigningKeyError as exc:
        raise LinkError(str(exc)) from exc


class Wakeup:
    """A self-pipe: any thread may ``signal``; the loop ``select``s on ``fileno``.

    On Linux it is an eventfd rather than a pipe. A pipe write wakes the reader as a
    "synchronous" wake-up, which asks the scheduler to run it on the writer's CPU: the Zenoh
    thread that got the frame, itself woken on the CPU of the emulator that sent it. In
    lockstep that put the agent's frame decoding on the emulator's CPU while the other one
    idled. An eventfd wake-up carries no such hint."""

    def __init__(self) -> None:
        if hasattr(os, "eventfd"):
            self._r = self._w = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
            self._event = True
        else:  # pragma: no cover - not Linux
            self._r, self._w = os.pipe()
            os.set_blocking(self._r, False)
            os.set_blocking(self._w, False)
            self._event = False

    def fileno(self) -> int:
        return self._r

    def signal(self) -> None:
        try:
            if self._event:
                os.eventfd_write(self._w, 1)
            else:  # pragma: no cover
                os.write(self._w, b"\0")
        except (BlockingIOError, OSError):
            pass  # full: the loop is already due to wake up

    def drain(self) -> None:
        try:
            if self._event:
                os.eventfd_read(self._r)  # reads the count and clears it
            else:  # pragma: no cover
                while os.read(self._r, 4096):
                    pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for fd in dict.fromkeys((self._r, self._w)):
            try:
                os.close(fd)
            except OSError:
                pass


def take_all(items: deque) -> list:
    """Everything in ``items``, oldest first, leaving it empty. Safe while a Zenoh thread
    appends: each ``popleft`` is atomic, and an item appended meanwhile is taken or left
    for the next call, never lost."""
    out = []
    while True:
        try:
            out.append(items.popleft())
        except IndexError:
            return out


class SampleRing:
    """Zenoh handler: a ring of the newest ``capacity`` samples, each with its arrival time.

    Used as ``session.declare_subscriber(key, ring)``. ``overwritten`` counts samples that
    fell out of the ring before the loop took them. A ring without ``wake`` is quiet: its
    samples wait for the loop's next turn instead of waking it."""

    def __init__(self, capacity: int, wake: Wakeup | None,
                 time_ns: Callable[[], int] = time.time_ns):
        self._items: deque[tuple[int, Any]] = deque(maxlen=capacity)
        self._wake = wake
        self._time_ns = time_ns
        self.received = 0
        self.overwritten = 0

    def __call__(self, sample: Any) -> None:  # runs on a Zenoh thread: O(1), never blocks
        items = self._items
        if len(items) == items.maxlen:
            self.overwritten += 1  # one writer thread per ring: no lock needed for a count
        items.append((self._time_ns(), sample))
        self.received += 1
        if self._wake is not None:
            self._wake.signal()

    def take_all(self) -> list[tuple[int, Any]]:
        return take_all(self._items)

    def __len__(self) -> int:
        return len(self._items)


class Replies:
    """The replies to one query as they arrive, and whether it is over (every queryable
    answered, or the time-out). Filled on a Zenoh thread, read by the loop.

    Holds at most ``capacity`` payloads not yet taken; beyond that new ones are dropped
    (``overflowed`` counts them), never the oldest: a flood of bad replies cannot push out a
    good one that came first. A payload is kept to ``max_bytes + 1`` bytes, enough for the
    contract's parser to refuse it as too long, so a flood of huge replies is bounded too."""

    def __init__(self, wake: Wakeup | None, capacity: int = 1024,
                 max_bytes: int = MAX_JSON_BYTES):
        self._items: deque[bytes] = deque()
        self._capacity = capacity
        self._max_bytes = max_bytes
        self._wake = wake
        self.done = False
        self.overflowed = 0

    def on_reply(self, reply: Any) -> None:  # a Zenoh thread: O(1), never blocks
        ok = reply.ok
        if ok is not None:  # an error reply (also the time-out's) has nothing to use
            self.add(as_bytes(ok.payload))

    def add(self, payload: bytes) -> None:
        if len(self._items) >= self._capacity:
            self.overflowed += 1
            return
        self._items.append(payload[:self._max_bytes + 1])
        self._signal()

    def on_done(self) -> None:
        self.done = True
        self._signal()

    def _signal(self) -> None:
        if self._wake is not None:
            self._wake.signal()

    def take_all(self) -> list[bytes]:
        return take_all(self._items)


def one_line(exc: BaseException) -> str:
    """The first line of a Zenoh error, without its Rust source locations."""
    lines = str(exc).strip().splitlines()
    if not lines:
        return type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", lines[0]).strip()


SHARED_MEMORY_KEY = "transport/shared_memory/enabled"
"""Off in the agent unless ``--zenoh-cfg transport/shared_memory/enabled:true``: a Zenoh 1.x
receiver maps each sending process's shared-memory segments on first use and never unmaps
them (eclipse-zenoh/zenoh#1700, #2787), so every emulator restart left two more
``/dev/shm`` mappings (its frame pool, about 20 MiB) in the agent for good; with it off the
agent's memory stays flat (docs/reliability.md, ``bench/soak_restarts.py``). Frames then go
over the TCP link, which costs the dives nothing measurable (docs/performance.md)."""


def zenoh_config(cfg: AgentConfig) -> tuple[zenoh.Config, str]:
    """The session configuration and a few words saying where it goes.

    A ``--config`` file is the base; the flags override it. Without a file the agent is a
    peer that connects to tcp/127.0.0.1:7447 with multicast scouting off, as on loopback.
    Shared memory is off whatever the file says (``SHARED_MEMORY_KEY``); only a
    ``--zenoh-cfg`` turns it on again."""
    try:
        conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError for unreadable files
        raise LinkError(f"cannot read Zenoh config {cfg.zenoh_config}: {one_line(exc)}") \
            from None
    connect = list(cfg.zenoh_connect or [])
    listen = list(cfg.zenoh_listen or [])
    if not cfg.zenoh_config and not connect and not listen:
        connect = [DEFAULT_ZENOH_ENDPOINT]
    try:
        if cfg.zenoh_mode or not cfg.zenoh_config:
            conf.insert_json5("mode", json.dumps(cfg.zenoh_mode or "peer"))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if cfg.zenoh_multicast_scouting or not cfg.zenoh_config:
            conf.insert_json5("scouting/multicast/enabled",
                              json.dumps(bool(cfg.zenoh_multicast_scouting)))
        conf.insert_json5(SHARED_MEMORY_KEY, "false")
        if json.loads(conf.get_json("connect/retry")) is None:
            # Keep retrying a lost vehicle quickly (the default back-off grows to 4 s).
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}))
        for item in cfg.zenoh_cfg or []:
            key, sep, value = item.partition(":")
            if not sep or not key:
                raise LinkError(f"--zenoh-cfg expects KEY:VALUE, got {item!r}")
            conf.insert_json5(key, value)
    except LinkError:
        raise
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError for bad values
        raise LinkError(f"bad Zenoh configuration: {one_line(exc)}") from None
    where = []
    if cfg.zenoh_config:
        where.append(f"config {cfg.zenoh_config}")
    if connect:
        where.append("connecting to " + ", ".join(connect))
    if listen:
        where.append("listening on " + ", ".join(listen))
    return conf, " and ".join(where)


class ZenohLink:
    """Subscriptions under ``garbi/<vehicle-id>/``; all feed ``SampleRing``s and one ``Wakeup``."""

    def __init__(self, session: Any, keys: VehicleKeys, wake: Wakeup,
                 time_ns: Callable[[], int] = time.time_ns, images: bool = True):
        """``images`` False: frames come from elsewhere (``--camera``); the JPEG key is
        not subscribed."""
        self.session = session
        self.keys = keys
        self.wake = wake
        self.frames = SampleRing(8, wake, time_ns)
        self.steps = SampleRing(4096, wake, time_ns)     # lockstep markers: every one matters
        # Ground truth, thrusters and camera info are only logged (with their arrival time):
        # they need not wake the loop, which in lockstep would wake twice more per step.
        self.states = SampleRing(256, None, time_ns)
        self.thrusters = SampleRing(256, None, time_ns)
        self.info = SampleRing(4, None, time_ns)
        self.alive = SampleRing(64, wake, time_ns)
        self._subs = [
            *([session.declare_subscriber(keys.image, self.frames)] if images else []),
            session.declare_subscriber(keys.step, self.steps),
            session.declare_subscriber(keys.state, self.states),
            session.declare_subscriber(keys.thrusters, self.thrusters),
            session.declare_subscriber(keys.info, self.info),
            session.liveliness().declare_subscriber(keys.alive, self.alive, history=True),
        ]

    @property
    def rings(self) -> dict[str, SampleRing]:
        return {"frames": self.frames, "steps": self.steps, "states": self.states,
                "thrusters": self.thrusters, "info": self.info, "alive": self.alive}

    def ask(self, key: str, request: dict | None, timeout_s: float) -> Replies:
        """Send a query; its good replies collect in the returned :class:`Replies` as they
        arrive, each waking the loop, so that the loop goes on handling frames meanwhile.

        No consolidation, so a late reply from one queryable cannot hide an earlier one from
        another; the caller stops reading once it has what it needs, instead of waiting for
        queryables that are slow, hostile or gone."""
        replies = Replies(self.wake)
        payload = json.dumps(request).encode() if request is not None else None
        self.session.get(key, zenoh.handlers.Callback(replies.on_reply, replies.on_done),
                         payload=payload, timeout=timeout_s,
                         consolidation=zenoh.ConsolidationMode.NONE)
        return replies

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self._subs = []


POLL_MAX_READS = 4096
"""Reads per poll at most (a full default socket buffer holds a few hundred datagrams)."""


class MavLink:
    """The MAVLink connection to the vehicle, as a ground station (``sysid``/``compid``,
    255/190 by default: ArduSub's default SYSID_MYGCS, QGroundControl's component)."""

    def __init__(self, url: str, verifier: signing.Verifier | None = None,
                 target_system: int = VEHICLE_SYSID, target_component: int = VEHICLE_COMPID,
                 sysid: int = GCS_SYSID, compid: int = GCS_COMPID):
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=sysid,
                                                   source_component=compid,
                                                   autoreconnect=True)
        except (OSError, ValueError, OverflowError) as exc:
            raise LinkError(f"cannot open MAVLink link {url!r}: {exc}") from exc
        self.url = url
        self.mav = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        self.verifier = verifier
        self.signed = verifier is not None
        if verifier is not None:
            # No allow_unsigned_callback: unsigned and wrongly signed packets are rejected.
            pymavlink_adapter.install_signing(self.mav, verifier, SIGNING_LINK_ID)

    def fileno(self) -> int | None:
        return self.conn.fd

    def wait_readable(self, extra_fds: list, timeout_s: float, own: bool = True) -> None:
        """Wait until this link (unless ``own`` is False) or one of ``extra_fds`` is
        readable, or ``timeout_s`` has passed."""
        fds = [f for f in (self.fileno() if own else None, *extra_fds) if f is not None]
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except (InterruptedError, OSError, ValueError):
            pass

    def poll(self) -> list[Any]:
        """Every message that has arrived, without blocking (BAD_DATA dropped).

        pymavlink reads one datagram per ``recv_msg`` and parses the link as a byte stream:
        a datagram that ends inside a message (a peer's truncated or mutated packet) makes
        it return None while more datagrams wait. So None ends the poll only once the
        socket is empty (after a stall, the vehicle's messages can sit behind such a
        packet), and at most POLL_MAX_READS reads are made, so that a flood cannot hold
        the loop."""
        out = []
        for _ in range(POLL_MAX_READS):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError):
                break
            if msg is None:
                if not self._readable():
                    break
                continue
            if msg.get_type() == "BAD_DATA":
                continue
            out.append(msg)
        return out

    def _readable(self) -> bool:
        fd = self.fileno()
        if fd is None:
            return False
        try:
            return bool(select.select([fd], [], [], 0)[0])
        except (OSError, ValueError):
            return False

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
        pymavlink_adapter.before_send(self.mav, self.verifier)
        self.mav.send(msg)
        return msg

    # Message builders (encode, so the caller can log exactly what went out).
    def heartbeat(self) -> Any:
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                         0, 0, mavlink.MAV_STATE_ACTIVE)

    def manual_control(self, surge: float, yaw: float) -> Any:
        x, y, z, r = manual_control_fields(surge, yaw)
        return self.mav.manual_control_encode(self.target_system, x, y, z, r, 0)

    def arm(self, armed: bool) -> Any:
        return self.mav.command_long_encode(
            self.target_system, self.target_component,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if armed else 0.0, 0, 0, 0, 0, 0, 0)

    def param_read(self, name: str) -> Any:
        return self.mav.param_request_read_encode(self.target_system, self.target_component,
                                                  name.encode("ascii"), -1)

    def message_interval(self, message_id: int, rate_hz: float) -> Any:
        interval_us = int(1e6 / rate_hz) if rate_hz > 0 else -1
        return self.mav.command_long_encode(
            self.target_system, self.target_component,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id), float(interval_us),
            0, 0, 0, 0, 0)

    def signing_counts(self) -> dict[str, int]:
        s = self.mav.signing
        out = {"goodsig": s.goodsig_count, "badsig": s.badsig_count,
               "unsigned": s.unsigned_count, "reject": s.reject_count}
        if self.verifier is not None:
            out["replayed"] = self.verifier.counts.replayed
        return out

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass


class ZenohMavLink(MavLink):
    """:class:`MavLink` over the agent's Zenoh session instead of a socket, on BlueOS
    mavlink-server's keys: frames from the vehicle on ``mavlink_raw/out``, to it on
    ``mavlink_raw/in``. The pump sees the same messages as on UDP.

    The subscriber hands each sample to a :class:`SampleRing` with its own :class:`Wakeup`
    (so ``select`` watches it as it watched the socket, and the lockstep marker wait can
    leave it out). The loop parses each sample on its own with the pymavlink parser (and
    the signing check) of :mod:`garbi_hil.link.pymavlink_adapter`; a sample over
    :data:`MAX_RAW_SAMPLE_BYTES`, or one holding a bad frame, is a counted drop
    (:meth:`drop_counts`)."""

    def __init__(self, session: Any, verifier: signing.Verifier | None = None,
                 target_system: int = VEHICLE_SYSID, target_component: int = VEHICLE_COMPID,
                 sysid: int = GCS_SYSID, compid: int = GCS_COMPID):
        self.url = f"Zenoh {zk.BLUEOS_RAW_OUT}|in"
        self.conn = None
        self.mav = pymavlink_adapter.new_parser(self, sysid, compid)
        self.target_system = target_system
        self.target_component = target_component
        self.verifier = verifier
        self.signed = verifier is not None
        if verifier is not None:
            pymavlink_adapter.install_signing(self.mav, verifier, SIGNING_LINK_ID)
        self.wake = Wakeup()
        self.ring = SampleRing(RAW_RING, self.wake)
        self.drops = {"oversize": 0, "bad_frame": 0, "unsigned": 0}
        self.tx_errors = 0
        self._closed = False
        self._entities: list[Any] = []
        try:
            self._pub = session.declare_publisher(
                zk.BLUEOS_RAW_IN, congestion_control=zenoh.CongestionControl.BLOCK,
                express=True)
            self._entities = [self._pub,
                              session.declare_subscriber(zk.BLUEOS_RAW_OUT, self.ring)]
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
            self.close()
            raise LinkError(f"cannot declare MAVLink on Zenoh: {one_line(exc)}") from exc

    def fileno(self) -> int | None:
        return None if self._closed else self.wake.fileno()

    def poll(self) -> list[Any]:
        """Every message that has arrived, without blocking (bad samples counted)."""
        if self._closed:
            return []
        self.wake.drain()
        out = []
        mav = self.mav
        for _arrival, sample in self.ring.take_all():
            data = as_bytes(sample.payload)
            if len(data) > MAX_RAW_SAMPLE_BYTES:
                self.drops["oversize"] += 1
                continue
            pymavlink_adapter.reset_parser(mav)  # each sample stands alone
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink choking on a peer's bytes
                msgs = []
                self.drops["bad_frame"] += 1
            for msg in msgs:
                if msg.get_type() == "BAD_DATA" or msg.get_type().startswith("UNKNOWN"):
                    unsigned = getattr(msg, "reason", "") == "Invalid signature"
                    self.drops["unsigned" if unsigned else "bad_frame"] += 1
                    continue
                out.append(msg)
            if mav.buf_len() > 0:
                self.drops["bad_frame"] += 1  # a truncated frame at the end
        pymavlink_adapter.reset_parser(mav)
        return out

    def write(self, buf: bytes) -> None:
        """Called by the packer with one packed (and signed) frame."""
        try:
            self._pub.put(bytes(buf))
        except Exception:  # noqa: BLE001 - zenoh raises ZError once the session closes
            self.tx_errors += 1

    def forget_stale_peers(self, max_age_s: float = 2.0) -> None:
        """Nothing to forget: Zenoh routes to whoever subscribes."""

    def drop_counts(self) -> dict[str, int]:
        return {**self.drops, "overwritten": self.ring.overwritten,
                "tx_errors": self.tx_errors}

    def undeclare(self) -> None:
        """Drop the subscription and the publisher; call it while the session is open (a
        subscriber left to the interpreter's shutdown can hang the exit)."""
        entities, self._entities = self._entities, []
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass

    def close(self) -> None:
        """:meth:`undeclare`, then the wake-up fd: call it once the session is closed, so
        that no late callback can signal a closed (or reused) descriptor."""
        if self._closed:
            return
        self._closed = True
        self.undeclare()
        self.wake.close()
