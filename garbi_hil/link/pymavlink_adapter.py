"""Every use of pymavlink internals, in one place.

pymavlink's public API does not let a vehicle parse one UDP datagram at a time, verify
signatures before recording time stamps, know which peers a UDP server is talking to, or
notice that ``mavtcpin`` closed a client's socket itself. These helpers reach into the
``MAVLink`` parser and ``mavutil`` connection objects; they are written and tested against
the versions in :data:`SUPPORTED` (``pyproject.toml`` pins the same range, and
``tests/emulator/test_emulator_adapter.py`` checks both the installed version and that every
internal used here exists on it). :func:`check_version` says so at start-up.

Internals used (see :data:`INTERNALS`): the parser's ``buf``, ``buf_index``,
``expected_length`` and ``have_prefix_error``; ``signing.*`` and an instance-level
``check_signature``; ``mavudp.port``, ``mavudp.destination_addr``; ``mavtcp.port``;
``mavtcpin.listen``, ``mavtcpin.port`` and ``mavtcpin.fd`` (the socket ``select`` watches);
the packer's ``seq`` (:func:`pack_as`), the dialect's ``x25crc`` and its messages' field
tables (``fieldenums_by_name``, ``fielddisplays_by_name``, ``ordered_fieldnames``,
``array_lengths``, ``crc_extra``: :mod:`garbi_hil.link.mavlink_json`).
"""

from __future__ import annotations

import os
import socket

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: see docs/interfaces.md

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from garbi_hil.link import signing  # noqa: E402

SUPPORTED = ((2, 4, 50), (2, 5, 0))
"""pymavlink versions this adapter is tested with: at least the first, below the second."""

INTERNALS = {
    "parser": ("MAVLink", ("buf", "buf_index", "expected_length", "have_prefix_error",
                           "signing", "check_signature", "parse_buffer", "buf_len", "seq",
                           "srcSystem", "srcComponent")),
    "signing": ("MAVLinkSigning", ("secret_key", "link_id", "sign_outgoing", "timestamp",
                                   "allow_unsigned_callback")),
    "udpin:": ("mavudp", ("port",)),
    "udpout:": ("mavudp", ("port", "destination_addr")),
    "tcp:": ("mavtcp", ("port",)),
    "tcpin:": ("mavtcpin", ("listen", "port", "fd")),
}
"""What this module touches: for each object, its pymavlink class and the attributes used
(the adapter test checks each exists on the installed version)."""


def pymavlink_version() -> tuple[int, ...]:
    from importlib.metadata import version
    parts = []
    for piece in version("pymavlink").split(".")[:3]:
        digits = "".join(c for c in piece if c.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def check_version() -> str | None:
    """None when the installed pymavlink is in :data:`SUPPORTED`, else a warning."""
    have = pymavlink_version()
    lo, hi = SUPPORTED
    if lo <= have < hi:
        return None
    return (f"pymavlink {'.'.join(map(str, have))} is outside the tested range "
            f"[{'.'.join(map(str, lo))}, {'.'.join(map(str, hi))})")


# ----------------------------------------------------------------------------- parser
def new_parser(file, sysid: int, compid: int):
    """A MAVLink 2 ``ardupilotmega`` parser/packer writing to ``file`` (anything with a
    ``write(bytes)``), with robust parsing: bad bytes become BAD_DATA, never an exception."""
    mav = mavlink2.MAVLink(file, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


def reset_parser(mav) -> None:
    """Forget any partial packet, so the next bytes parse from a clean state (each UDP
    datagram stands alone: a truncated packet cannot eat the next datagram)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def pack_as(msg, sysid: int, compid: int, seq: int) -> bytes:
    """``msg`` packed as one unsigned MAVLink 2 frame from (``sysid``, ``compid``) with
    sequence number ``seq``: a message rebuilt from another form (JSON) enters a link's
    parser as the bytes it would have come as. Raises struct.error for a field that does not
    fit its wire type."""
    packer = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    packer.seq = seq & 0xFF
    return bytes(msg.pack(packer))


def x25crc(data: bytes):
    """pymavlink's CRC-16/MCRF4XX accumulator (``.accumulate(bytes)``, ``.crc``)."""
    return mavlink2.x25crc(data)


# ----------------------------------------------------------------------------- signing
def install_signing(mav, verifier: signing.Verifier, link_id: int,
                    sign_outgoing: bool = True) -> None:
    """Sign outgoing messages with ``verifier``'s key and check incoming ones with
    ``verifier`` (signature first, vehicle-wide replay state) instead of pymavlink's own
    check. Without an ``allow_unsigned_callback`` every unsigned packet is refused."""
    s = mav.signing
    s.secret_key = verifier.key
    s.link_id = link_id & 0xFF
    s.sign_outgoing = sign_outgoing
    s.timestamp = signing.timestamp_now()
    s.allow_unsigned_callback = None

    def check_signature(msgbuf, src_system, src_component) -> bool:
        return verifier.check(msgbuf, src_system, src_component) == signing.OK

    mav.check_signature = check_signature  # an instance attribute wins over the method


def before_send(mav, verifier: signing.Verifier | None) -> None:
    """Keep the outgoing signing time stamp on the wall clock (pymavlink only counts up)."""
    if verifier is not None:
        mav.signing.timestamp = verifier.outgoing_timestamp(mav.signing.timestamp)


def is_signed_failure(raw: bytes) -> bool:
    """A BAD_DATA 'Invalid signature' packet that carried a signature (so the verifier
    counted it) rather than an unsigned one."""
    return len(raw) > 2 and raw[0] == 0xFD and bool(raw[2] & 0x01)


# ----------------------------------------------------------------------------- sockets
def open_connection(url: str, sysid: int, compid: int):
    """``mavutil.mavlink_connection`` for one URL (``retries=1``: a vehicle does not wait
    for a ``tcp:`` peer at start-up). Raises OSError or ValueError."""
    return mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                      retries=1)


def udp_socket(conn) -> socket.socket:
    """The datagram socket of a ``mavudp`` connection (udpin:, udp:, udpout:, udpbcast:)."""
    return conn.port


def udp_destination(conn) -> tuple[str, int] | None:
    """Where a ``udpout:`` or ``udpbcast:`` connection sends (None for a server)."""
    return getattr(conn, "destination_addr", None)


def stream_socket(conn) -> socket.socket | None:
    """The connected socket of a ``tcp:`` link, or of the current ``tcpin:`` client (None
    while a ``tcpin:`` link waits for one)."""
    return getattr(conn, "port", None)


def listen_socket(conn) -> socket.socket | None:
    """The listening socket of a ``tcpin:`` connection (None for other kinds)."""
    return getattr(conn, "listen", None)


def tcp_client_gone(conn) -> bool:
    """``mavtcpin`` closes a departed client's socket itself and sets ``port`` to None
    (in ``recv`` on a socket error, in ``write`` on EPIPE)."""
    return getattr(conn, "port", None) is None


def tcpin_accept(conn) -> tuple[str, int] | None:
    """Take a waiting client of a ``tcpin:`` link as its current client; returns its address,
    or None when none is waiting. Only call it while :func:`tcp_client_gone`."""
    try:
        sock, addr = conn.listen.accept()
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        return None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setblocking(False)
    conn.port = sock
    conn.fd = sock.fileno()
    return addr


def tcpin_drop_client(conn) -> None:
    """Close the current client of a ``tcpin:`` link (if pymavlink has not already) and go
    back to listening. Safe to call when there is no client."""
    sock = getattr(conn, "port", None)
    conn.port = None
    if sock is not None:
        try:
            sock.close()
        except OSError:
            pass
    listen = getattr(conn, "listen", None)
    if listen is not None and listen.fileno() >= 0:
        conn.fd = listen.fileno()
