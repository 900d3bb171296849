"""H.264 for the agent's camera sources: the Annex B bitstream read by hand (NAL unit types,
the SPS's and slice headers' ``frame_num``) and :class:`H264Stream`, the decoder that hands
on only frames it can vouch for.

Damage never reaches the tracker: a unit that is not H.264 is refused and counted; a lost
frame (a gap in frame_num), a unit that fails to decode and a frame FFmpeg marks corrupt are
dropped and counted, and so is every frame after them until the next key frame (IDR)
decodes cleanly. The first frame's size (or the intrinsics' size) holds for the dive. No
sockets, no threads: the sources that feed it are in ``garbi_hil.agent.camera_source``.
"""

from __future__ import annotations

from dataclasses import dataclass

import av
import cv2
import numpy as np

from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import MAX_IMAGE_SIDE_PX, MIN_IMAGE_SIDE_PX

VIDEO_UNIT = "video frame"
"""``ContractError.what`` of an access unit refused (not H.264, wrong size)."""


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
