"""RTSP 1.0 requests (RFC 2326) and RTP/H.264 packets (RFC 3550, 6184), as plain functions
and values with no sockets: what ``firmware_emulator.rtsp``'s server parses and sends, kept
apart so that each rule can be tested on bytes alone.

* ``parse_rtsp_option``: the ``--rtsp`` argument;
* ``parse_head``, ``url_path``, ``choose_transport``: a request's line, headers, URL and the
  transport a SETUP asks for; anything else is a :class:`BadRequest` with its status code;
* ``rtp_payloads`` and :class:`RtpPacketizer`: one access unit's NAL units as RTP packets
  (single NAL units, FU-A fragments for the large ones; payload type 96, 90 kHz clock).
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass

DEFAULT_HOST = "127.0.0.1"


DEFAULT_NAME = "video_stream_0"
"""BlueOS's mavlink-camera-manager names its first stream so."""


TRACK = "trackID=0"


PAYLOAD_TYPE = 96


MAX_RTP_PAYLOAD = 1400
"""Under a 1500-byte Ethernet MTU with IP, UDP and RTP headers."""


METHODS = ("OPTIONS", "DESCRIBE", "SETUP", "PLAY", "PAUSE", "TEARDOWN", "GET_PARAMETER")


_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
           408: "Request Timeout", 413: "Request Entity Too Large",
           454: "Session Not Found", 461: "Unsupported Transport",
           501: "Not Implemented", 503: "Service Unavailable",
           505: "RTSP Version Not Supported"}


def parse_rtsp_option(text: str) -> tuple[str, int, str]:
    """``--rtsp PORT`` or ``--rtsp rtsp://HOST:PORT[/NAME]`` -> (host, port, name); port 0
    means any free one. ValueError (one line) on anything else."""
    if text.isdigit():
        host, port_text, name = DEFAULT_HOST, text, DEFAULT_NAME
    else:
        scheme, sep, rest = text.partition("://")
        authority, _, path = rest.partition("/")
        host, colon, port_text = authority.rpartition(":")
        name = path.strip("/") or DEFAULT_NAME
        if scheme != "rtsp" or not sep or not colon or not host:
            raise ValueError(f"--rtsp takes PORT or rtsp://HOST:PORT/NAME, got {text!r}")
    if not _NAME.fullmatch(name):
        raise ValueError(f"--rtsp: the stream name must be one path segment of letters, "
                         f"digits, '_', '.' or '-', got {name!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--rtsp: bad port in {text!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--rtsp: port out of range in {text!r}")
    return host, port, name


def rtp_payloads(nals: list[bytes], limit: int = MAX_RTP_PAYLOAD) -> list[bytes]:
    """The RTP payloads of one access unit's NAL units (start codes removed): each whole
    when it fits, else cut into FU-A fragments (RFC 6184, 5.8)."""
    out = []
    for nal in nals:
        if len(nal) <= limit:
            out.append(nal)
            continue
        header, body = nal[0], nal[1:]
        indicator = bytes([(header & 0xE0) | 28])
        step = limit - 2
        for i in range(0, len(body), step):
            fu = header & 0x1F
            if i == 0:
                fu |= 0x80  # start
            if i + step >= len(body):
                fu |= 0x40  # end
            out.append(indicator + bytes([fu]) + body[i:i + step])
    return out


class RtpPacketizer:
    """Sequence numbers, time stamps and the SSRC of the one RTP stream every client gets
    (a client that loses packets to its own slowness sees the gap, as on a lossy link)."""

    def __init__(self, rng: random.Random):
        self.ssrc = rng.getrandbits(32)
        self.seq = rng.getrandbits(16)
        self._ts0 = rng.getrandbits(32)
        self._t0_ns: int | None = None

    def packets(self, nals: list[bytes], capture_ns: int) -> list[bytes]:
        if self._t0_ns is None:
            self._t0_ns = capture_ns
        ts = (self._ts0 + (capture_ns - self._t0_ns) * 9 // 100_000) & 0xFFFFFFFF
        payloads = rtp_payloads(nals)
        out = []
        for k, payload in enumerate(payloads):
            marker = 0x80 if k == len(payloads) - 1 else 0
            out.append(bytes([0x80, marker | PAYLOAD_TYPE]) + self.seq.to_bytes(2, "big")
                       + ts.to_bytes(4, "big") + self.ssrc.to_bytes(4, "big") + payload)
            self.seq = (self.seq + 1) & 0xFFFF
        return out


class BadRequest(Exception):
    def __init__(self, code: int, why: str):
        super().__init__(why)
        self.code = code


@dataclass
class Request:
    method: str
    url: str
    headers: dict[str, str]
    cseq: str


def parse_head(head: bytes) -> Request:
    """Request line and headers (without the blank line); BadRequest on anything that is
    not an RTSP 1.0 request."""
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        raise BadRequest(400, "not text") from None
    lines = text.split("\r\n") if "\r\n" in text else text.split("\n")
    parts = lines[0].split(" ")
    if len(parts) != 3 or not parts[0].isalpha() or not parts[0].isupper() \
            or not parts[2].startswith("RTSP/"):
        raise BadRequest(400, "not an RTSP request line")
    if parts[2] != "RTSP/1.0":
        raise BadRequest(505, f"version {parts[2][:16]!r}")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        name, colon, value = line.partition(":")
        if not colon or not name.strip() or " " in name.strip():
            raise BadRequest(400, "a header line without a name")
        headers[name.strip().lower()] = value.strip()
    cseq = headers.get("cseq", "")
    if not cseq.isdigit() or len(cseq) > 10:
        raise BadRequest(400, "no CSeq")
    return Request(parts[0], parts[1], headers, cseq)


def url_path(url: str) -> str | None:
    """The path of an absolute rtsp:// URL, without slashes at either end (the host is
    not checked: clients reach a vehicle by many names)."""
    scheme, sep, rest = url.partition("://")
    if scheme.lower() not in ("rtsp", "rtspu") or not sep:
        return None
    _, _, path = rest.partition("/")
    return path.split("?", 1)[0].strip("/")


def _port_pair(text: str) -> tuple[int, int]:
    a, _, b = text.partition("-")
    first = int(a)
    second = int(b) if b else first + 1
    return first, second


def choose_transport(header: str) -> tuple[str, tuple[int, int]] | None:
    """The first transport in a SETUP's ``Transport`` list that this server offers:
    ("tcp", interleaved channels) or ("udp", client ports); None when there is none."""
    for spec in header.split(","):
        parts = [p.strip() for p in spec.split(";")]
        proto = parts[0].upper()
        params = {}
        for p in parts[1:]:
            key, _, value = p.partition("=")
            params[key.lower()] = value
        if "multicast" in params:
            continue
        try:
            if proto == "RTP/AVP/TCP":
                channels = _port_pair(params.get("interleaved") or "0-1")
                if all(0 <= c <= 255 for c in channels):
                    return "tcp", channels
            elif proto in ("RTP/AVP", "RTP/AVP/UDP") and params.get("client_port"):
                ports = _port_pair(params["client_port"])
                if all(1 <= p <= 65535 for p in ports):
                    return "udp", ports
        except ValueError:
            continue
    return None


