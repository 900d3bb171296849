"""A user-space link-impairment proxy for UDP (MAVLink) and TCP (Zenoh): netem without the kernel.

The kernel's netem qdisc is not available on our machines, so the impairment happens in a
proxy that sits between the two ends on this host::

    emulator --udpout--> [LISTEN  netem  ->TARGET] --> agent (udp: bind)
    agent    --tcp-----> [LISTEN  netem  ->TARGET] --> emulator (Zenoh listen)

A *flow* is one ``LISTEN -> TARGET`` pair. The side that sends first (UDP) or connects
(TCP) to LISTEN is the *client*; ``forward`` is client -> target and ``reverse`` is target
-> client. Each direction has its own :class:`Impairment` and its own random stream.

What each knob means
--------------------
* ``delay``, ``jitter``: UDP, each datagram's one-way delay is ``delay + U(-jitter, jitter)``
  (``normal``: N(delay, jitter)), at least 0; as with netem, jitter wider than the gap
  between packets reorders them. TCP, each chunk read from a socket gets such a delay, but
  is never delivered before the chunk read before it: the byte order is kept, and a long
  delay holds up everything behind it (head-of-line blocking).
* ``loss``: UDP, the datagram is dropped (Bernoulli). TCP cannot lose bytes: the chunk
  stands for a lost segment and arrives ``rto_ms`` late, as a retransmission would (Linux's
  minimum RTO is 200 ms), and everything behind it waits.
* ``duplicate``: UDP, a second copy is sent with a delay of its own. TCP, no effect on the
  byte stream (the receiver's TCP drops duplicates); only counted.
* ``reorder``: UDP, the datagram is held ``reorder_ms`` longer, so later ones overtake it.
  TCP, the receiver's TCP would put the segments back in order, so the chunk and everything
  behind it wait ``reorder_ms`` (head-of-line blocking).
* ``outage``: UDP, datagrams sent during an outage are dropped. TCP, bytes sent during an
  outage, or due while it lasts, arrive when it ends plus their delay (retransmitted; the
  connection stays up, as TCP's does for outages shorter than its give-up time).

Outages are windows on the proxy's clock: the first starts ``outage_at_s`` after start,
lasts ``outage_s``, and repeats every ``outage_every_s`` (0: once).

Seeding
-------
Every direction of every UDP client session and TCP connection draws from its own
``random.Random`` seeded with ``"<seed>/<flow>/<session>/<direction>"``, and each packet or
chunk makes the same draws whatever the knobs are (loss, duplicate, reorder, two delays).
With one seed the n-th packet of a direction has the same fate in every run, and a higher
loss only adds drops to those of a lower one.

Use
---
In a program, :class:`NetemProxy` (asyncio) or :class:`ProxyThread` (its own thread)::

    with ProxyThread(udp=[(("127.0.0.1", 0), ("127.0.0.1", 14550))],
                     forward=Impairment(delay_ms=50, jitter_ms=20, loss=0.05), seed=1) as p:
        port = p.udp_ports[0]          # send here instead of 14550

As a command, ``python -m garbi_hil.rig.netem`` (``garbi-netem``); see ``--help``.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import random
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from garbi_hil.cli_common import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    OneLineParser,
    exit_code,
    fail,
)
from garbi_hil.errors import GarbiError

PROG = "garbi-netem"
FORWARD, REVERSE = "forward", "reverse"
Address = tuple[str, int]
Tap = Callable[[str, int, str, bytes, float], None]
"""``tap(kind, flow, direction, data, delivered_at)``: called for every delivered datagram
or chunk (``delivered_at`` on ``time.monotonic``), from the proxy's event loop."""

UDP_IDLE_S = 300.0
"""A UDP client session without traffic either way for this long is closed."""
TCP_CHUNK = 65536
TCP_QUEUE_CHUNKS = 1024
"""Chunks in flight per TCP direction before the proxy stops reading (flow control)."""


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link does to the traffic. The defaults are a perfect link."""

    delay_ms: float = 0.0
    """Mean one-way delay [ms]."""
    jitter_ms: float = 0.0
    """Half-width of the uniform delay spread, or the std of the normal one [ms]."""
    distribution: str = "uniform"
    """``uniform``: delay + U(-jitter, +jitter), as netem; ``normal``: N(delay, jitter)."""
    loss: float = 0.0
    """Probability that a datagram is dropped (TCP: that a chunk is retransmitted)."""
    duplicate: float = 0.0
    """Probability that a datagram is sent twice (TCP: no effect)."""
    reorder: float = 0.0
    """Probability that a datagram (TCP: chunk) is held back ``reorder_ms`` longer."""
    reorder_ms: float = 20.0
    """Extra hold of a reordered datagram or chunk [ms]."""
    rto_ms: float = 200.0
    """TCP: extra latency of a "lost" chunk, the retransmission time-out [ms]."""
    outage_s: float = 0.0
    """Length of each outage [s]; 0: no outages."""
    outage_at_s: float = 10.0
    """Start of the first outage after the proxy starts [s]."""
    outage_every_s: float = 0.0
    """Period of the outages [s]; 0: a single outage."""

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "reorder_ms", "rto_ms", "outage_s", "outage_at_s",
                     "outage_every_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("loss", "duplicate", "reorder"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if self.distribution not in ("uniform", "normal"):
            raise ValueError(f"distribution must be uniform or normal, got {self.distribution!r}")
        if self.outage_s and self.outage_every_s and self.outage_every_s <= self.outage_s:
            raise ValueError("outage_every_s must be longer than outage_s")

    def sample_delay_s(self, rng: random.Random) -> float:
        """One delay draw [s] (always exactly one draw from ``rng``)."""
        if self.distribution == "normal":
            ms = rng.gauss(self.delay_ms, self.jitter_ms)
        else:
            ms = self.delay_ms + self.jitter_ms * (2.0 * rng.random() - 1.0)
        return max(ms, 0.0) / 1000.0

    def outage_end(self, t: float) -> float | None:
        """If ``t`` (s since the proxy started) is inside an outage, when it ends."""
        if self.outage_s <= 0 or t < self.outage_at_s:
            return None
        since = t - self.outage_at_s
        if self.outage_every_s > 0:
            since %= self.outage_every_s
        elif since >= self.outage_s:
            return None
        return t - since + self.outage_s if since < self.outage_s else None

    def describe(self) -> str:
        if self == Impairment():
            return "perfect"
        parts = [f"delay {self.delay_ms:g}±{self.jitter_ms:g} ms"
                 + (" normal" if self.distribution == "normal" else "")]
        if self.loss:
            parts.append(f"loss {self.loss:.3g}")
        if self.duplicate:
            parts.append(f"dup {self.duplicate:.3g}")
        if self.reorder:
            parts.append(f"reorder {self.reorder:.3g} (+{self.reorder_ms:g} ms)")
        if self.loss or self.reorder:
            parts.append(f"tcp rto {self.rto_ms:g} ms")
        if self.outage_s:
            every = f" every {self.outage_every_s:g} s" if self.outage_every_s else ""
            parts.append(f"outage {self.outage_s:g} s at {self.outage_at_s:g} s{every}")
        return ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FIELDS = {f.name.replace("_", "-"): f for f in dataclasses.fields(Impairment)}


def parse_impairment(spec: str, base: Impairment | None = None) -> Impairment:
    """``"delay-ms=50,jitter-ms=20,loss=0.05"`` on top of ``base`` (names as the flags)."""
    changes: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip().replace("_", "-")
        if not sep or key not in FIELDS:
            raise ValueError(f"unknown impairment {item!r} (known: {', '.join(FIELDS)})")
        name = FIELDS[key].name
        if name == "distribution":
            changes[name] = value.strip()
        else:
            try:
                changes[name] = float(value)
            except ValueError:
                raise ValueError(f"{key} needs a number, got {value!r}") from None
    return dataclasses.replace(base or Impairment(), **changes)


@dataclass
class DirectionStats:
    """Counters of one direction (summed over sessions and connections of a flow)."""

    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    lost: int = 0
    """UDP: dropped by ``loss``; TCP: chunks retransmitted late."""
    outage_lost: int = 0
    """UDP: dropped in an outage; TCP: chunks held until an outage ended."""
    duplicated: int = 0
    reordered: int = 0
    send_errors: int = 0
    delay_ms_sum: float = 0.0
    delay_ms_max: float = 0.0

    def delivered(self, n: int, delay_s: float) -> None:
        self.packets_out += 1
        self.bytes_out += n
        ms = delay_s * 1000.0
        self.delay_ms_sum += ms
        self.delay_ms_max = max(self.delay_ms_max, ms)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["delay_ms_mean"] = self.delay_ms_sum / self.packets_out if self.packets_out else None
        del d["delay_ms_sum"]
        return d


class Shaper:
    """The fate of each packet or chunk of one direction: a seeded RNG and the impairment."""

    def __init__(self, impairment: Impairment, rng: random.Random, origin: float,
                 stats: DirectionStats):
        self.imp = impairment
        self.rng = rng
        self.origin = origin
        self.stats = stats
        self.last_due = 0.0  # TCP: the byte stream's delivery times never go back

    def _draws(self) -> tuple[float, float, float, float, float]:
        r = self.rng
        return (r.random(), r.random(), r.random(), self.imp.sample_delay_s(r),
                self.imp.sample_delay_s(r))

    def udp(self, now: float) -> list[float]:
        """Delivery times of this datagram's copies (empty: dropped)."""
        u_loss, u_dup, u_reorder, d1, d2 = self._draws()
        imp = self.imp
        if imp.outage_end(now - self.origin) is not None:
            self.stats.outage_lost += 1
            return []
        if u_loss < imp.loss:
            self.stats.lost += 1
            return []
        if u_reorder < imp.reorder:
            self.stats.reordered += 1
            d1 += imp.reorder_ms / 1000.0
        times = [now + d1]
        if u_dup < imp.duplicate:
            self.stats.duplicated += 1
            times.append(now + d2)
        return times

    def tcp(self, now: float) -> float:
        """Delivery time of this chunk, never before the previous chunk's."""
        u_loss, u_dup, u_reorder, d1, _ = self._draws()
        imp = self.imp
        due = now + d1
        if u_loss < imp.loss:
            self.stats.lost += 1
            due += imp.rto_ms / 1000.0
        if u_reorder < imp.reorder:
            self.stats.reordered += 1
            due += imp.reorder_ms / 1000.0
        if u_dup < imp.duplicate:
            self.stats.duplicated += 1
        # Sent during an outage, or due while one lasts: retransmitted when it ends.
        for t in (now, due):
            end = imp.outage_end(t - self.origin)
            if end is not None:
                self.stats.outage_lost += 1
                due = max(due, self.origin + end + d1)
                break
        due = max(due, self.last_due)
        self.last_due = due
        return due


@dataclass
class Flow:
    kind: str  # "udp" or "tcp"
    listen: Address
    target: Address
    forward: Impairment
    reverse: Impairment
    index: int = 0
    stats: dict[str, DirectionStats] = field(
        default_factory=lambda: {FORWARD: DirectionStats(), REVERSE: DirectionStats()})
    sessions: int = 0
    """UDP client sessions or TCP connections opened so far."""
    connect_failures: int = 0
    bound: Address | None = None


def parse_address(text: str, default_host: str = "127.0.0.1") -> Address:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"bad port in {text!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"port out of range in {text!r}")
    return host or default_host, number


def parse_pair(text: str) -> tuple[Address, Address]:
    """``[LHOST:]LPORT:[THOST:]TPORT`` -> (listen, target); hosts default to 127.0.0.1."""
    parts = text.split(":")
    if len(parts) == 2:
        return parse_address(parts[0]), parse_address(parts[1])
    if len(parts) == 3:  # LPORT:THOST:TPORT
        return parse_address(parts[0]), parse_address(":".join(parts[1:]))
    if len(parts) == 4:
        return parse_address(":".join(parts[:2])), parse_address(":".join(parts[2:]))
    raise ValueError(f"expected [LHOST:]LPORT:[THOST:]TPORT, got {text!r}")


class _UdpSession:
    """One UDP client of a flow: its own socket towards the target."""

    def __init__(self, proxy: NetemProxy, flow: Flow, listen_sock: socket.socket,
                 client: Address, number: int):
        self.proxy, self.flow, self.client, self.listen_sock = proxy, flow, client, listen_sock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.connect(flow.target)
        self.last_activity = time.monotonic()
        self.forward = proxy.shaper(flow, number, FORWARD)
        self.reverse = proxy.shaper(flow, number, REVERSE)
        proxy.loop.add_reader(self.sock.fileno(), self.on_reply)

    def on_request(self, data: bytes, now: float) -> None:
        self.last_activity = now
        self.proxy.schedule(self.flow, FORWARD, self.forward, data, now, self.send_to_target)

    def on_reply(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            except OSError:  # ICMP port unreachable from a target that is not up yet
                self.flow.stats[REVERSE].send_errors += 1
                continue
            now = time.monotonic()
            self.last_activity = now
            self.proxy.schedule(self.flow, REVERSE, self.reverse, data, now, self.send_to_client)

    def send_to_target(self, data: bytes) -> bool:
        try:
            self.sock.send(data)
            return True
        except OSError:
            return False

    def send_to_client(self, data: bytes) -> bool:
        try:
            self.listen_sock.sendto(data, self.client)
            return True
        except OSError:
            return False

    def close(self) -> None:
        try:
            self.proxy.loop.remove_reader(self.sock.fileno())
        except (ValueError, OSError):
            pass
        self.sock.close()


class NetemProxy:
    """UDP and TCP flows with impairments, on one asyncio loop. ``await start()``, then
    ``await stop()``; :class:`ProxyThread` does it in a thread of its own."""

    def __init__(self, udp: list[tuple[Address, Address]] = (),
                 tcp: list[tuple[Address, Address]] = (), *,
                 forward: Impairment | None = None, reverse: Impairment | None = None,
                 seed: int = 0, tap: Tap | None = None):
        forward = forward or Impairment()
        reverse = reverse if reverse is not None else forward
        self.flows = [Flow("udp", a, b, forward, reverse, i) for i, (a, b) in enumerate(udp)]
        self.flows += [Flow("tcp", a, b, forward, reverse, i) for i, (a, b) in enumerate(tcp)]
        self.seed = seed
        self.tap = tap
        self.origin = 0.0
        self.loop: asyncio.AbstractEventLoop | None = None
        self._udp_socks: list[socket.socket] = []
        self._udp_sessions: dict[tuple[int, Address], _UdpSession] = {}
        self._servers: list[asyncio.base_events.Server] = []
        self._conn_tasks: set[asyncio.Task] = set()
        self._timers: dict[int, asyncio.TimerHandle] = {}
        self._timer_ids = 0
        self._housekeeping: asyncio.Task | None = None

    # ------------------------------------------------------------------ set-up
    def shaper(self, flow: Flow, session: int, direction: str) -> Shaper:
        rng = random.Random(f"{self.seed}/{flow.kind}{flow.index}/{session}/{direction}")
        imp = flow.forward if direction == FORWARD else flow.reverse
        return Shaper(imp, rng, self.origin, flow.stats[direction])

    async def start(self) -> None:
        """Bind every listen address (port 0 picks a free one, see ``flow.bound``)."""
        self.loop = asyncio.get_running_loop()
        self.origin = time.monotonic()
        try:
            for flow in self.flows:
                if flow.kind == "udp":
                    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    self._udp_socks.append(sock)
                    sock.setblocking(False)
                    sock.bind(flow.listen)
                    flow.bound = sock.getsockname()[:2]
                    self.loop.add_reader(sock.fileno(), self._on_udp_listen, flow, sock)
                else:
                    server = await asyncio.start_server(
                        lambda r, w, f=flow: self._on_tcp_client(f, r, w),
                        flow.listen[0], flow.listen[1], reuse_address=True)
                    self._servers.append(server)
                    flow.bound = server.sockets[0].getsockname()[:2]
        except BaseException:
            await self.stop()
            raise
        self._housekeeping = asyncio.create_task(self._expire_udp_sessions())

    # ------------------------------------------------------------------ scheduling
    def schedule(self, flow: Flow, direction: str, shaper: Shaper, data: bytes, now: float,
                 send: Callable[[bytes], bool]) -> None:
        stats = flow.stats[direction]
        stats.packets_in += 1
        stats.bytes_in += len(data)
        for due in shaper.udp(now):
            self._timer_ids += 1
            self._timers[self._timer_ids] = self.loop.call_at(
                due, self._deliver, self._timer_ids, flow, direction, data, now, send)

    def _deliver(self, timer: int, flow: Flow, direction: str, data: bytes, received: float,
                 send: Callable[[bytes], bool]) -> None:
        self._timers.pop(timer, None)
        now = time.monotonic()
        stats = flow.stats[direction]
        if send(data):
            stats.delivered(len(data), now - received)
            if self.tap is not None:
                self.tap(flow.kind, flow.index, direction, data, now)
        else:
            stats.send_errors += 1

    # ------------------------------------------------------------------ UDP
    def _on_udp_listen(self, flow: Flow, sock: socket.socket) -> None:
        while True:
            try:
                data, client = sock.recvfrom(65536)
            except BlockingIOError:
                return
            except OSError:
                flow.stats[REVERSE].send_errors += 1  # ICMP for an earlier reply
                continue
            key = (id(flow), client[:2])
            session = self._udp_sessions.get(key)
            if session is None:
                session = _UdpSession(self, flow, sock, client[:2], flow.sessions)
                flow.sessions += 1
                self._udp_sessions[key] = session
            session.on_request(data, time.monotonic())

    async def _expire_udp_sessions(self) -> None:
        while True:
            await asyncio.sleep(min(UDP_IDLE_S / 4, 30.0))
            now = time.monotonic()
            for key, session in list(self._udp_sessions.items()):
                if now - session.last_activity > UDP_IDLE_S:
                    session.close()
                    del self._udp_sessions[key]

    # ------------------------------------------------------------------ TCP
    async def _on_tcp_client(self, flow: Flow, reader: asyncio.StreamReader,
                             writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._conn_tasks.add(task)
        number = flow.sessions
        flow.sessions += 1
        try:
            try:
                up_reader, up_writer = await asyncio.open_connection(*flow.target)
            except OSError:
                flow.connect_failures += 1
                return
            pipes = [asyncio.create_task(self._pipe(flow, FORWARD, number, reader, up_writer)),
                     asyncio.create_task(self._pipe(flow, REVERSE, number, up_reader, writer))]
            try:
                done, pending = await asyncio.wait(pipes, return_when=asyncio.FIRST_EXCEPTION)
                for p in done:  # both ended cleanly (EOF each way), or one failed
                    if not p.cancelled() and p.exception() is not None:
                        for other in pending:
                            other.cancel()
                if pending:
                    await asyncio.wait(pending)
            finally:
                for p in pipes:
                    p.cancel()
                up_writer.close()
        except asyncio.CancelledError:
            pass
        finally:
            writer.close()
            self._conn_tasks.discard(task)

    async def _pipe(self, flow: Flow, direction: str, number: int,
                    reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        shaper = self.shaper(flow, number, direction)
        stats = flow.stats[direction]
        queue: asyncio.Queue = asyncio.Queue(TCP_QUEUE_CHUNKS)

        async def deliver() -> None:
            while True:
                due, received, data = await queue.get()
                wait = due - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                if data is None:
                    if writer.can_write_eof():
                        writer.write_eof()
                    return
                writer.write(data)
                await writer.drain()
                now = time.monotonic()
                stats.delivered(len(data), now - received)
                if self.tap is not None:
                    self.tap(flow.kind, flow.index, direction, data, now)

        sender = asyncio.create_task(deliver())
        try:
            while True:
                read = asyncio.create_task(reader.read(TCP_CHUNK))
                await asyncio.wait([read, sender], return_when=asyncio.FIRST_COMPLETED)
                if sender.done():  # the far side went away
                    read.cancel()
                    sender.result()
                    return
                data = read.result()
                now = time.monotonic()
                if not data:
                    await queue.put((max(now, shaper.last_due), now, None))
                    break
                stats.packets_in += 1
                stats.bytes_in += len(data)
                await queue.put((shaper.tcp(now), now, data))
            await sender
        finally:
            sender.cancel()

    # ------------------------------------------------------------------ stop and report
    async def stop(self) -> None:
        """Close everything: listeners, sessions, connections, pending deliveries."""
        if self._housekeeping is not None:
            self._housekeeping.cancel()
        for server in self._servers:
            server.close()
        for task in list(self._conn_tasks):
            task.cancel()
        if self._conn_tasks:
            await asyncio.wait(list(self._conn_tasks), timeout=2.0)
        for server in self._servers:
            try:
                await asyncio.wait_for(server.wait_closed(), 2.0)
            except TimeoutError:
                pass
        self._servers.clear()
        for handle in self._timers.values():
            handle.cancel()
        self._timers.clear()
        for session in self._udp_sessions.values():
            session.close()
        self._udp_sessions.clear()
        for sock in self._udp_socks:
            if self.loop is not None and sock.fileno() >= 0:
                try:
                    self.loop.remove_reader(sock.fileno())
                except (ValueError, OSError):
                    pass
            sock.close()
        self._udp_socks.clear()

    def stats(self) -> dict[str, Any]:
        return {"seed": self.seed, "flows": [{
            "kind": f.kind, "listen": f"{f.listen[0]}:{f.listen[1]}",
            "bound": f"{f.bound[0]}:{f.bound[1]}" if f.bound else None,
            "target": f"{f.target[0]}:{f.target[1]}",
            "forward_impairment": f.forward.to_dict(), "reverse_impairment": f.reverse.to_dict(),
            "sessions": f.sessions, "connect_failures": f.connect_failures,
            FORWARD: self._direction(f, FORWARD), REVERSE: self._direction(f, REVERSE)}
            for f in self.flows]}

    @staticmethod
    def _direction(flow: Flow, direction: str) -> dict[str, Any]:
        d = flow.stats[direction].to_dict()
        if flow.kind == "tcp":
            # chunks read but never written: in flight when their connection closed
            d["undelivered_at_close"] = d["packets_in"] - d["packets_out"]
        return d


class ProxyThread:
    """A :class:`NetemProxy` on an event loop in its own (daemon) thread.

    ``start()`` returns once every listen address is bound (or raises what binding
    raised); ``stop()`` closes everything and joins the thread. Also a context manager."""

    def __init__(self, udp: list[tuple[Address, Address]] = (),
                 tcp: list[tuple[Address, Address]] = (), **kwargs: Any):
        self.proxy = NetemProxy(udp, tcp, **kwargs)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name="netem", daemon=True)
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stopped: asyncio.Event | None = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stopped = asyncio.Event()
        try:
            await self.proxy.start()
        except BaseException as exc:  # noqa: BLE001 - handed to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        await self._stopped.wait()
        await self.proxy.stop()

    def start(self) -> ProxyThread:
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error
        return self

    def stop(self) -> None:
        if self._thread.is_alive() and self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(10.0)

    @property
    def udp_ports(self) -> list[int]:
        return [f.bound[1] for f in self.proxy.flows if f.kind == "udp"]

    @property
    def tcp_ports(self) -> list[int]:
        return [f.bound[1] for f in self.proxy.flows if f.kind == "tcp"]

    def stats(self) -> dict[str, Any]:
        """A snapshot (counters may move while it is taken)."""
        return self.proxy.stats()

    def __enter__(self) -> ProxyThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# ---------------------------------------------------------------------- command line
def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
    return value


def _pair(text: str) -> tuple[Address, Address]:
    try:
        return parse_pair(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Impair a UDP or TCP link in user space: delay, jitter, loss,\n"
                    "duplication, reordering and outages, per direction, seeded.",
        epilog="""\
Directions: the side that sends first (UDP) or connects (TCP) to LISTEN is the client;
'forward' is client -> target, 'reverse' is target -> client. The impairment flags set
both; --forward / --reverse override one direction with KEY=VALUE,... using the flag
names, e.g. --reverse loss=0,delay-ms=5.

On TCP nothing is lost or reordered: every chunk keeps its byte order, 'loss' and
'reorder' become extra latency (retransmission after --rto-ms, head-of-line blocking for
--reorder-ms) and 'duplicate' has no effect. See garbi_hil/rig/netem.py.

Example, MAVLink from an emulator (udpout:127.0.0.1:14551) to an agent on 14550, and the
agent's Zenoh (connect tcp/127.0.0.1:7448) to an emulator listening on 7447:
  garbi-netem --udp 14551:14550 --tcp 7448:7447 --delay-ms 50 --jitter-ms 20 --loss 0.05

Exit codes: 0 stopped by a signal or --duration, 1 failure at run time, 2 bad
arguments or a listen address that cannot be bound.""")
    ap.add_argument("--udp", action="append", type=_pair, default=[],
                    metavar="[LHOST:]LPORT:[THOST:]TPORT",
                    help="a UDP flow: listen on LHOST:LPORT, forward to THOST:TPORT (hosts "
                         "default to 127.0.0.1); repeatable")
    ap.add_argument("--tcp", action="append", type=_pair, default=[],
                    metavar="[LHOST:]LPORT:[THOST:]TPORT", help="a TCP flow; repeatable")
    imp = ap.add_argument_group("impairments (both directions)")
    imp.add_argument("--delay-ms", type=_non_negative, default=0.0, help="mean one-way "
                     "delay [ms] (default 0)")
    imp.add_argument("--jitter-ms", type=_non_negative, default=0.0,
                     help="delay spread [ms]: half-width (uniform) or std (normal) (default 0)")
    imp.add_argument("--distribution", choices=("uniform", "normal"), default="uniform",
                     help="delay distribution (default uniform, as netem)")
    imp.add_argument("--loss", type=_probability, default=0.0,
                     help="probability of losing a datagram; TCP: of a chunk coming "
                          "--rto-ms late (default 0)")
    imp.add_argument("--duplicate", type=_probability, default=0.0,
                     help="probability of sending a datagram twice (default 0)")
    imp.add_argument("--reorder", type=_probability, default=0.0,
                     help="probability of holding a datagram (TCP: a chunk and all after "
                          "it) --reorder-ms longer (default 0)")
    imp.add_argument("--reorder-ms", type=_non_negative, default=20.0,
                     help="extra hold of a reordered datagram [ms] (default 20)")
    imp.add_argument("--rto-ms", type=_non_negative, default=200.0,
                     help="TCP retransmission delay of a 'lost' chunk [ms] (default 200)")
    imp.add_argument("--outage-s", type=_non_negative, default=0.0,
                     help="link outages of this length [s] (default 0: none)")
    imp.add_argument("--outage-at-s", type=_non_negative, default=10.0,
                     help="first outage this long after start [s] (default 10)")
    imp.add_argument("--outage-every-s", type=_non_negative, default=0.0,
                     help="repeat outages with this period [s] (default 0: once)")
    ap.add_argument("--forward", default="", metavar="KEY=VALUE,...",
                    help="override impairments of the forward direction (client -> target)")
    ap.add_argument("--reverse", default="", metavar="KEY=VALUE,...",
                    help="override impairments of the reverse direction (target -> client)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--duration", type=_non_negative, metavar="S",
                    help="stop after S seconds (default: run until SIGINT or SIGTERM)")
    ap.add_argument("--stats-json", type=Path, metavar="FILE",
                    help="write the per-flow, per-direction counters here on exit")
    return ap


def impairments_from_args(args: argparse.Namespace) -> tuple[Impairment, Impairment]:
    both = Impairment(delay_ms=args.delay_ms, jitter_ms=args.jitter_ms,
                      distribution=args.distribution, loss=args.loss,
                      duplicate=args.duplicate, reorder=args.reorder,
                      reorder_ms=args.reorder_ms, rto_ms=args.rto_ms, outage_s=args.outage_s,
                      outage_at_s=args.outage_at_s, outage_every_s=args.outage_every_s)
    return parse_impairment(args.forward, both), parse_impairment(args.reverse, both)


async def _serve(proxy: NetemProxy, duration: float | None, stop: asyncio.Event) -> None:
    try:
        await asyncio.wait_for(stop.wait(), duration)
    except TimeoutError:
        pass


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.udp and not args.tcp:
        ap.error("give at least one --udp or --tcp flow")
    try:
        forward, reverse = impairments_from_args(args)
    except ValueError as exc:
        ap.error(str(exc))
    proxy = NetemProxy(args.udp, args.tcp, forward=forward, reverse=reverse, seed=args.seed)

    async def run() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(s, stop.set)
        try:
            await proxy.start()
        except OSError as exc:
            return fail(PROG, f"cannot listen: {exc.strerror or exc}", EXIT_USAGE)
        flows = "; ".join(f"{f.kind} {f.bound[0]}:{f.bound[1]} -> {f.target[0]}:{f.target[1]}"
                          for f in proxy.flows)
        how = (f"both ways {forward.describe()}" if forward == reverse else
               f"forward {forward.describe()}; reverse {reverse.describe()}")
        print(f"{PROG}: listening on {flows}; {how}; seed {args.seed}", flush=True)
        try:
            await _serve(proxy, args.duration, stop)
        finally:
            await proxy.stop()
        return EXIT_OK

    try:
        code = asyncio.run(run())
    except GarbiError as exc:
        return fail(PROG, str(exc), exit_code(exc))
    except Exception as exc:  # noqa: BLE001 - one line, not a traceback
        return fail(PROG, str(exc), EXIT_FAILURE)
    if code != EXIT_OK:
        return code
    stats = proxy.stats()
    for f in stats["flows"]:
        fw, rv = f[FORWARD], f[REVERSE]
        print(f"{PROG}: {f['kind']} {f['bound']}: forward {fw['packets_in']} in "
              f"{fw['packets_out']} out {fw['lost']} lost; reverse {rv['packets_in']} in "
              f"{rv['packets_out']} out {rv['lost']} lost", file=sys.stderr, flush=True)
    if args.stats_json:
        try:
            args.stats_json.write_text(json.dumps(stats, indent=1) + "\n")
        except OSError as exc:
            return fail(PROG, f"cannot write {args.stats_json}: {exc.strerror}", EXIT_FAILURE)
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
