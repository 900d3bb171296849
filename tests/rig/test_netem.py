"""The link-impairment proxy (garbi_hil/rig/netem.py) with real sockets on 127.0.0.1: delay
distribution, seeded loss within a binomial bound, duplication, reordering, byte order and
head-of-line latency on TCP, outages, clean shutdown, the command line, and a short
real-time dive of the emulator and the agent through it."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from garbi_hil.contract import log_topics as topics
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.impairment import DirectionStats, Impairment, Shaper, parse_impairment
from garbi_hil.rig.loopback import Children, free_port, wait_for_exit
from garbi_hil.rig.netem import FORWARD, REVERSE, ProxyThread, parse_pair

REPO = Path(__file__).resolve().parents[2]
LOCAL = ("127.0.0.1", 0)
STAMP = struct.Struct("!Iq")  # sequence number, time.monotonic_ns() at the sender


def binomial_bound(n: int, p: float, sigmas: float = 4.0) -> tuple[float, float]:
    sd = math.sqrt(n * p * (1 - p))
    return n * p - sigmas * sd, n * p + sigmas * sd


def replay_udp(imp: Impairment, seed: int, n: int, flow: str = "udp0",
               direction: str = FORWARD) -> list[list[float]]:
    """What the proxy decides for the first n datagrams of a session (times from 0)."""
    shaper = Shaper(imp, random.Random(f"{seed}/{flow}/0/{direction}"), -1e9, DirectionStats())
    return [[t - 0.0 for t in shaper.udp(0.0)] for _ in range(n)]


class UdpSink:
    """A UDP socket read by a thread: (arrival ns, data) for everything that comes."""

    def __init__(self, echo: bool = False):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(LOCAL)
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.got: list[tuple[int, bytes]] = []
        self.echo = echo
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.got.append((time.monotonic_ns(), data))
            if self.echo:
                self.sock.sendto(data, peer)

    def wait_quiet(self, quiet_s: float = 0.3, limit_s: float = 10.0) -> None:
        end = time.monotonic() + limit_s
        last = len(self.got)
        while time.monotonic() < end:
            time.sleep(quiet_s)
            if len(self.got) == last:
                return
            last = len(self.got)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()

    def seqs_and_delays_ms(self) -> list[tuple[int, float]]:
        out = []
        for arrival, data in self.got:
            seq, sent = STAMP.unpack(data[:STAMP.size])
            out.append((seq, (arrival - sent) / 1e6))
        return out


def send_stamped(address, n: int, gap_s: float, sock: socket.socket | None = None) -> None:
    own = sock is None
    sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(n):
        sock.sendto(STAMP.pack(i, time.monotonic_ns()), address)
        if gap_s:
            time.sleep(gap_s)
    if own:
        sock.close()


# ---------------------------------------------------------------------- pure parts
def test_parse_pair_and_impairment_spec():
    assert parse_pair("7448:7447") == (("127.0.0.1", 7448), ("127.0.0.1", 7447))
    assert parse_pair("14551:10.0.0.2:14550") == (("127.0.0.1", 14551), ("10.0.0.2", 14550))
    assert parse_pair("0.0.0.0:1:10.0.0.2:2") == (("0.0.0.0", 1), ("10.0.0.2", 2))
    for bad in ("1", "a:b", "1:2:3:4:5", "1:70000"):
        with pytest.raises(ValueError):
            parse_pair(bad)
    base = Impairment(delay_ms=50, loss=0.05)
    imp = parse_impairment("loss=0, jitter-ms=7,distribution=normal", base)
    assert imp == Impairment(delay_ms=50, jitter_ms=7, distribution="normal", loss=0.0)
    for bad in ("nope=1", "loss", "delay-ms=x", "loss=2", "delay-ms=-1", "distribution=pareto"):
        with pytest.raises(ValueError):
            parse_impairment(bad)
    with pytest.raises(ValueError):
        Impairment(outage_s=5, outage_every_s=5)


def test_outage_windows():
    once = Impairment(outage_s=2, outage_at_s=10)
    assert once.outage_end(9.99) is None and once.outage_end(12.0) is None
    assert once.outage_end(10.0) == 12.0 and once.outage_end(11.5) == 12.0
    periodic = Impairment(outage_s=2, outage_at_s=10, outage_every_s=20)
    assert periodic.outage_end(31.0) == pytest.approx(32.0)
    assert periodic.outage_end(33.0) is None and periodic.outage_end(5.0) is None


def test_seeded_fates_are_reproducible_and_nested():
    """Same seed, same fates; a higher loss only adds drops; other knobs do not move the
    loss pattern (every packet makes the same draws)."""
    n = 5000
    lo = replay_udp(Impairment(loss=0.05), 7, n)
    again = replay_udp(Impairment(loss=0.05), 7, n)
    hi = replay_udp(Impairment(loss=0.10, duplicate=0.3, jitter_ms=5, delay_ms=10), 7, n)
    other = replay_udp(Impairment(loss=0.05), 8, n)
    drops = {i for i, t in enumerate(lo) if not t}
    assert drops == {i for i, t in enumerate(again) if not t}
    assert drops < {i for i, t in enumerate(hi) if not t}
    assert drops != {i for i, t in enumerate(other) if not t}
    low, high = binomial_bound(n, 0.05)
    assert low <= len(drops) <= high


def test_tcp_shaper_never_goes_back_in_time():
    shaper = Shaper(Impairment(delay_ms=30, jitter_ms=30, loss=0.2, reorder=0.2, rto_ms=100),
                    random.Random(1), 0.0, DirectionStats())
    due = [shaper.tcp(i * 0.001) for i in range(2000)]
    assert all(b >= a for a, b in zip(due, due[1:], strict=False))
    assert all(d >= i * 0.001 for i, d in enumerate(due))


# ---------------------------------------------------------------------- UDP, real sockets
@pytest.mark.timeout(60)
@pytest.mark.parametrize("distribution", ["uniform", "normal"])
def test_udp_delay_distribution(distribution):
    delay, jitter, n = 40.0, 10.0 if distribution == "uniform" else 5.0, 300
    sink = UdpSink()
    try:
        imp = Impairment(delay_ms=delay, jitter_ms=jitter, distribution=distribution)
        with ProxyThread(udp=[(LOCAL, sink.address)], forward=imp, seed=3) as p:
            send_stamped(("127.0.0.1", p.udp_ports[0]), n, 0.003)
            sink.wait_quiet()
            stats = p.stats()["flows"][0][FORWARD]
    finally:
        sink.close()
    delays = sorted(d for _, d in sink.seqs_and_delays_ms())
    assert len(delays) == n and stats["packets_out"] == n and stats["lost"] == 0
    # Scheduling on a loaded machine can only make a datagram later, never earlier, and
    # hits a few of them hard: quartiles, not the standard deviation, and the early side
    # checked tightly.
    q1, median, q3 = statistics.quantiles(delays, n=4)
    if distribution == "uniform":  # U(30, 50): quartiles 35 / 40 / 45 ms, IQR = jitter
        assert delays[0] >= delay - jitter - 0.2, delays[0]
        expected_q1, expected_iqr = delay - jitter / 2, jitter
    else:  # N(40, 5): quartiles 40 -/+ 0.674 sigma, IQR = 1.349 sigma
        expected_q1, expected_iqr = delay - 0.674 * jitter, 1.349 * jitter
    assert expected_q1 - 1.0 <= q1 <= expected_q1 + 5.0, (q1, median, q3)
    assert delay - 0.5 <= median <= delay + 5.0, (q1, median, q3)
    assert 0.75 * expected_iqr <= q3 - q1 <= 1.3 * expected_iqr, (q1, median, q3)
    # the proxy's own account agrees with what the receiver measured
    assert abs(stats["delay_ms_mean"] - statistics.mean(delays)) < 5.0


@pytest.mark.timeout(60)
def test_udp_loss_is_seeded_and_within_a_binomial_bound():
    n, p_loss, seed = 2000, 0.1, 11
    imp = Impairment(loss=p_loss)
    sink = UdpSink()
    try:
        with ProxyThread(udp=[(LOCAL, sink.address)], forward=imp, seed=seed) as p:
            send_stamped(("127.0.0.1", p.udp_ports[0]), n, 0.0003)
            sink.wait_quiet()
            stats = p.stats()["flows"][0][FORWARD]
    finally:
        sink.close()
    received = {seq for seq, _ in sink.seqs_and_delays_ms()}
    lost = n - len(received)
    low, high = binomial_bound(n, p_loss)
    assert low <= lost <= high, (lost, low, high)
    assert stats["lost"] == lost and stats["packets_in"] == n
    # exactly the datagrams the seed says, in this run and in any other
    predicted = {i for i, fate in enumerate(replay_udp(imp, seed, n)) if not fate}
    assert set(range(n)) - received == predicted


@pytest.mark.timeout(60)
def test_udp_duplication():
    n, p_dup = 1000, 0.2
    sink = UdpSink()
    try:
        with ProxyThread(udp=[(LOCAL, sink.address)], forward=Impairment(duplicate=p_dup),
                         seed=5) as p:
            send_stamped(("127.0.0.1", p.udp_ports[0]), n, 0.0005)
            sink.wait_quiet()
            stats = p.stats()["flows"][0][FORWARD]
    finally:
        sink.close()
    counts: dict[int, int] = {}
    for seq, _ in sink.seqs_and_delays_ms():
        counts[seq] = counts.get(seq, 0) + 1
    assert set(counts) == set(range(n)) and set(counts.values()) <= {1, 2}
    twice = sum(1 for c in counts.values() if c == 2)
    low, high = binomial_bound(n, p_dup)
    assert low <= twice <= high and twice == stats["duplicated"]
    assert stats["packets_out"] == n + twice


def send_confirmed(p: ProxyThread, n: int, gap_s: float,
                   until_s: float = math.inf) -> list[tuple[float, float]]:
    """Send n stamped datagrams (fewer if the proxy's clock passes ``until_s`` first) to
    the proxy's first UDP port, each after the proxy has read the one before. Returns,
    per datagram, an interval of the proxy's clock (seconds since its origin) that holds
    the moment the proxy read it: from just before the send to just after the proxy's
    count of datagrams in showed it. However late the machine schedules the sender or the
    proxy, the proxy's decision time lies in that interval, so tests can tell the fates
    that timing decides from the ones it cannot."""
    origin = p.proxy.origin
    address = ("127.0.0.1", p.udp_ports[0])
    windows = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i in range(n):
            start = time.monotonic() - origin
            if start >= until_s:
                break
            tx.sendto(STAMP.pack(i, time.monotonic_ns()), address)
            deadline = time.monotonic() + 10.0
            while p.stats()["flows"][0][FORWARD]["packets_in"] <= i:
                assert time.monotonic() < deadline, f"the proxy never read datagram {i}"
                time.sleep(0.0002)
            windows.append((start, time.monotonic() - origin))
            if gap_s:
                time.sleep(gap_s)
    return windows


@pytest.mark.timeout(60)
def test_udp_reordering():
    """Held datagrams (the seeded ones) are overtaken by later datagrams read before the
    hold ends, and nothing else changes order. Which datagram overtakes which depends on
    when the proxy read each, so the test brackets every read time (``send_confirmed``)
    and checks the arrival order of every pair whose order those brackets decide."""
    n, p_reorder, hold_ms, seed = 400, 0.25, 50.0, 2
    imp = Impairment(reorder=p_reorder, reorder_ms=hold_ms)
    held_predicted = {i for i, fate in enumerate(replay_udp(imp, seed, n)) if fate[0] > 0.0}
    results = {}
    for name, impairment in (("reorder", imp), ("none", Impairment(delay_ms=10))):
        sink = UdpSink()
        try:
            with ProxyThread(udp=[(LOCAL, sink.address)], forward=impairment, seed=seed) as p:
                windows = send_confirmed(p, n, 0.001)
                sink.wait_quiet()
                held = p.stats()["flows"][0][FORWARD]["reordered"]
        finally:
            sink.close()
        order = [seq for seq, _ in sink.seqs_and_delays_ms()]
        assert sorted(order) == list(range(n))
        position = {seq: k for k, seq in enumerate(order)}
        extra = {i: (hold_ms / 1000.0 if name == "reorder" and i in held_predicted else 0.0)
                 for i in range(n)}
        decided = overtaken = 0
        for i in range(n):
            due_i = (windows[i][0] + extra[i], windows[i][1] + extra[i])
            for j in range(i + 1, n):
                due_j = (windows[j][0] + extra[j], windows[j][1] + extra[j])
                if due_j[1] < due_i[0]:  # j certainly due first: it must overtake i
                    assert position[j] < position[i], (name, i, j)
                    overtaken += 1
                elif due_i[1] < due_j[0]:  # i certainly due first
                    assert position[i] < position[j], (name, i, j)
                decided += 1 if (due_j[1] < due_i[0] or due_i[1] < due_j[0]) else 0
        late = {seq for k, seq in enumerate(order) if seq < max(order[:k + 1])}
        results[name] = (len(late), held, overtaken, decided)
        if name == "reorder":
            assert late <= held_predicted  # only held datagrams are ever overtaken
            assert held == len(held_predicted)
            # a 50 ms hold against 1 ms gaps (tens of ms on a loaded machine): most held
            # datagrams are surely overtaken
            assert overtaken >= len(held_predicted) // 2, results
    low, high = binomial_bound(n, p_reorder)
    assert low <= results["reorder"][1] <= high
    assert results["none"][:3] == (0, 0, 0)  # no jitter, no reorder: the order is kept
    # nearly every pair's order was decided, so the checks above covered nearly all of them
    assert min(r[3] for r in results.values()) >= 0.9 * n * (n - 1) / 2, results


@pytest.mark.timeout(60)
def test_udp_replies_take_the_reverse_direction_per_client():
    echo = UdpSink(echo=True)
    clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        with ProxyThread(udp=[(LOCAL, echo.address)], forward=Impairment(),
                         reverse=Impairment(delay_ms=30), seed=1) as p:
            rtts = []
            for k, client in enumerate(clients):
                client.settimeout(2.0)
                for i in range(5):
                    t0 = time.monotonic()
                    client.sendto(STAMP.pack(100 * k + i, 0), ("127.0.0.1", p.udp_ports[0]))
                    data, peer = client.recvfrom(100)
                    rtts.append((time.monotonic() - t0) * 1000)
                    assert STAMP.unpack(data)[0] == 100 * k + i  # its own reply
                    assert peer == ("127.0.0.1", p.udp_ports[0])
            flow = p.stats()["flows"][0]
    finally:
        echo.close()
        for c in clients:
            c.close()
    assert min(rtts) >= 29.5 and statistics.median(rtts) <= 38, rtts
    assert flow["sessions"] == 2
    assert flow[FORWARD]["delay_ms_max"] < 5 and flow[REVERSE]["delay_ms_mean"] >= 29.5


@pytest.mark.timeout(60)
def test_udp_outage_drops_what_is_sent_during_it():
    """Datagrams the proxy reads inside the outage window are dropped, the others pass.
    The proxy judges by its read time, which a loaded machine delays, so each datagram's
    read time is bracketed (``send_confirmed``) and only fates the brackets decide are
    checked: read surely inside the window, dropped; surely outside, delivered."""
    sink = UdpSink()
    at_s, outage_s = 0.3, 0.5
    imp = Impairment(outage_s=outage_s, outage_at_s=at_s)
    try:
        with ProxyThread(udp=[(LOCAL, sink.address)], forward=imp, seed=1) as p:
            windows = send_confirmed(p, 1000, 0.005, until_s=1.2)
            sink.wait_quiet()
            stats = p.stats()["flows"][0][FORWARD]
    finally:
        sink.close()
    got = {seq for seq, _ in sink.seqs_and_delays_ms()}
    before = inside = after = 0
    for i, (start, end) in enumerate(windows):
        if at_s <= start and end < at_s + outage_s:
            assert i not in got, (i, start, end)
            inside += 1
        elif end < at_s or start >= at_s + outage_s:
            assert i in got, (i, start, end)
            before, after = (before + 1, after) if end < at_s else (before, after + 1)
    assert stats["outage_lost"] == len(windows) - len(got)
    # sending went on until 0.4 s after the outage, a few ms a datagram (tens of ms on a
    # loaded machine): every part had decided fates, and only edge datagrams had none
    assert min(before, inside, after) >= 5, (before, inside, after)
    assert before + inside + after >= len(windows) - 4, (before, inside, after, len(windows))


# ---------------------------------------------------------------------- TCP, real sockets
class TcpPeer:
    """A TCP server for one connection: echoes or just records (arrival ns, bytes)."""

    def __init__(self, echo: bool):
        self.server = socket.create_server(LOCAL)
        self.address = self.server.getsockname()
        self.echo = echo
        self.chunks: list[tuple[int, bytes]] = []
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.server.settimeout(10)
        try:
            conn, _ = self.server.accept()
        except OSError:
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while True:
                try:
                    data = conn.recv(65536)
                except OSError:
                    break
                if not data:
                    break
                self.chunks.append((time.monotonic_ns(), data))
                if self.echo:
                    conn.sendall(data)
            self.closed.set()

    def data(self) -> bytes:
        return b"".join(d for _, d in self.chunks)

    def close(self) -> None:
        self.server.close()
        self.thread.join(5)


@pytest.mark.timeout(60)
def test_tcp_keeps_the_byte_order_both_ways():
    rng = random.Random(4)
    payload = rng.randbytes(2_000_000)
    echo = TcpPeer(echo=True)
    imp = Impairment(delay_ms=5, jitter_ms=5, loss=0.1, rto_ms=10, reorder=0.1, reorder_ms=5,
                     duplicate=0.1)
    back = bytearray()
    try:
        with ProxyThread(tcp=[(LOCAL, echo.address)], forward=imp, seed=9) as p:
            conn = socket.create_connection(("127.0.0.1", p.tcp_ports[0]), timeout=10)

            def read_back() -> None:
                while len(back) < len(payload):
                    data = conn.recv(65536)
                    if not data:
                        return
                    back.extend(data)

            reader = threading.Thread(target=read_back, daemon=True)
            reader.start()
            i = 0
            while i < len(payload):
                k = rng.randint(1, 40_000)
                conn.sendall(payload[i:i + k])
                i += k
            reader.join(30)
            conn.shutdown(socket.SHUT_WR)
            assert echo.closed.wait(10), "EOF did not reach the server"
            conn.close()
            stats = p.stats()["flows"][0]
    finally:
        echo.close()
    assert bytes(back) == payload
    for direction in (FORWARD, REVERSE):
        s = stats[direction]
        assert s["bytes_in"] == s["bytes_out"] == len(payload)
        assert s["lost"] > 0 and s["reordered"] > 0  # the knobs did act
        assert s["packets_in"] == s["packets_out"]


@pytest.mark.timeout(60)
def test_tcp_loss_is_retransmission_latency_with_head_of_line_blocking():
    """30 ms delay, 30 % of chunks 50 ms late: each message takes at least 30 ms, a "lost"
    one about 80 ms, and the ones behind it wait for it (never overtake it)."""
    imp = Impairment(delay_ms=30, loss=0.3, rto_ms=50)
    sink = TcpPeer(echo=False)
    n, gap = 60, 0.02
    try:
        with ProxyThread(tcp=[(LOCAL, sink.address)], forward=imp, seed=6) as p:
            conn = socket.create_connection(("127.0.0.1", p.tcp_ports[0]), timeout=10)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for i in range(n):
                conn.sendall(STAMP.pack(i, time.monotonic_ns()))
                time.sleep(gap)
            conn.close()
            assert sink.closed.wait(10)
            stats = p.stats()["flows"][0][FORWARD]
    finally:
        sink.close()
    arrivals = []
    for arrival, data in sink.chunks:
        for k in range(0, len(data), STAMP.size):
            arrivals.append((*STAMP.unpack(data[k:k + STAMP.size]), arrival))
    assert [seq for seq, _, _ in arrivals] == list(range(n))
    latency = [(a - s) / 1e6 for _, s, a in arrivals]
    assert min(latency) >= 29.5
    late = sum(1 for x in latency if x >= 75)
    assert late >= stats["lost"] > 0  # the retransmitted ones, and some held up behind them
    # the proxy's decisions, replayed: due_i = max(sent_i + 30 + 50 * lost_i, due_{i-1})
    shaper = Shaper(imp, random.Random("6/tcp0/0/forward"), -1e9, DirectionStats())
    sent = [s / 1e9 for _, s, _ in arrivals]
    model = [(shaper.tcp(t) - t) * 1000 for t in sent]
    assert stats["lost"] == shaper.stats.lost
    excess = [x - m for m, x in zip(model, latency, strict=True)]
    assert min(excess) > -1.0  # never earlier than the model says
    # later only by the event loop's scheduling (50 ms of slack for a loaded machine)
    assert statistics.median(excess) < 5 and max(excess) < 50, excess


@pytest.mark.timeout(60)
def test_tcp_outage_holds_the_bytes_and_keeps_the_connection():
    sink = TcpPeer(echo=False)
    imp = Impairment(delay_ms=5, outage_s=0.3, outage_at_s=0.3)
    try:
        with ProxyThread(tcp=[(LOCAL, sink.address)], forward=imp, seed=1) as p:
            origin = p.proxy.origin
            conn = socket.create_connection(("127.0.0.1", p.tcp_ports[0]), timeout=10)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for i in range(90):
                conn.sendall(STAMP.pack(i, time.monotonic_ns()))
                time.sleep(0.01)
            conn.close()
            assert sink.closed.wait(10)
    finally:
        sink.close()
    rows = []
    for arrival, data in sink.chunks:
        for k in range(0, len(data), STAMP.size):
            seq, sent = STAMP.unpack(data[k:k + STAMP.size])
            rows.append((seq, sent / 1e9 - origin, arrival / 1e9 - origin))
    assert [r[0] for r in rows] == list(range(90))  # nothing lost, order kept
    for _, sent, arrived in rows:
        if 0.3 <= sent < 0.6:
            assert arrived >= 0.6 + 0.005 - 0.001, (sent, arrived)


# ---------------------------------------------------------------------- shutdown
def _bindable(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


@pytest.mark.timeout(60)
def test_clean_shutdown_with_traffic_in_flight():
    sink = UdpSink()
    peer = TcpPeer(echo=False)
    before = set(threading.enumerate())
    proxy = ProxyThread(udp=[(LOCAL, sink.address)], tcp=[(LOCAL, peer.address)],
                        forward=Impairment(delay_ms=500), seed=1).start()
    try:
        udp_port, tcp_port = proxy.udp_ports[0], proxy.tcp_ports[0]
        conn = socket.create_connection(("127.0.0.1", tcp_port), timeout=5)
        conn.sendall(b"x" * 1000)  # due in 500 ms
        send_stamped(("127.0.0.1", udp_port), 20, 0.0)
        time.sleep(0.1)
        t0 = time.monotonic()
        proxy.stop()
        took = time.monotonic() - t0
        conn.settimeout(3)
        try:
            closed = conn.recv(10) == b""
        except ConnectionResetError:
            closed = True
        conn.close()
        time.sleep(0.7)  # past the 500 ms: nothing pending may still go out
    finally:
        proxy.stop()
        sink.close()
        peer.close()
    assert took < 3.0
    assert closed, "the client's connection was not closed"
    assert sink.got == [] and peer.data() == b""
    assert _bindable(socket.SOCK_DGRAM, udp_port) and _bindable(socket.SOCK_STREAM, tcp_port)
    assert not [t for t in set(threading.enumerate()) - before if t.is_alive()]


@pytest.mark.timeout(30)
def test_tcp_target_down_closes_the_client():
    dead = free_port()
    with ProxyThread(tcp=[(LOCAL, ("127.0.0.1", dead))]) as p:
        conn = socket.create_connection(("127.0.0.1", p.tcp_ports[0]), timeout=5)
        conn.settimeout(5)
        try:
            assert conn.recv(10) == b""
        except ConnectionResetError:
            pass
        conn.close()
        time.sleep(0.1)
        assert p.stats()["flows"][0]["connect_failures"] == 1


def test_binding_a_busy_port_raises():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(LOCAL)
        with pytest.raises(OSError):
            ProxyThread(udp=[(busy.getsockname(), ("127.0.0.1", 9))]).start()


# ---------------------------------------------------------------------- command line
def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")


def test_cli_help_and_bad_arguments():
    run = [sys.executable, "-m", "garbi_hil.rig.netem"]
    helped = subprocess.run([*run, "--help"], env=_env(), capture_output=True, text=True,
                            timeout=30)
    assert helped.returncode == 0
    for flag in ("--udp", "--tcp", "--delay-ms", "--jitter-ms", "--distribution", "--loss",
                 "--duplicate", "--reorder", "--reorder-ms", "--rto-ms", "--outage-s",
                 "--outage-at-s", "--outage-every-s", "--forward", "--reverse", "--seed",
                 "--duration", "--stats-json", "Exit codes", "On TCP"):
        assert flag in helped.stdout, flag
    for bad in (["--udp", "1:2", "--loss", "2"], [], ["--udp", "1:2", "--forward", "x=1"],
                ["--udp", "nonsense"]):
        done = subprocess.run([*run, *bad], env=_env(), capture_output=True, text=True,
                              timeout=30)
        assert done.returncode == 2, (bad, done.stderr)
        assert done.stderr.startswith("garbi-netem: error:")
        assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_cli_forwards_prints_and_writes_stats(tmp_path):
    sink = UdpSink()
    port = free_port(socket.SOCK_DGRAM)
    stats_file = tmp_path / "stats.json"
    listening = threading.Event()
    lines = []

    def on_line(line: str) -> None:
        lines.append(line)
        if "listening on" in line:
            listening.set()

    try:
        with Children() as children:
            proxy = children.named("netem", [
                "-m", "garbi_hil.rig.netem", "--udp", f"{port}:{sink.address[1]}",
                "--delay-ms", "20", "--reverse", "delay-ms=0", "--seed", "4",
                "--stats-json", str(stats_file)], tmp_path / "netem.log", on_line)
            assert listening.wait(20), proxy.tail()
            send_stamped(("127.0.0.1", port), 10, 0.01)
            sink.wait_quiet()
            proxy.proc.send_signal(signal.SIGINT)
            assert proxy.wait(10) == 0
    finally:
        sink.close()
    assert len(sink.got) == 10
    assert all(d >= 19.5 for _, d in sink.seqs_and_delays_ms())
    line = next(x for x in lines if "listening on" in x)
    assert f"udp 127.0.0.1:{port} -> 127.0.0.1:{sink.address[1]}" in line
    assert "forward delay 20±0 ms; reverse perfect" in line
    stats = json.loads(stats_file.read_text())
    assert stats["seed"] == 4 and stats["flows"][0][FORWARD]["packets_out"] == 10


# ---------------------------------------------------------------------- a dive through it
NO_SHM = "transport/shared_memory/enabled:false"
"""Without it Zenoh moves the camera frames through shared memory on one host, and only
their descriptors would cross the proxy (see tests/rig/test_netns.py)."""


@pytest.mark.timeout(90)
def test_realtime_dive_through_a_50ms_5pct_loss_link(tmp_path):
    """Emulator and agent in real time, MAVLink and Zenoh through the proxy at 50 ± 20 ms
    each way and 5 % loss: the dive completes, nothing is lost to the link, and the
    proxy carried the camera frames (not shared memory)."""
    agent_udp = free_port(socket.SOCK_DGRAM)
    emulator_tcp = free_port()
    resets = tmp_path / "resets.json"
    resets.write_text(json.dumps([{"target": {"bearing_deg": 0, "distance_m": 1.6}},
                                  {"target": {"bearing_deg": 8, "distance_m": 1.8}}]))
    log = tmp_path / "dive.mcap"
    imp = Impairment(delay_ms=50, jitter_ms=20, loss=0.05)
    started = time.monotonic()
    with ProxyThread(udp=[(LOCAL, ("127.0.0.1", agent_udp))],
                     tcp=[(LOCAL, ("127.0.0.1", emulator_tcp))], forward=imp, seed=1) as p:
        with Children() as children:
            emulator = children.named("emulator", [
                "-m", "firmware_emulator", "--seed", "2",
                "--mavlink", f"udpout:127.0.0.1:{p.udp_ports[0]}",
                "-l", f"tcp/127.0.0.1:{emulator_tcp}", "--zenoh-cfg", NO_SHM],
                tmp_path / "emulator.log")
            agent = children.named("agent", [
                "-m", "garbi_hil.agent.cli", "--link", f"udp:127.0.0.1:{agent_udp}",
                "--zenoh", f"tcp/127.0.0.1:{p.tcp_ports[0]}", "--clock", "realtime",
                "--resets", str(resets), "--seed", "2", "--log", str(log)],
                tmp_path / "agent.log")
            code = wait_for_exit(agent, time.monotonic() + 60, also=[emulator])
            assert code == 0, f"{agent.tail()} / {emulator.tail()}"
        stats = p.stats()["flows"]
    assert time.monotonic() - started < 60
    dive = read_dive_log(log)
    episodes = dive.data(topics.EPISODE)
    assert [e["event"] for e in episodes if e["event"] != "start"] == ["end", "end"]
    events = [e["event"] for e in dive.data(topics.LINK)]
    assert "vehicle_lost" not in events
    udp, tcp = stats
    for direction in (FORWARD, REVERSE):
        # really delayed (the upper bound leaves room for a loaded machine's scheduling)
        assert 45 <= udp[direction]["delay_ms_mean"] <= 75, udp[direction]
        assert udp[direction]["packets_in"] > 20
    assert udp[FORWARD]["lost"] + udp[REVERSE]["lost"] >= 1
    frame_bytes = sum(len(f.data) for f in dive.data(topics.CAMERA_IMAGE))
    assert tcp[REVERSE]["bytes_out"] >= frame_bytes > 10_000
