"""Where the agent's camera frames come from, when not from the JPEG contract.

``--camera SOURCE``:

* ``zenoh`` (default): the project's contract, JPEG on ``garbi/<id>/camera/image`` with its
  attachment (``garbi_hil.agent.frames``); the only source that lockstep can use.
* ``blueos:KEY``: H.264 as BlueOS's mavlink-camera-manager puts it on Zenoh, e.g.
  ``blueos:video/garbi/stream``: one ``foxglove.CompressedVideo`` in CDR per sample
  (``garbi_hil.contract.compressed_video``), on the agent's own Zenoh session. The samples
  wait in a ring (the Zenoh callback only appends); the loop decodes them.
* ``sdp:FILE``, ``rtp://HOST:PORT``: RTP/H.264 on UDP (``rtp://`` assumes what
  QGroundControl assumes: payload type 96, H264/90000); ``rtsp://...``: an RTSP camera.
  FFmpeg (PyAV) reads and decodes them in a thread of their own, which hands every access
  unit and its decoded frame to the loop through a bounded queue and the loop's wake-up.

A real camera answers no ``camera/info`` query: the intrinsics come from
``--camera-intrinsics`` (a JSON file, or ``fx=..,fy=..,cx=..,cy=..``;
``garbi_hil.agent.intrinsics``), else GARBI's camera model; the frame size comes from the
stream itself.

Damage never reaches the tracker and never ends the dive (``garbi_hil.agent.h264``): a unit
that is not H.264 is refused and counted; a lost frame (a gap in frame_num), a unit that
fails to decode and a frame FFmpeg marks corrupt are dropped and counted, and so is every
frame after them until the next key frame (IDR) decodes cleanly. The first frame's size
(or the intrinsics' size) holds for the dive: frames of another size are refused and
counted, since the intrinsics no longer describe them, and the agent, without usable
frames, holds the vehicle neutral (``control.STALE_FRAME_S``).
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av

from garbi_hil.agent.errors import StartupError
from garbi_hil.agent.h264 import H264Stream, Unit, annexb_nal_types
from garbi_hil.agent.intrinsics import Intrinsics
from garbi_hil.agent.link import SampleRing, take_all
from garbi_hil.contract import compressed_video as cv
from garbi_hil.contract.errors import ContractError
from garbi_hil.validation import as_bytes

WALL_CLOCK_SKEW_S = 10.0
"""A sender's time stamps within this of the agent's clock count as wall-clock capture times;
further off (a clock that starts at 0, or one far out of sync) and frame ages are measured
from arrival."""
QUEUE_UNITS = 256
"""Units the reader thread may hand over before the loop takes them (then the oldest go)."""
READ_TIMEOUT_S = 1.0
"""A blocked RTP/RTSP read gives up after this long (then the reader opens it again)."""
RTP_WHITELIST = "file,udp,rtp,crypto,data"


# ------------------------------------------------------------------ the --camera option
@dataclass(frozen=True)
class CameraSpec:
    kind: str
    """zenoh, blueos, sdp, rtp or rtsp."""
    target: str = ""
    """The Zenoh key (blueos), the SDP file (sdp) or the URL (rtp, rtsp)."""

    @property
    def text(self) -> str:
        return "zenoh" if self.kind == "zenoh" else (
            self.target if self.kind in ("rtp", "rtsp") else f"{self.kind}:{self.target}")


def parse_camera(text: str) -> CameraSpec:
    """The ``--camera`` value; StartupError (exit 2) on a bad one."""
    if text == "zenoh":
        return CameraSpec("zenoh")
    if text.startswith("blueos:"):
        key = text[len("blueos:"):]
        if not key or any(c in key for c in "*$#?") or key.startswith("/") \
                or key.endswith("/") or "//" in key:
            raise StartupError(f"--camera {text}: expected blueos:video/<name>/stream, a "
                               "Zenoh key without wildcards")
        return CameraSpec("blueos", key)
    if text.startswith("sdp:"):
        path = text[len("sdp:"):]
        check_sdp_file(path)
        return CameraSpec("sdp", path)
    if text.startswith("rtp://"):
        rtp_address(text)
        return CameraSpec("rtp", text)
    if text.startswith("rtsp://") or text.startswith("rtsps://"):
        return CameraSpec("rtsp", text)
    raise StartupError(f"--camera {text!r}: expected zenoh, blueos:video/<name>/stream, "
                       "sdp:FILE, rtp://HOST:PORT or rtsp://...")


def check_sdp_file(path: str) -> None:
    try:
        text = Path(path).read_text(errors="replace")
    except OSError as exc:
        raise StartupError(f"cannot read SDP file {path}: {exc.strerror}") from None
    lines = [line.strip() for line in text.splitlines()]
    if not lines or lines[0] != "v=0":
        raise StartupError(f"{path} is not an SDP file (it must begin with v=0)")
    if not any(line.startswith("m=video ") for line in lines):
        raise StartupError(f"SDP file {path} describes no video stream (no m=video line)")


def rtp_address(url: str) -> tuple[str, int]:
    rest = url[len("rtp://"):].split("?", 1)[0]
    host, colon, port_text = rest.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        port = 0
    if not colon or not host or not 1 <= port <= 65535:
        raise StartupError(f"--camera {url}: expected rtp://HOST:PORT")
    return host, port


def rtp_sdp(host: str, port: int) -> str:
    """What QGroundControl assumes of its UDP video source: H.264, payload type 96."""
    return (f"v=0\r\no=- 0 0 IN IP4 {host}\r\ns=garbi-agent camera\r\nc=IN IP4 {host}\r\n"
            f"t=0 0\r\nm=video {port} RTP/AVP 96\r\na=rtpmap:96 H264/90000\r\n"
            "a=fmtp:96 packetization-mode=1\r\n")


# ------------------------------------------------------------------ the sources
class ZenohVideoSource:
    """``blueos:KEY``: CompressedVideo samples on the agent's Zenoh session, decoded on the
    agent's loop (the callback only appends to a ring and wakes the loop)."""

    RING = 64
    """Every unit matters to the decoder: room for five seconds at 12.5 Hz."""

    def __init__(self, session: Any, key: str, wake: Any, size: tuple[int, int] | None,
                 time_ns: Callable[[], int] = time.time_ns):
        self.key = key
        self.spec_text = f"blueos:{key}"
        self.ring = SampleRing(self.RING, wake, time_ns)
        self.stream = H264Stream(size)
        self.stamps_from_sender: bool | None = None
        """The samples' time stamps are wall-clock capture times (None: no sample yet)."""
        self._first_ns: int | None = None
        self.failure: str | None = None
        self._sub = session.declare_subscriber(key, self.ring)

    def describe(self) -> str:
        return f"H.264 foxglove.CompressedVideo on Zenoh {self.key}"

    @property
    def age_origin(self) -> str:
        """What frame ages are measured from, for the start-up line."""
        if self.stamps_from_sender is False:
            return "each frame's arrival (the sender's time stamps are not wall-clock time)"
        return "the sender's capture time stamps"

    def take(self) -> tuple[list[Unit], list[ContractError]]:
        units: list[Unit] = []
        errors: list[ContractError] = []
        for arrival_ns, sample in self.ring.take_all():
            try:
                msg = cv.parse(as_bytes(sample.payload))
                if msg.format != cv.H264:
                    raise ContractError(cv.WHAT, f"format {msg.format[:32]!r}, not h264")
            except ContractError as exc:
                errors.append(exc)
                continue
            if self._first_ns is None:
                self._first_ns = msg.timestamp_ns
                self.stamps_from_sender = \
                    abs(msg.timestamp_ns - arrival_ns) <= WALL_CLOCK_SKEW_S * 1e9
            unit = Unit(msg.data, msg.timestamp_ns, arrival_ns,
                        (msg.timestamp_ns - self._first_ns) / 1e9,
                        capture_ns=None if self.stamps_from_sender else arrival_ns)
            try:
                unit.image = self.stream.feed(msg.data)
            except ContractError as exc:
                errors.append(exc)
                if annexb_nal_types(msg.data) is None:
                    continue  # not video: kept out of the log's video channel
            units.append(unit)
        return units, errors

    def pending(self) -> int:
        return len(self.ring)

    def stats(self) -> dict:
        return {"source": self.spec_text, **self.stream.counts.to_dict(),
                "ring_overwritten": self.ring.overwritten}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - closing anyway
            pass


@dataclass
class _Handover:
    """What the reader thread hands the loop: units (bounded, oldest dropped) and errors."""

    units: deque = field(default_factory=lambda: deque(maxlen=QUEUE_UNITS))
    errors: deque = field(default_factory=lambda: deque(maxlen=64))
    overflowed: int = 0


class ContainerVideoSource:
    """RTP (``sdp:FILE``, ``rtp://``) or RTSP read by FFmpeg in a reader thread, which
    demuxes and decodes (PyAV lets go of the GIL meanwhile) and hands each unit over.
    A stream that stops or fails is opened again, every second, until the agent closes."""

    def __init__(self, spec: CameraSpec, wake: Any, size: tuple[int, int] | None,
                 open_timeout_s: float, time_ns: Callable[[], int] = time.time_ns):
        self.spec = spec
        self.spec_text = spec.text
        self.wake = wake
        self.time_ns = time_ns
        self.stream = H264Stream(size)
        self.stamps_from_sender = False
        self.age_origin = "each frame's arrival (RTP carries no wall-clock capture time)"
        self.open_timeout_s = open_timeout_s
        self.failure: str | None = None
        """The last reason the stream could not be read (one line), for bring-up."""
        self.opens = 0
        self._handover = _Handover()
        self._stop = threading.Event()
        self._tmp_sdp: str | None = None
        if spec.kind == "rtp":
            host, port = rtp_address(spec.target)
            fd, self._tmp_sdp = tempfile.mkstemp(prefix="garbi-agent-", suffix=".sdp")
            with os.fdopen(fd, "w") as f:
                f.write(rtp_sdp(host, port))
        self._thread = threading.Thread(target=self._read_forever, name="camera-reader",
                                        daemon=True)
        self._thread.start()

    def describe(self) -> str:
        what = {"sdp": f"RTP/H.264 described by {self.spec.target}",
                "rtp": f"RTP/H.264 on {self.spec.target} (payload type 96)",
                "rtsp": f"RTSP {self.spec.target}"}[self.spec.kind]
        return f"{what}, decoded by FFmpeg {av.ffmpeg_version_info}"

    def _open(self):
        if self.spec.kind in ("sdp", "rtp"):
            path = self._tmp_sdp or self.spec.target
            options = {"protocol_whitelist": RTP_WHITELIST, "reorder_queue_size": "0"}
            return av.open(path, format="sdp", options=options,
                           timeout=(self.open_timeout_s, READ_TIMEOUT_S))
        return av.open(self.spec.target, options={"rtsp_flags": "prefer_tcp"},
                       timeout=(self.open_timeout_s, READ_TIMEOUT_S))

    def _read_forever(self) -> None:
        while not self._stop.is_set():
            try:
                container = self._open()
            except Exception as exc:  # noqa: BLE001 - FFmpeg's errors vary; one line each
                self._fail(f"cannot open {self.spec_text}: {_one_line(exc)}")
                self._stop.wait(1.0)
                continue
            self.opens += 1
            try:
                self._read(container)
            except Exception as exc:  # noqa: BLE001
                self._fail(f"reading {self.spec_text}: {_one_line(exc)}")
            finally:
                try:
                    container.close()
                except Exception:  # noqa: BLE001
                    pass
            self._stop.wait(0.2)

    def _read(self, container) -> None:
        streams = container.streams.video
        if not streams:
            raise ValueError("no video stream")
        vs = streams[0]
        if vs.codec_context.name != "h264":
            raise ValueError(f"the video stream is {vs.codec_context.name}, not H.264")
        tb = float(vs.time_base) if vs.time_base else 1.0 / 90000
        first_pts = first_arrival = None
        for packet in container.demux(vs):
            if self._stop.is_set():
                return
            if packet.size == 0:
                continue
            arrival = self.time_ns()
            first_arrival = arrival if first_arrival is None else first_arrival
            data = bytes(packet)
            pts = packet.pts if packet.pts is not None else packet.dts
            if pts is None:
                t = (arrival - first_arrival) / 1e9
            else:
                first_pts = pts if first_pts is None else first_pts
                t = (pts - first_pts) * tb
            unit = Unit(data, arrival, arrival, t)
            try:
                if packet.is_corrupt:
                    self.stream.feed_damaged()
                else:
                    unit.image = self.stream.feed(data)
            except ContractError as exc:
                self._handover.errors.append(exc)
                if annexb_nal_types(data) is None:
                    continue
            h = self._handover
            if len(h.units) == h.units.maxlen:
                h.overflowed += 1
            h.units.append(unit)
            self.failure = None
            self.wake.signal()

    def _fail(self, why: str) -> None:
        self.failure = why

    def take(self) -> tuple[list[Unit], list[ContractError]]:
        return take_all(self._handover.units), take_all(self._handover.errors)

    def pending(self) -> int:
        return len(self._handover.units)

    def stats(self) -> dict:
        return {"source": self.spec_text, **self.stream.counts.to_dict(),
                "queue_overflowed": self._handover.overflowed, "opens": self.opens,
                "last_failure": self.failure}

    def close(self) -> None:
        self._stop.set()
        # A read gives up within READ_TIMEOUT_S; an open still waiting for a first packet
        # (an SDP that points nowhere) only at its own time-out: the daemon thread is left
        # to it rather than holding the agent's exit (the vehicle is already safe).
        self._thread.join(timeout=READ_TIMEOUT_S + 1.0)
        if self._tmp_sdp:
            Path(self._tmp_sdp).unlink(missing_ok=True)


def _one_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def open_source(spec: CameraSpec, session: Any, wake: Any, intrinsics: Intrinsics | None,
                open_timeout_s: float, time_ns: Callable[[], int] = time.time_ns):
    """The frame source for ``spec`` (None for the JPEG contract)."""
    size = (intrinsics.width, intrinsics.height) if intrinsics and intrinsics.width else None
    if spec.kind == "zenoh":
        return None
    if spec.kind == "blueos":
        try:
            return ZenohVideoSource(session, spec.target, wake, size, time_ns)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError for a bad key
            raise StartupError(f"--camera {spec.text}: {_one_line(exc)}") from None
    return ContainerVideoSource(spec, wake, size, open_timeout_s, time_ns)
