"""MAVLink on Zenoh, the BlueOS way (``--blueos``): one more link of the vehicle.

A BlueOS companion's ``mavlink-server`` is a Zenoh client of the vehicle's router and
carries every MAVLink message both ways (``garbi_hil.contract.zenoh_keys``, "BlueOS"):

* ``mavlink_raw/out``: each frame the vehicle sends, as bytes (one frame per sample);
* ``mavlink/out`` and ``mavlink/{sysid}/{compid}/{NAME}``: the same message as JSON
  (:mod:`garbi_hil.link.mavlink_json`), published only while someone subscribes;
* ``mavlink_raw/in``: frames to the vehicle, each sample parsed on its own (a truncated
  frame cannot eat the next sample), as a UDP datagram;
* ``mavlink/in``: JSON messages to the vehicle. Each is turned back into the MAVLink 2
  frame it stands for and parsed like one, so it meets the same dispatch, counters and
  signing rules as any other link: with ``--signing-key`` a JSON message, which cannot
  carry a signature, is refused as unsigned (send signed frames on ``mavlink_raw/in``).

:class:`ZenohMavlinkLink` is a :class:`~firmware_emulator.transport.Link` whose bytes travel
as Zenoh samples. Its subscriber callbacks, on Zenoh threads, only copy the payload (refusing
one over :data:`MAX_SAMPLE_BYTES`), append it to a bounded inbox and poke an eventfd that the
main loop ``select``s on; the loop parses. Every refusal is counted (``counters``:
``malformed`` and, by reason, ``refused``) and told in one rate-limited line.
"""

from __future__ import annotations

import os
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field

import zenoh

from firmware_emulator.transport import MAX_DATAGRAMS_PER_READ, Link, LinkCounters
from garbi_hil.contract import zenoh_keys as zk
from garbi_hil.link import mavlink_json, signing
from garbi_hil.link import pymavlink_adapter as adapter

MAX_SAMPLE_BYTES = 64 * 1024
"""A raw sample holds a few frames (a MAVLink 2 frame is at most 280 bytes); a JSON one is
at most :data:`garbi_hil.link.mavlink_json.MAX_JSON_BYTES`."""
INBOX_CAPACITY = 1024
"""Samples waiting for the loop; beyond that new ones are dropped (and counted), so a flood
cannot grow memory or push out the commands that came first."""
RAW, JSON = "raw", "json"
URL = f"zenoh:{zk.BLUEOS_RAW_OUT}|in,{zk.BLUEOS_JSON_OUT}|in"


@dataclass
class ZenohLinkCounters(LinkCounters):
    """:class:`~firmware_emulator.transport.LinkCounters`, plus each sample refused before
    parsing, by reason (also counted in ``malformed``): ``oversize``, ``inbox_full``, and
    :data:`garbi_hil.link.mavlink_json.REASONS` for ``mavlink/in``."""

    refused: dict[str, int] = field(default_factory=dict)
    json_in: int = 0
    """JSON messages accepted on ``mavlink/in`` (then counted as a datagram each)."""
    tx_errors: int = 0
    """Puts that Zenoh refused (the session closing)."""


class _Inbox:
    """Filled by Zenoh threads, emptied by the loop; all O(1), no locks, never blocks."""

    def __init__(self, wake_fd: int):
        self.items: deque[tuple[str, bytes]] = deque()
        self._wake_fd = wake_fd
        self.oversize = Counter()
        self.full = Counter()

    def callback(self, kind: str):
        def on_sample(sample) -> None:  # a Zenoh thread
            data = sample.payload.to_bytes()
            if len(data) > MAX_SAMPLE_BYTES:
                self.oversize[kind] += 1  # one subscriber per kind: one writer per key
            elif len(self.items) >= INBOX_CAPACITY:
                self.full[kind] += 1
            else:
                self.items.append((kind, data))
            self.wake()
        return on_sample

    def wake(self) -> None:
        try:
            os.eventfd_write(self._wake_fd, 1)
        except OSError:
            pass  # the counter is saturated: the loop is due anyway


class ZenohMavlinkLink(Link):
    """The vehicle's MAVLink on a Zenoh session (which stays the emulator's to close)."""

    def __init__(self, session, link_id: int, sysid: int, compid: int,
                 verifier: signing.Verifier | None = None, log=None):
        # a Link without a pymavlink connection: the parser, counters and signing only
        self.url, self.link_id, self.scheme = URL, link_id, "zenoh:"
        self.verifier = verifier
        self.counters = ZenohLinkCounters()
        self._log = log or (lambda text: None)
        self.server = False
        self.peers: OrderedDict[tuple, float] = OrderedDict()
        self.closed = False
        self.mav = adapter.new_parser(self, sysid, compid)
        if verifier is not None:
            adapter.install_signing(self.mav, verifier, link_id)
        self._session = session
        self._wake_fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._inbox = _Inbox(self._wake_fd)
        self._seen = {"oversize": Counter(), "inbox_full": Counter()}
        self._by_name: dict[str, object] = {}
        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        self._entities = []
        try:
            self.pub_raw = session.declare_publisher(zk.BLUEOS_RAW_OUT, congestion_control=block,
                                                     express=True)
            self.pub_json = session.declare_publisher(zk.BLUEOS_JSON_OUT,
                                                      congestion_control=drop)
            self._entities = [self.pub_raw, self.pub_json]
            self._entities += [
                session.declare_subscriber(zk.BLUEOS_RAW_IN, self._inbox.callback(RAW)),
                session.declare_subscriber(zk.BLUEOS_JSON_IN, self._inbox.callback(JSON))]
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ reading
    def fileno(self) -> int | None:
        return None if self.closed else self._wake_fd

    @property
    def bound_address(self):
        return None

    def read(self, now_s: float) -> list:
        if self.closed:
            return []
        try:
            os.eventfd_read(self._wake_fd)
        except OSError:
            pass
        self._count_callback_refusals()
        out: list = []
        items = self._inbox.items
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                kind, data = items.popleft()
            except IndexError:
                break
            if kind == RAW:
                out.extend(self.ingest_datagram(data, None, now_s))
            else:
                out.extend(self._ingest_json(data, now_s))
        if items:
            self._inbox.wake()  # the rest on the next turn, after the loop's other work
        return out

    def _ingest_json(self, data: bytes, now_s: float) -> list:
        try:
            header, msg = mavlink_json.parse(data)
            frame = mavlink_json.pack(header, msg)
        except mavlink_json.MavlinkJsonError as exc:
            self.counters.datagrams += 1
            self._refuse(exc.reason, f"{zk.BLUEOS_JSON_IN}: {exc}")
            return []
        self.counters.json_in += 1
        return self.ingest_datagram(frame, None, now_s)

    def _count_callback_refusals(self) -> None:
        for reason, counts in (("oversize", self._inbox.oversize),
                               ("inbox_full", self._inbox.full)):
            seen = self._seen[reason]
            for kind in (RAW, JSON):
                new = counts[kind] - seen[kind]
                if new > 0:
                    seen[kind] += new
                    self.counters.datagrams += new
                    key = zk.BLUEOS_RAW_IN if kind == RAW else zk.BLUEOS_JSON_IN
                    self._refuse(reason, f"{key}: {new} sample(s) "
                                 + (f"over {MAX_SAMPLE_BYTES} bytes" if reason == "oversize"
                                    else f"dropped, {INBOX_CAPACITY} already waiting"), new)

    def _refuse(self, reason: str, text: str, n: int = 1) -> None:
        c = self.counters
        c.malformed += n
        c.refused[reason] = c.refused.get(reason, 0) + n
        self._log(f"MAVLink {text}; dropped ({c.refused[reason]} {reason} so far)")

    # ------------------------------------------------------------------ writing
    def send(self, msg) -> None:
        """Raw frame on ``mavlink_raw/out`` (packed and signed by :class:`Link`), then the
        JSON form to whoever listens."""
        if self.closed:
            return
        super().send(msg)
        name = msg.get_type()
        pub_name = self._by_name.get(name)
        if pub_name is None:
            key = zk.blueos_message_key(msg.get_srcSystem(), msg.get_srcComponent(), name)
            pub_name = self._by_name[name] = self._session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP)
        targets = [p for p in (self.pub_json, pub_name) if p.matching_status]
        if not targets:
            return
        text = mavlink_json.dumps(msg)
        for pub in targets:
            self._put(pub, text, zenoh.Encoding.APPLICATION_JSON)

    def write(self, buf: bytes) -> None:
        """Called by the packer with one packed frame."""
        if not self.closed:
            self._put(self.pub_raw, bytes(buf), None)

    def _put(self, publisher, payload: bytes, encoding) -> None:
        try:
            if encoding is None:
                publisher.put(payload)
            else:
                publisher.put(payload, encoding=encoding)
        except Exception:  # noqa: BLE001 - zenoh raises ZError once the session closes
            self.counters.tx_errors += 1

    def undeclare(self) -> None:
        """Drop the publishers and subscriptions; call it while the session is open (a
        subscriber left to the interpreter's shutdown can hang the exit)."""
        entities = [*self._entities, *self._by_name.values()]
        self._entities, self._by_name = [], {}
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - the session may already be closed
                pass

    def close(self) -> None:
        """:meth:`undeclare`, then the eventfd: call it once the session is closed, so that
        no late callback can write to a closed (or reused) descriptor."""
        if self.closed:
            return
        self.closed = True
        self.undeclare()
        try:
            os.close(self._wake_fd)
        except OSError:
            pass
