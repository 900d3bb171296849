"""The camera over RTSP, as BlueOS's mavlink-camera-manager serves it (``rtsp://HOST:8554/NAME``).

A small RTSP 1.0 server (RFC 2326) for one live H.264 stream, enough for FFmpeg, VLC,
GStreamer and QGroundControl:

* ``OPTIONS``; ``DESCRIBE`` answers the stream's SDP (``firmware_emulator.video.sdp_text``,
  with ``a=control``) and a ``Content-Base``; ``SETUP`` of the track (or of the aggregate
  URL) over TCP, interleaved in the RTSP connection (``RTP/AVP/TCP;interleaved=0-1``), or
  over UDP to the client's ``client_port`` (always at the address the request came from:
  a ``destination`` is ignored, so the server cannot be aimed at a third host); ``PLAY``,
  ``PAUSE``, ``TEARDOWN``, and ``GET_PARAMETER`` (or ``OPTIONS``) as keepalive.
* Each access unit is cut into RTP packets once (RFC 6184: single NAL units, FU-A for the
  large ones; payload type 96, 90 kHz clock from the capture time) and handed to every
  playing client. A client starts at the next key frame (SPS/PPS ride in every key frame).

It runs in a thread of its own with non-blocking sockets, so no client can hold the
emulator's loop: the loop only appends each frame's packets to a bounded queue and wakes the
thread. Every connection is bounded (:class:`RtspLimits`): the number of connections, the
size of a request, the time a request may take to arrive, the idle time without a request,
and the bytes queued for a client. A frame that does not fit a slow client's queue is
dropped for that client, which then waits for the next key frame; a client that takes
nothing for ``stall_timeout_s`` is disconnected. A bad request gets a one-line RTSP error
and the connection is closed. All of it is counted (:meth:`RtspServer.stats`) and each kind
told once on stderr.
"""

from __future__ import annotations

import random
import secrets
import selectors
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

from firmware_emulator.rtsp_messages import (
    METHODS,
    REASONS,
    TRACK,
    BadRequest,
    Request,
    RtpPacketizer,
    choose_transport,
    parse_head,
    url_path,
)

SERVER = "garbi-emulator"
SEND_BUFFER = 65536
"""The kernel's send buffer per connection (instead of its autotuned megabytes)."""
REPLY_ROOM = 65536
"""Bytes of replies a client's queue may hold beyond ``max_buffer_bytes``."""
FRAME_QUEUE = 64
"""Frames the loop may hand over before the server thread takes them (then they drop)."""


@dataclass(frozen=True)
class RtspLimits:
    max_clients: int = 8
    """Connections served at once; one more is answered 503 and closed."""
    max_request_bytes: int = 8192
    """Request line and headers."""
    max_body_bytes: int = 4096
    request_timeout_s: float = 5.0
    """A request begun must be complete within this (a slow sender is closed)."""
    idle_timeout_s: float = 15.0
    """A connection without a session is closed after this long without a request."""
    session_timeout_s: int = 60
    """Announced in ``Session: ...;timeout=``; a session that sends no request, keepalive
    or RTCP report for this long is closed."""
    max_buffer_bytes: int = 1_000_000
    """Bytes queued for one TCP client, beyond the kernel's :data:`SEND_BUFFER`."""
    stall_timeout_s: float = 5.0
    """A client that takes no byte for this long while data waits is disconnected."""


# ------------------------------------------------------------------ connections
class _Connection:
    def __init__(self, sock: socket.socket, peer: tuple, now: float):
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.opened = self.last_heard = self.last_progress = now
        self.partial_since: float | None = None
        self.session: str | None = None
        self.transport: str | None = None
        self.channel = 0
        self.udp_dest: tuple[str, int] | None = None
        self.rtcp_from: tuple[str, int] | None = None
        self.playing = False
        self.need_key = True
        self.closing = False
        """An error is on its way out: nothing more is read or sent but it."""
        self.dropped = False
        self.frames_sent = 0
        self.frames_dropped = 0


class RtspServer:
    """Serves one H.264 stream at ``rtsp://host:port/name``; :meth:`send` is called by the
    emulator's loop with each access unit, everything else happens on the server's thread.
    ValueError (one line) when the address cannot be listened on."""

    def __init__(self, host: str, port: int, name: str, sdp: str,
                 limits: RtspLimits | None = None, seed: int = 0):
        self.limits = limits or RtspLimits()
        self.name = name
        self.sdp = sdp.encode()
        self._rtp = RtpPacketizer(random.Random(seed ^ 0x5EED))
        self._frames: deque = deque()
        self._conns: dict[socket.socket, _Connection] = {}
        self._udp_peers: dict[tuple[str, int], _Connection] = {}
        self.playing = 0
        """Clients playing now (read by the loop: no client, no packetizing)."""
        self._told: set[str] = set()
        self.counts = {"connections": 0, "refused_busy": 0, "bad_requests": 0,
                       "timeouts": 0, "stalled": 0, "closed_by_peer": 0, "sessions": 0,
                       "plays": 0, "teardowns": 0, "keepalives": 0, "rtcp_in": 0,
                       "frames_in": 0, "frames_overflowed": 0, "frames_sent": 0,
                       "frames_dropped_slow_client": 0, "udp_send_errors": 0,
                       "internal_errors": 0}
        self.finished: deque = deque(maxlen=32)
        """The last sessions that ended: peer, transport, frames sent and dropped, why."""
        self._stop = threading.Event()
        self._sel = selectors.DefaultSelector()
        self._sockets: list[socket.socket] = []
        try:
            family = socket.AF_INET6 if ":" in host else socket.AF_INET
            self._listener = socket.create_server((host, port), family=family, backlog=16)
            self._sockets.append(self._listener)
            self.port = self._listener.getsockname()[1]
            self._udp = []
            for _ in range(2):  # RTP and RTCP, for UDP sessions
                s = socket.socket(family, socket.SOCK_DGRAM)
                self._sockets.append(s)
                s.bind((host, 0))
                s.setblocking(False)
                self._udp.append(s)
        except OSError as exc:
            self._close_sockets()
            raise ValueError(f"cannot serve RTSP on {host}:{port}: {exc.strerror}") from None
        self.host = host
        self.url = f"rtsp://{host if family == socket.AF_INET else f'[{host}]'}:{self.port}/{name}"
        self.server_ports = tuple(s.getsockname()[1] for s in self._udp)
        self._listener.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        self._sockets += [self._wake_r, self._wake_w]
        for s in (self._wake_r, self._wake_w):
            s.setblocking(False)
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        for s in self._udp:
            self._sel.register(s, selectors.EVENT_READ, "udp")
        self._thread = threading.Thread(target=self._serve, name="rtsp-server", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- the loop's side
    def send(self, nals: list[bytes], key: bool, capture_ns: int) -> None:
        """One access unit's NAL units, from the emulator's loop: never blocks."""
        if not self.playing:
            return
        self.counts["frames_in"] += 1
        if len(self._frames) >= FRAME_QUEUE:
            self.counts["frames_overflowed"] += 1  # the server thread is starved
            return
        self._frames.append((self._rtp.packets(nals, capture_ns), key))
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass  # the thread is awake anyway

    def stats(self) -> dict:
        live = [self._session_record(c, "open") for c in list(self._conns.values())
                if c.session]
        return {"url": self.url, **self.counts, "clients": len(self._conns),
                "sessions_ended": list(self.finished), "sessions_open": live}

    def close(self) -> None:
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        for conn in list(self._conns.values()):
            self._drop(conn, "server closed", count=None)
        self._close_sockets()

    def _close_sockets(self) -> None:
        for s in self._sockets:
            try:
                s.close()
            except OSError:
                pass
        try:
            self._sel.close()
        except (OSError, ValueError):
            pass

    # ---------------------------------------------------------------- the server's thread
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                events = self._sel.select(timeout=0.2)
            except (OSError, ValueError):
                return  # closed under us
            now = time.monotonic()
            for key, mask in events:
                try:
                    self._event(key, mask, now)
                except Exception as exc:  # noqa: BLE001 - our bug: count, drop that client
                    self._tell("internal", f"internal error: {type(exc).__name__}: {exc}")
                    self.counts["internal_errors"] += 1
                    if isinstance(key.data, _Connection):
                        self._drop(key.data, "internal error", count=None)
            try:
                self._distribute(now)
                self._expire(now)
            except Exception as exc:  # noqa: BLE001
                self._tell("internal", f"internal error: {type(exc).__name__}: {exc}")
                self.counts["internal_errors"] += 1

    def _event(self, key, mask, now: float) -> None:
        what = key.data
        if what == "listen":
            self._accept(now)
        elif what == "wake":
            try:
                while self._wake_r.recv(4096):
                    pass
            except OSError:
                pass
        elif what == "udp":
            self._drain_udp(key.fileobj)
        else:
            if mask & selectors.EVENT_WRITE:
                self._flush(what, now)
            if mask & selectors.EVENT_READ and not what.dropped:
                self._readable(what, now)

    def _accept(self, now: float) -> None:
        for _ in range(16):
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._tell("accept", f"cannot accept a connection: {exc.strerror}")
                return
            sock.setblocking(False)
            # a bounded kernel queue too, so that a client that stops reading shows at once
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
            if len(self._conns) >= self.limits.max_clients:
                self.counts["refused_busy"] += 1
                self._tell("busy", f"refused a connection from {peer[0]}: "
                                   f"{self.limits.max_clients} clients already")
                try:
                    sock.send(b"RTSP/1.0 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n")
                except OSError:
                    pass
                sock.close()
                continue
            conn = _Connection(sock, peer, now)
            self._conns[sock] = conn
            self.counts["connections"] += 1
            self._sel.register(sock, selectors.EVENT_READ, conn)

    def _drain_udp(self, sock: socket.socket) -> None:
        for _ in range(64):  # RTCP reports and FFmpeg's NAT punch packets
            try:
                _, addr = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # an ICMP error from an earlier send
            conn = self._udp_peers.get(addr[:2])
            if conn is not None:
                conn.last_heard = time.monotonic()
                self.counts["rtcp_in"] += 1

    def _readable(self, conn: _Connection, now: float) -> None:
        try:
            data = conn.sock.recv(16384)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(conn, "closed by the client", count="closed_by_peer")
            return
        if conn.closing:
            return  # an error is on its way out: nothing more is read
        conn.inbuf += data
        self._parse(conn, now)

    def _parse(self, conn: _Connection, now: float) -> None:
        lim = self.limits
        buf = conn.inbuf
        while buf and not conn.closing:
            while buf[:2] == b"\r\n":  # stray line ends between requests
                del buf[:2]
            if not buf:
                break
            if buf[0] == 0x24:  # '$': interleaved data from the client (RTCP reports)
                if len(buf) < 4:
                    break
                n = int.from_bytes(buf[2:4], "big")
                if len(buf) < 4 + n:
                    break
                del buf[:4 + n]
                conn.last_heard = now
                self.counts["rtcp_in"] += 1
                continue
            end = buf.find(b"\r\n\r\n")
            sep = 4
            if end < 0:
                end, sep = buf.find(b"\n\n"), 2
            if end < 0 or end > lim.max_request_bytes:
                if end > lim.max_request_bytes or len(buf) > lim.max_request_bytes:
                    self._reject(conn, None, BadRequest(400, f"a request over "
                                                        f"{lim.max_request_bytes} bytes"))
                break
            try:
                request = parse_head(bytes(buf[:end]))
                length_text = request.headers.get("content-length", "0")
                if not length_text.isdigit():
                    raise BadRequest(400, "a bad Content-Length")
                length = int(length_text)
                if length > lim.max_body_bytes:
                    raise BadRequest(413, f"a body of {length} bytes")
            except BadRequest as exc:
                self._reject(conn, None, exc)
                break
            if len(buf) < end + sep + length:
                break
            del buf[:end + sep + length]
            conn.last_heard = now
            conn.partial_since = None
            self._handle(conn, request, now)
        if buf and not conn.closing:
            if conn.partial_since is None:
                conn.partial_since = now
        else:
            conn.partial_since = None

    def _reject(self, conn: _Connection, cseq: str | None, exc: BadRequest) -> None:
        self.counts["bad_requests"] += 1
        self._tell(f"bad{exc.code}", f"refused a request from {conn.peer[0]}: {exc} "
                                      f"({exc.code} {REASONS[exc.code]}; connection closed)")
        self._reply(conn, cseq, exc.code)
        conn.closing = True
        conn.inbuf.clear()
        self._flush(conn, time.monotonic())

    # ---------------------------------------------------------------- methods
    def _handle(self, conn: _Connection, req: Request, now: float) -> None:
        method = req.method
        if method not in METHODS:
            self._reply(conn, req.cseq, 501 if method in (
                "ANNOUNCE", "RECORD", "REDIRECT", "SET_PARAMETER") else 405,
                [("Allow", ", ".join(METHODS))])
            return
        if method in ("OPTIONS", "GET_PARAMETER"):
            if conn.session:
                self.counts["keepalives"] += 1
            self._reply(conn, req.cseq, 200, [("Public", ", ".join(METHODS))]
                        if method == "OPTIONS" else self._session_header(conn))
            return
        path = url_path(req.url)
        if path not in (self.name, f"{self.name}/{TRACK}"):
            self._reply(conn, req.cseq, 404)
            return
        if method == "DESCRIBE":
            base = req.url.split("?", 1)[0].rstrip("/") + "/"
            if path != self.name:
                base = base[:-len(TRACK) - 1]
            self._reply(conn, req.cseq, 200, [("Content-Base", base),
                                              ("Content-Type", "application/sdp")], self.sdp)
            return
        session = req.headers.get("session", "").split(";", 1)[0].strip()
        if method == "SETUP":
            if session and session != conn.session:
                self._reply(conn, req.cseq, 454)
                return
            self._setup(conn, req)
            return
        if not conn.session or session != conn.session:
            self._reply(conn, req.cseq, 454)
            return
        if method == "PLAY":
            if not conn.playing:
                conn.playing, conn.need_key = True, True
                self.playing += 1
                self.counts["plays"] += 1
            self._reply(conn, req.cseq, 200, [*self._session_header(conn),
                                              ("Range", "npt=0.000-")])
        elif method == "PAUSE":
            self._stop_playing(conn)
            self._reply(conn, req.cseq, 200, self._session_header(conn))
        elif method == "TEARDOWN":
            self.counts["teardowns"] += 1
            self._end_session(conn, "teardown")
            self._reply(conn, req.cseq, 200)

    def _setup(self, conn: _Connection, req: Request) -> None:
        chosen = choose_transport(req.headers.get("transport", ""))
        if chosen is None:
            self._reply(conn, req.cseq, 461)
            return
        kind, pair = chosen
        if conn.session is None:
            conn.session = secrets.token_hex(8)
            self.counts["sessions"] += 1
        ssrc = f"{self._rtp.ssrc:08X}"
        if conn.udp_dest is not None:
            self._udp_peers.pop(conn.rtcp_from, None)
            conn.udp_dest = conn.rtcp_from = None
        conn.transport = kind
        if kind == "tcp":
            conn.channel = pair[0]
            transport = f"RTP/AVP/TCP;unicast;interleaved={pair[0]}-{pair[1]};ssrc={ssrc}"
        else:
            ip = conn.peer[0]
            conn.udp_dest, conn.rtcp_from = (ip, pair[0]), (ip, pair[1])
            self._udp_peers[conn.rtcp_from] = conn
            a, b = self.server_ports
            transport = (f"RTP/AVP;unicast;client_port={pair[0]}-{pair[1]};"
                         f"server_port={a}-{b};ssrc={ssrc}")
        self._reply(conn, req.cseq, 200, [*self._session_header(conn),
                                          ("Transport", transport)])

    def _session_header(self, conn: _Connection) -> list[tuple[str, str]]:
        if not conn.session:
            return []
        return [("Session", f"{conn.session};timeout={self.limits.session_timeout_s}")]

    def _reply(self, conn: _Connection, cseq: str | None, code: int,
               headers: list[tuple[str, str]] = (), body: bytes = b"") -> None:
        lines = [f"RTSP/1.0 {code} {REASONS[code]}"]
        if cseq is not None:
            lines.append(f"CSeq: {cseq}")
        lines.append(f"Server: {SERVER}")
        lines += [f"{k}: {v}" for k, v in headers]
        lines.append(f"Content-Length: {len(body)}")
        self._queue(conn, ("\r\n".join(lines) + "\r\n\r\n").encode() + body)

    # ---------------------------------------------------------------- sending
    def _queue(self, conn: _Connection, data: bytes) -> None:
        if len(conn.outbuf) + len(data) > self.limits.max_buffer_bytes + REPLY_ROOM:
            # only replies get here past the frame check: requests sent faster than their
            # replies are read (a flood that never reads)
            self._tell("unread", f"disconnected a client at {conn.peer[0]} that does not read "
                                 "its replies")
            self._drop(conn, "replies not read", count="stalled")
            return
        if not conn.outbuf:
            conn.last_progress = time.monotonic()
        conn.outbuf += data
        self._flush(conn, time.monotonic())

    def _flush(self, conn: _Connection, now: float) -> None:
        if conn.dropped:
            return
        while conn.outbuf:
            try:
                n = conn.sock.send(conn.outbuf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop(conn, "connection reset", count="closed_by_peer")
                return
            if n <= 0:
                break
            del conn.outbuf[:n]
            conn.last_progress = now
        if not conn.outbuf and conn.closing:
            self._drop(conn, "refused", count=None)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
        try:
            if self._sel.get_key(conn.sock).events != events:
                self._sel.modify(conn.sock, events, conn)
        except (KeyError, ValueError):
            pass

    def _distribute(self, now: float) -> None:
        while self._frames:
            packets, key = self._frames.popleft()
            framed = None
            for conn in list(self._conns.values()):
                if not conn.playing or conn.closing:
                    continue
                if conn.need_key and not key:
                    continue
                if conn.transport == "udp":
                    self._send_udp(conn, packets, key)
                    continue
                if framed is None or framed[0] != conn.channel:
                    framed = (conn.channel, b"".join(
                        b"$" + bytes([conn.channel]) + len(p).to_bytes(2, "big") + p
                        for p in packets))
                if len(conn.outbuf) + len(framed[1]) > self.limits.max_buffer_bytes:
                    self._slow(conn)
                    continue
                conn.need_key = False
                conn.frames_sent += 1
                self.counts["frames_sent"] += 1
                self._queue(conn, framed[1])

    def _send_udp(self, conn: _Connection, packets: list[bytes], key: bool) -> None:
        sock = self._udp[0]
        for p in packets:
            try:
                sock.sendto(p, conn.udp_dest)
            except (BlockingIOError, InterruptedError):
                self._slow(conn)
                return
            except OSError:
                self.counts["udp_send_errors"] += 1  # e.g. an ICMP port unreachable
                conn.need_key = True
                return
        conn.need_key = False
        conn.frames_sent += 1
        self.counts["frames_sent"] += 1

    def _slow(self, conn: _Connection) -> None:
        """A frame that does not fit a client's queue: dropped for it, and it waits for
        the next key frame (a decoder cannot use the deltas that follow)."""
        conn.frames_dropped += 1
        conn.need_key = True
        self.counts["frames_dropped_slow_client"] += 1
        self._tell("slow", f"a client at {conn.peer[0]} does not keep up: frames dropped for "
                           "it until the next key frame")

    def _expire(self, now: float) -> None:
        lim = self.limits
        for conn in list(self._conns.values()):
            if conn.outbuf and now - conn.last_progress > lim.stall_timeout_s:
                self._tell("stalled", f"disconnected a client at {conn.peer[0]} that read "
                                      f"nothing for {lim.stall_timeout_s:g} s")
                self._drop(conn, "stalled", count="stalled")
            elif conn.partial_since is not None \
                    and now - conn.partial_since > lim.request_timeout_s:
                self._timeout(conn, "a request not completed within "
                                    f"{lim.request_timeout_s:g} s")
            elif conn.session is None and now - conn.last_heard > lim.idle_timeout_s:
                self._timeout(conn, f"no request for {lim.idle_timeout_s:g} s")
            elif conn.session is not None and now - conn.last_heard > lim.session_timeout_s:
                self._timeout(conn, f"session silent for {lim.session_timeout_s} s")

    def _timeout(self, conn: _Connection, why: str) -> None:
        self._tell(f"timeout:{why.split()[0]}", f"closed a connection from {conn.peer[0]}: "
                                                 f"{why}")
        self.counts["timeouts"] += 1
        if not conn.outbuf:
            self._reply(conn, None, 408)
        self._drop(conn, why, count=None)

    # ---------------------------------------------------------------- ending
    def _stop_playing(self, conn: _Connection) -> None:
        if conn.playing:
            conn.playing = False
            self.playing -= 1

    def _session_record(self, conn: _Connection, why: str) -> dict:
        return {"peer": conn.peer[0], "transport": conn.transport,
                "frames_sent": conn.frames_sent, "frames_dropped": conn.frames_dropped,
                "ended": why}

    def _end_session(self, conn: _Connection, why: str) -> None:
        self._stop_playing(conn)
        if conn.session is not None:
            self.finished.append(self._session_record(conn, why))
        if conn.rtcp_from is not None:
            self._udp_peers.pop(conn.rtcp_from, None)
        conn.session = conn.transport = conn.udp_dest = conn.rtcp_from = None

    def _drop(self, conn: _Connection, why: str, count: str | None) -> None:
        if conn.dropped:
            return
        conn.dropped = conn.closing = True
        conn.inbuf.clear()
        conn.outbuf.clear()
        if count is not None:
            self.counts[count] += 1
        self._end_session(conn, why)
        self._conns.pop(conn.sock, None)
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        try:
            conn.sock.close()
        except OSError:
            pass

    def _tell(self, kind: str, text: str) -> None:
        """One line on stderr per kind of trouble; the rest only counted."""
        if kind not in self._told:
            self._told.add(kind)
            sys.stderr.write(f"garbi-emulator: rtsp: {text} (counted, not told again)\n")
