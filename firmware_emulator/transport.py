"""MAVLink endpoints: one :class:`Link` per ``--mavlink`` URL, bytes in and bytes out.

Each URL is opened by ``pymavlink.mavutil`` (udpin:, udp:, udpout:, udpbcast:, tcpin:, tcp:),
but the link reads and writes the sockets itself (through
:mod:`garbi_hil.link.pymavlink_adapter`) and feeds its own MAVLink 2 parser of the
``ardupilotmega`` dialect with robust parsing, one UDP datagram at a time: a malformed or
truncated datagram is counted and dropped without touching the next one, and nothing a
peer sends can raise out of the parser.

* ``udpin:``/``udp:`` (server): replies and telemetry go to the peers heard from, but a
  sender becomes a peer only with a datagram that holds an accepted message (with signing:
  a correctly signed one), and a link keeps at most :data:`MAX_UDP_PEERS` (the least
  recently heard is forgotten first; one silent for :data:`UDP_PEER_TIMEOUT_S` too). Junk
  or unsigned datagrams from forged source addresses cannot make the vehicle send to them.
* ``udpout:``/``udpbcast:``: the vehicle sends to the given address (a broadcast link keeps
  broadcasting).
* ``tcpin:``: one client at a time. When it leaves (orderly close or reset) the link says
  so on stderr and listens again for the next one; a newcomer waits in the backlog. A client
  that has sent no accepted message (with signing: no correctly signed one) for
  :data:`TCP_IDLE_S` gives its place to a waiting newcomer, so a silent or unsigned peer
  cannot hold the only slot.
* ``tcp:``: a client link; when the server closes it, the link is dropped.

Signing: with a :class:`garbi_hil.link.signing.Verifier` every outgoing message is signed
(wall-clock time stamps) and every incoming one must carry a valid signature that is newer
than its stream's last one. The verifier's replay state is the vehicle's, shared by all
links, so a packet captured on one link is refused on every other.
"""

from __future__ import annotations

import errno
import select
import socket
import sys
from collections import OrderedDict
from dataclasses import dataclass

from garbi_hil.errors import GarbiError
from garbi_hil.link import pymavlink_adapter as adapter
from garbi_hil.link import signing

SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcpin:", "tcp:")
UDP_SERVERS = ("udpin:", "udp:")
MAX_UDP_PEERS = 8
UDP_PEER_TIMEOUT_S = 60.0
MAX_DATAGRAMS_PER_READ = 64
"""A burst is drained this many datagrams at a time, then the loop's other work runs."""
UDP_RECEIVE_BUFFER = 4 * 1024 * 1024
TCP_IDLE_S = 5.0
MAX_TX_BACKLOG = 256 * 1024
"""A TCP peer that lets this many unsent bytes pile up is too slow and is dropped."""


class LinkError(GarbiError):
    """A --mavlink endpoint could not be opened (bad URL, port in use, ...)."""


@dataclass
class LinkCounters:
    """What arrived on one link. Transport outcomes: every datagram (or TCP read) is
    ``malformed`` or yields packets, each counted once as ``messages``, ``unsigned``,
    ``bad_signature`` or ``replayed``. Dispatch outcomes: every message is counted once as
    ``handled``, ``ignored`` (not for this vehicle, or not from whom it must come),
    ``invalid`` (well-formed, invalid content) or ``internal`` (its handling hit an
    emulator bug, see :mod:`~firmware_emulator.health`)."""

    datagrams: int = 0
    messages: int = 0
    malformed: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    handled: int = 0
    ignored: int = 0
    invalid: int = 0
    internal: int = 0

    @property
    def rejected(self) -> int:
        """A peer's input refused (SYS_STATUS ``errors_comm``); ``internal`` is ours."""
        return (self.malformed + self.unsigned + self.bad_signature + self.replayed
                + self.invalid)


def parse_url(url: str) -> tuple[str, str, int]:
    """(scheme with its colon, host, port) of a ``--mavlink`` URL; raises LinkError."""
    scheme = next((s for s in SCHEMES if url.startswith(s)), None)
    if scheme is None:
        raise LinkError(f"unsupported MAVLink URL {url!r}; use one of "
                        f"{', '.join(s + 'HOST:PORT' for s in SCHEMES)}")
    host, sep, port = url[len(scheme):].rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise LinkError(f"bad MAVLink URL {url!r}: expected HOST:PORT")
    return scheme, host, int(port)


def _check_udp_port_free(host: str, port: int) -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as exc:
        raise LinkError(f"cannot bind UDP {host}:{port}: {exc.strerror}") from exc
    finally:
        probe.close()


class Link:
    """One MAVLink endpoint with its own parser, sequence numbers and counters."""

    def __init__(self, url: str, link_id: int, sysid: int, compid: int,
                 verifier: signing.Verifier | None = None, log=None):
        self.url, self.link_id = url, link_id
        self.scheme, host, port = parse_url(url)
        self.verifier = verifier
        self.counters = LinkCounters()
        self._log = log or (lambda text: sys.stderr.write(f"garbi-emulator: {text}\n"))
        self.server = self.scheme in UDP_SERVERS
        self.peers: OrderedDict[tuple, float] = OrderedDict()
        self._tx_backlog = b""
        self._client_heard_s = 0.0
        self.closed = False
        if self.server:
            _check_udp_port_free(host, port)
        try:
            self.conn = adapter.open_connection(url, sysid, compid)
        except (OSError, ValueError) as exc:
            reason = getattr(exc, "strerror", None) or str(exc)
            raise LinkError(f"cannot open MAVLink {url}: {reason}") from exc
        # our own parser and packer, writing through this link, whatever pymavlink's
        # global dialect state is
        self.mav = adapter.new_parser(self, sysid, compid)
        if verifier is not None:
            adapter.install_signing(self.mav, verifier, link_id)
        if self.scheme not in ("tcpin:", "tcp:"):
            try:  # room for bursts (the kernel caps it at net.core.rmem_max)
                adapter.udp_socket(self.conn).setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF,
                                                         UDP_RECEIVE_BUFFER)
            except OSError:
                pass

    # ------------------------------------------------------------------ reading
    def fileno(self) -> int | None:
        if self.closed:
            return None
        if self.scheme == "tcpin:":
            sock = adapter.stream_socket(self.conn) or adapter.listen_socket(self.conn)
        elif self.scheme == "tcp:":
            sock = adapter.stream_socket(self.conn)
        else:
            sock = adapter.udp_socket(self.conn)
        return sock.fileno() if sock is not None else None

    @property
    def bound_address(self) -> tuple[str, int] | None:
        conn = self.conn
        sock = adapter.listen_socket(conn) or adapter.stream_socket(conn)
        try:
            return sock.getsockname() if sock is not None else None
        except OSError:
            return None

    def read(self, now_s: float) -> list:
        """The accepted messages waiting on the link; everything bad is counted."""
        if self.closed:
            return []
        if self.scheme == "tcpin:":
            return self._read_tcpin(now_s)
        if self.scheme == "tcp:":
            return self._read_tcp()
        sock = adapter.udp_socket(self.conn)
        out = []
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED from an ICMP error after a udpout send
                break
            out.extend(self.ingest_datagram(data, addr, now_s))
        return out

    def ingest_datagram(self, data: bytes, addr=None, now_s: float = 0.0) -> list:
        """Parse one datagram on its own: a truncated packet cannot eat the next one."""
        self.counters.datagrams += 1
        adapter.reset_parser(self.mav)
        good, bad, packets = self._parse(data)
        if bad or packets == 0 or self.mav.buf_len() > 0:
            self.counters.malformed += 1  # one count per bad (or empty) datagram
        adapter.reset_parser(self.mav)
        if good and self.server and addr is not None:
            self._admit(addr, now_s)
        return good

    def ingest_stream(self, data: bytes) -> list:
        """Parse bytes of a TCP stream (a packet may span reads)."""
        self.counters.datagrams += 1
        good, bad, _ = self._parse(data)
        self.counters.malformed += bad
        return good

    def _admit(self, addr, now_s: float) -> None:
        peers = self.peers
        peers[addr] = now_s
        peers.move_to_end(addr)
        for old, heard in list(peers.items()):
            if len(peers) > MAX_UDP_PEERS or now_s - heard > UDP_PEER_TIMEOUT_S:
                del peers[old]

    def housekeeping(self, now_s: float) -> None:
        """Called every loop turn: forget silent UDP peers; let a waiting TCP client in
        when the present one has said nothing acceptable for :data:`TCP_IDLE_S`."""
        if self.closed:
            return
        for addr, heard in list(self.peers.items()):
            if now_s - heard > UDP_PEER_TIMEOUT_S:
                del self.peers[addr]
        if self.scheme != "tcpin:" or adapter.tcp_client_gone(self.conn) \
                or now_s - self._client_heard_s <= TCP_IDLE_S:
            return
        listen = adapter.listen_socket(self.conn)
        try:
            waiting, _, _ = select.select([listen], [], [], 0.0)
        except (OSError, ValueError):
            return
        if waiting:
            self._client_left(f"nothing accepted for {TCP_IDLE_S:g} s, a newcomer waits")

    def _read_tcpin(self, now_s: float) -> list:
        conn = self.conn
        if adapter.tcp_client_gone(conn):
            addr = adapter.tcpin_accept(conn)
            if addr is not None:
                adapter.reset_parser(self.mav)
                self._tx_backlog = b""
                self._client_heard_s = now_s
                self._log(f"MAVLink {self.url}: client {addr[0]}:{addr[1]} connected")
            return []
        try:
            data = adapter.stream_socket(conn).recv(4096)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            self._client_left(exc.strerror or "error")
            return []
        if not data:
            self._client_left("closed")
            return []
        good = self.ingest_stream(data)
        if good:
            self._client_heard_s = now_s
        return good

    def _client_left(self, how: str) -> None:
        adapter.tcpin_drop_client(self.conn)
        adapter.reset_parser(self.mav)
        self._tx_backlog = b""
        self._log(f"MAVLink {self.url}: client left ({how}); listening for the next one")

    def _read_tcp(self) -> list:
        try:
            data = adapter.stream_socket(self.conn).recv(4096)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError as exc:
            self._peer_gone(exc.strerror or "error")
            return []
        if not data:
            self._peer_gone("closed by the peer")
            return []
        return self.ingest_stream(data)

    def _peer_gone(self, how: str) -> None:
        self._log(f"MAVLink {self.url}: connection {how}; link dropped")
        self.close()

    def _parse(self, data: bytes) -> tuple[list, int, int]:
        """(accepted messages, malformed or unknown packets, all packets) in ``data``."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink choking on a peer's bytes: their input
            adapter.reset_parser(self.mav)
            return [], 1, 1
        good, bad = [], 0
        c = self.counters
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                if getattr(m, "reason", "") == "Invalid signature":
                    if not adapter.is_signed_failure(bytes(m.data)):
                        c.unsigned += 1  # signed failures are counted by the verifier
                else:
                    bad += 1
            elif kind.startswith("UNKNOWN"):
                bad += 1
            else:
                c.messages += 1
                good.append(m)
        if self.verifier is not None:
            counts = self.verifier.counts
            c.bad_signature, c.replayed = counts.bad_signature, counts.replayed
        return good, bad, len(msgs)

    # ------------------------------------------------------------------ writing
    def send(self, msg) -> None:
        """Pack (and sign) ``msg`` and send it to this link's peers. A field that does not
        fit its wire type raises (struct.error): that is the sender's bug, not the peer's."""
        if self.closed:
            return
        adapter.before_send(self.mav, self.verifier)
        self.mav.send(msg)

    def write(self, buf: bytes) -> None:
        """Called by the packer with one packed message."""
        if self.closed:
            return
        if self.server:
            sock = adapter.udp_socket(self.conn)
            for addr in self.peers:
                try:
                    sock.sendto(buf, addr)
                except OSError:
                    pass
        elif self.scheme in ("tcpin:", "tcp:"):
            self._write_stream(buf)
        else:
            try:
                sock = adapter.udp_socket(self.conn)
                sock.sendto(buf, adapter.udp_destination(self.conn))
            except OSError:
                pass

    def _write_stream(self, buf: bytes) -> None:
        sock = adapter.stream_socket(self.conn)
        if sock is None:
            return
        data = self._tx_backlog + buf
        try:
            sent = sock.send(data)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError as exc:
            if self.scheme == "tcpin:":
                self._client_left(exc.strerror or "error")
            elif exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK):
                self._peer_gone(exc.strerror or "error")
            return
        self._tx_backlog = data[sent:]
        if len(self._tx_backlog) > MAX_TX_BACKLOG:
            if self.scheme == "tcpin:":
                self._client_left("too slow")
            else:
                self._peer_gone("too slow")

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.conn.close()
            except OSError:
                pass
