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
``--camera-intrinsics`` (a JSON file, or ``fx=..,fy=..,cx=..,cy=..``), else GARBI's camera
model; the frame size comes from the stream itself.

Damage never reaches the tracker and never ends the dive (:class:`H264Stream`): a unit that
is not H.264 is refused and counted; a lost frame (a gap in frame_num), a unit that
fails to decode and a frame FFmpeg marks corrupt are dropped and counted, and so is every
frame after them until the next key frame (IDR) decodes cleanly. The first frame's size
(or the intrinsics' size) holds for the dive: frames of another size are refused and
counted, since the intrinsics no longer describe them, and the agent, without usable
frames, holds the vehicle neutral (``control.STALE_FRAME_S``).
"""

from __future__ import annotations

import json
import math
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
import cv2
import numpy as np

from garbi_hil.agent.errors import StartupError
from garbi_hil.agent.link import SampleRing, as_bytes, take_all
from garbi_hil.contract import compressed_video as cv
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import MAX_IMAGE_SIDE_PX, MIN_IMAGE_SIDE_PX
from garbi_hil.core.params import CameraParams

WALL_CLOCK_SKEW_S = 10.0
"""A sender's time stamps within this of the agent's clock count as wall-clock capture times;
further off (a clock that starts at 0, or one far out of sync) and frame ages are measured
from arrival."""
VIDEO_UNIT = "video frame"
"""``ContractError.what`` of an access unit refused (not H.264, wrong size)."""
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


# ------------------------------------------------------------------ intrinsics
@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a real camera [px]; ``width``/``height``: the size they were
    calibrated at (None: any, the frame size comes from the stream)."""

    fx: float
    fy: float
    cx: float | None = None
    """None: the image centre."""
    cy: float | None = None
    width: int | None = None
    height: int | None = None
    origin: str = ""

    def camera(self, base: CameraParams, width: int, height: int) -> CameraParams:
        """The core's camera model for a frame of this size: its field of view from fx."""
        from dataclasses import replace
        hfov = math.degrees(2.0 * math.atan(width / 2.0 / self.fx))
        vfov = math.degrees(2.0 * math.atan(height / 2.0 / self.fy))
        return replace(base, image_width_px=width, image_height_px=height,
                       horizontal_fov_deg=hfov, vertical_fov_deg=vfov)

    def centre_shift(self, width: int) -> float:
        """How far the principal point lies right of the image centre [px]."""
        return 0.0 if self.cx is None else self.cx - width / 2.0

    def describe(self) -> str:
        where = f"{self.cx:g}, {self.cy:g}" if self.cx is not None and self.cy is not None \
            else "the image centre"
        size = f" at {self.width}x{self.height}" if self.width else ""
        return (f"intrinsics from {self.origin}: fx {self.fx:g}, fy {self.fy:g} px, "
                f"principal point {where}{size}")


def default_intrinsics_text(camera: CameraParams) -> str:
    return (f"intrinsics: GARBI's camera model (horizontal FOV {camera.horizontal_fov_deg:g} "
            "deg, square pixels, principal point at the image centre)")


INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def load_intrinsics(text: str | None) -> Intrinsics | None:
    """``--camera-intrinsics``: a JSON file or ``fx=..,fy=..[,cx=..,cy=..]``; None: GARBI's
    model. StartupError (exit 2) on anything else."""
    if text is None:
        return None
    if "=" in text and not Path(text).exists():
        values: dict[str, Any] = {}
        for item in text.split(","):
            key, sep, value = item.partition("=")
            try:
                values[key.strip()] = float(value)
            except ValueError:
                raise StartupError(f"--camera-intrinsics: bad value in {item!r}") from None
            if not sep:
                raise StartupError(f"--camera-intrinsics: expected KEY=VALUE, got {item!r}")
        origin = "--camera-intrinsics"
    else:
        try:
            values = json.loads(Path(text).read_text())
        except OSError as exc:
            raise StartupError(f"cannot read --camera-intrinsics {text}: {exc.strerror}") \
                from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise StartupError(f"--camera-intrinsics {text} is not JSON: {exc}") from None
        if not isinstance(values, dict):
            raise StartupError(f"--camera-intrinsics {text} must hold a JSON object")
        origin = text
    unknown = set(values) - set(INTRINSIC_KEYS)
    if unknown:
        raise StartupError(f"--camera-intrinsics: unknown keys {sorted(unknown)} (known: "
                           f"{', '.join(INTRINSIC_KEYS)})")

    def number(key: str, required: bool) -> float | None:
        value = values.get(key)
        if value is None:
            if required:
                raise StartupError(f"--camera-intrinsics: {key} is missing")
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or not 0 < value < 1e6:
            raise StartupError(f"--camera-intrinsics: {key} must be a positive number")
        return float(value)

    fx, fy = number("fx", True), number("fy", True)
    cx, cy = number("cx", False), number("cy", False)
    w, h = number("width", False), number("height", False)
    if (w is None) != (h is None):
        raise StartupError("--camera-intrinsics: give both width and height, or neither")
    for side in (w, h):
        if side is not None and not (side.is_integer()
                                     and MIN_IMAGE_SIDE_PX <= side <= MAX_IMAGE_SIDE_PX):
            raise StartupError("--camera-intrinsics: width and height must be whole pixels "
                               f"in [{MIN_IMAGE_SIDE_PX}, {MAX_IMAGE_SIDE_PX}]")
    return Intrinsics(fx, fy, cx, cy, int(w) if w else None, int(h) if h else None, origin)


# ------------------------------------------------------------------ decoding
@dataclass
class Unit:
    """One access unit as received, and the frame it decoded to (None: dropped)."""

    data: bytes
    stamp_ns: int
    """Capture time on the sender's clock (Zenoh), or the arrival time (RTP: the sender's
    clock is not known without RTCP)."""
    arrival_ns: int
    stream_time_s: float
    """Seconds since the source's first unit, on the stream's own clock."""
    image: np.ndarray | None = None
    capture_ns: int | None = None
    """The wall time the frame's age is measured from: ``stamp_ns`` when the sender's clock
    is the wall clock, else the arrival time (None: ``stamp_ns``)."""

    @property
    def age_from_ns(self) -> int:
        return self.stamp_ns if self.capture_ns is None else self.capture_ns


def annexb_nal_types(data: bytes) -> list[int] | None:
    """NAL unit types of an Annex B access unit; None when it is not one (no start code at
    the front, or a NAL header with the forbidden bit set)."""
    if not (data.startswith(b"\x00\x00\x01") or data.startswith(b"\x00\x00\x00\x01")):
        return None
    types = []
    i = 0
    while True:
        j = data.find(b"\x00\x00\x01", i)
        if j < 0 or j + 3 >= len(data):
            break
        header = data[j + 3]
        if header & 0x80:
            return None
        types.append(header & 0x1F)
        i = j + 3
    return types or None


def nal_payloads(data: bytes) -> list[bytes]:
    """The NAL units of an Annex B access unit (headers included, start codes removed)."""
    starts = []
    i = 0
    while (j := data.find(b"\x00\x00\x01", i)) >= 0:
        starts.append(j + 3)
        i = j + 3
    out = []
    for k, start in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else len(data)
        out.append(data[start:end])
    return out


class _Bits:
    """An RBSP bit reader (emulation-prevention bytes removed) with Exp-Golomb codes."""

    def __init__(self, nal: bytes, limit: int = 64):
        raw = nal[1:limit + 1].replace(b"\x00\x00\x03", b"\x00\x00")
        self.value = int.from_bytes(raw, "big")
        self.left = len(raw) * 8

    def u(self, n: int) -> int:
        if n > self.left:
            raise ValueError("out of bits")
        self.left -= n
        return (self.value >> self.left) & ((1 << n) - 1)

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:
                raise ValueError("bad Exp-Golomb code")
        return (1 << zeros) - 1 + self.u(zeros)


HIGH_PROFILES = {100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135}


def sps_frame_num_bits(sps: bytes) -> int | None:
    """``log2_max_frame_num`` of an SPS NAL unit, or None when it cannot be read (e.g.
    scaling matrices, which this reader does not walk)."""
    try:
        b = _Bits(sps)
        profile = b.u(8)
        b.u(16)  # constraint flags, level
        b.ue()  # seq_parameter_set_id
        if profile in HIGH_PROFILES:
            if b.ue() == 3:  # chroma_format_idc
                b.u(1)
            b.ue()
            b.ue()
            b.u(1)
            if b.u(1):  # seq_scaling_matrix_present_flag
                return None
        return b.ue() + 4
    except ValueError:
        return None


def slice_frame_num(nal: bytes, frame_num_bits: int, separate_planes: bool = False) -> int:
    """``frame_num`` from a slice header (ValueError when the NAL is cut short)."""
    b = _Bits(nal, 16)
    b.ue()  # first_mb_in_slice
    b.ue()  # slice_type
    b.ue()  # pic_parameter_set_id
    if separate_planes:
        b.u(2)
    return b.u(frame_num_bits)


class FrameNumbers:
    """Lost reference frames, told by the slice headers: each reference frame's
    ``frame_num`` is the previous one's plus one (modulo 2^log2_max_frame_num), and an IDR
    starts again at 0. A jump means reference frames are missing, and every frame that
    follows until the next IDR predicts from pictures the decoder never had: FFmpeg conceals
    that without a word (no corrupt flag), so it must be caught here. Capture times cannot
    tell it: a loaded sender's clock jitters by more than a frame."""

    def __init__(self) -> None:
        self.bits: int | None = None
        self.last: int | None = None

    def missing(self, nals: list[bytes]) -> int:
        """Reference frames missing before this access unit (0 when unknown)."""
        for nal in nals:
            if nal and nal[0] & 0x1F == 7:
                self.bits = sps_frame_num_bits(nal)
        slices = [n for n in nals if n and n[0] & 0x1F in (1, 5)]
        if not slices or self.bits is None:
            return 0
        first = slices[0]
        idr = first[0] & 0x1F == 5
        reference = first[0] & 0x60 != 0
        try:
            num = slice_frame_num(first, self.bits)
        except ValueError:
            return 0
        gap = 0
        if not idr and self.last is not None:
            gap = (num - self.last - 1) % (1 << self.bits)
        if reference or idr:
            self.last = num
        return gap


@dataclass
class StreamCounts:
    units: int = 0
    decoded: int = 0
    """Frames handed on to perception."""
    refused: int = 0
    """Units that are not H.264, and frames of a size other than the dive's."""
    lost: int = 0
    """Reference frames missing (gaps in the slice headers' frame_num)."""
    damaged: int = 0
    """Units that failed to decode, or decoded to a frame marked corrupt."""
    waiting: int = 0
    """Frames dropped while waiting for a key frame after damage or loss."""
    before_key: int = 0
    """Frames before the first key frame (joining a stream mid-way)."""
    resyncs: int = 0
    """Recoveries at a key frame after damage or loss."""
    size: tuple[int, int] | None = None

    @property
    def dropped(self) -> int:
        """Frames lost to loss or damage (joining before the first key frame is not)."""
        return self.lost + self.damaged + self.waiting

    def to_dict(self) -> dict:
        return {"units": self.units, "decoded": self.decoded, "refused": self.refused,
                "lost": self.lost, "damaged": self.damaged, "waiting_for_key": self.waiting,
                "before_first_key": self.before_key, "resyncs": self.resyncs,
                "size": list(self.size) if self.size else None}


class H264Stream:
    """An H.264 decoder that hands on only frames it can vouch for.

    ``feed(data)`` takes one access unit and returns the BGR frame it decoded to, or
    None; a refused unit raises ContractError (``what`` = ``"video frame"``). Nothing else
    is raised. Each unit is decoded as it comes (no parser, so no frame of delay)."""

    def __init__(self, size: tuple[int, int] | None = None):
        self.codec = self._new_codec()
        self.counts = StreamCounts(size=size)
        self.locked_size = size
        self.synced = False
        """A key frame has decoded cleanly and nothing was lost or damaged since."""
        self.ever_synced = False
        self._frame_numbers = FrameNumbers()

    @staticmethod
    def _new_codec():
        codec = av.CodecContext.create("h264", "r")
        codec.thread_count = 1  # frame threading would hold frames back
        return codec

    def _desync(self) -> None:
        self.synced = False

    def feed_damaged(self) -> None:
        """A unit the transport already knows is damaged (FFmpeg's corrupt packet flag)."""
        self.counts.units += 1
        self.counts.damaged += 1
        self._desync()

    def note_lost(self, n: int) -> None:
        """``n`` units are known lost (e.g. by the transport)."""
        if n > 0:
            self.counts.lost += n
            self._desync()

    def feed(self, data: bytes) -> np.ndarray | None:
        c = self.counts
        c.units += 1
        types = annexb_nal_types(data)
        if types is None:
            c.refused += 1
            raise ContractError(VIDEO_UNIT, f"{len(data)} bytes that are not an H.264 Annex B "
                                "access unit")
        self.note_lost(self._frame_numbers.missing(nal_payloads(data)))
        key = 5 in types
        try:
            frames = self.codec.decode(av.Packet(data))
        except (av.error.FFmpegError, ValueError):
            frames = None
        if not frames:
            if frames is None or key:
                # A failed decode, or a key frame with no picture: the decoder's state is
                # not to be trusted now.
                c.damaged += 1
                self._desync()
                if frames is None and not self.ever_synced:
                    c.damaged -= 1
                    c.before_key += 1
            return None
        frame = frames[-1]
        if frame.is_corrupt or getattr(frame, "decode_error_flags", 0):
            c.damaged += 1
            self._desync()
            return None
        if not self.synced:
            if not (key and frame.key_frame):
                if self.ever_synced:
                    c.waiting += 1
                else:
                    c.before_key += 1
                return None
            if self.ever_synced:
                c.resyncs += 1
            self.synced = self.ever_synced = True
        size = (frame.width, frame.height)
        if self.locked_size is None:
            if not (MIN_IMAGE_SIDE_PX <= min(size) and max(size) <= MAX_IMAGE_SIDE_PX):
                c.refused += 1
                raise ContractError(VIDEO_UNIT, f"frame size {size[0]}x{size[1]} is outside "
                                    f"[{MIN_IMAGE_SIDE_PX}, {MAX_IMAGE_SIDE_PX}] px")
            self.locked_size = c.size = size
        elif size != self.locked_size:
            c.refused += 1
            lw, lh = self.locked_size
            raise ContractError(VIDEO_UNIT, f"frame size changed to {size[0]}x{size[1]} from "
                                f"{lw}x{lh}: the intrinsics no longer apply (dropped)")
        c.decoded += 1
        return to_bgr(frame)


def to_bgr(frame) -> np.ndarray:
    """A decoded frame as BGR. 4:2:0 goes through OpenCV (a tenth of the time swscale
    takes for the same BT.601 conversion at 320x240); anything else through swscale."""
    if frame.format.name in ("yuv420p", "yuvj420p") and frame.width % 2 == 0 \
            and frame.height % 2 == 0:
        return cv2.cvtColor(frame.to_ndarray(), cv2.COLOR_YUV2BGR_I420)
    return frame.to_ndarray(format="bgr24")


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
