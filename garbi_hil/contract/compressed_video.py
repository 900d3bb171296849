"""``foxglove.CompressedVideo`` in CDR: the camera sample of BlueOS's Zenoh video sink.

BlueOS's ``mavlink-camera-manager`` puts each H.264 access unit on the Zenoh key
``video/<name>/stream`` as one ``foxglove.CompressedVideo`` (the ROS 2 message
``foxglove_msgs/msg/CompressedVideo``), serialised as CDR with Zenoh encoding
``application/cdr`` and schema ``foxglove.CompressedVideo``. The fields, in order::

    builtin_interfaces/Time timestamp   # int32 sec, uint32 nanosec
    string frame_id
    uint8[] data                        # Annex B access unit: one frame, SPS/PPS on key frames
    string format                       # "h264"

CDR (XCDR1, as ROS 2 writes it): a 4-byte encapsulation header (``00 01 00 00`` for little
endian, ``00 00 00 00`` for big endian), then the fields, each aligned to its own size
counted from the end of the header. A string is a uint32 length that counts its NUL
terminator, the bytes, and the NUL; a sequence is a uint32 count and its elements.

:func:`parse` is pure and bounded: it refuses (one :class:`ContractError`, ``what`` =
``"video sample"``) anything that is not exactly such a message, without copying more than
the data it returns. Any peer on the vehicle network can publish on the key.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.zenoh_keys import check_vehicle_id

SCHEMA = "foxglove.CompressedVideo"
ENCODING = "application/cdr"
ZENOH_ENCODING = f"{ENCODING};{SCHEMA}"
"""Zenoh's encoding string: the MIME type, then the schema after ';'."""
ROS2_TYPE = "foxglove_msgs/msg/CompressedVideo"
ROS2_MSG = "builtin_interfaces/Time timestamp\nstring frame_id\nuint8[] data\nstring format\n"
"""The message definition, for independent CDR decoders (rosbags, pycdr2)."""
WHAT = "video sample"
H264 = "h264"

CDR_LE = b"\x00\x01\x00\x00"
CDR_BE = b"\x00\x00\x00\x00"
MAX_SAMPLE_BYTES = 8 * 1024 * 1024
"""Largest sample accepted: a 4K key frame at a high bit rate is well below this."""
MAX_TEXT_BYTES = 256
"""Longest frame_id or format accepted (with its NUL)."""


def stream_key(name: str) -> str:
    """``video/<name>/stream``; ``name`` is one Zenoh key chunk."""
    try:
        check_vehicle_id(name)
    except ContractError:
        raise ContractError("video stream name", f"{name!r} is not a single Zenoh key chunk "
                            "(no '/', '*', '$', '#', '?')") from None
    return f"video/{name}/stream"


@dataclass(frozen=True)
class CompressedVideo:
    timestamp_ns: int
    """Capture time, ns since the Unix epoch (the sender's clock)."""
    frame_id: str
    data: bytes
    format: str

    def to_cdr(self) -> bytes:
        """Little-endian CDR, as BlueOS sends it."""
        sec, nsec = divmod(int(self.timestamp_ns), 1_000_000_000)
        if not -2**31 <= sec < 2**31:
            raise ValueError("timestamp out of the int32 seconds range")
        out = bytearray(CDR_LE)
        out += struct.pack("<iI", sec, nsec)
        _put_string(out, self.frame_id)
        _align(out, 4)
        out += struct.pack("<I", len(self.data))
        out += self.data
        _put_string(out, self.format)
        return bytes(out)


def _align(out: bytearray, n: int) -> None:
    # alignment counts from the end of the 4-byte encapsulation header
    out += b"\0" * (-(len(out) - 4) % n)


def _put_string(out: bytearray, text: str) -> None:
    raw = text.encode()
    _align(out, 4)
    out += struct.pack("<I", len(raw) + 1)
    out += raw + b"\0"


class _Reader:
    def __init__(self, raw: bytes, endian: str):
        self.raw = raw
        self.pos = 4
        self.endian = endian

    def u32(self, field: str) -> int:
        self.pos += -(self.pos - 4) % 4
        end = self.pos + 4
        if end > len(self.raw):
            raise ContractError(WHAT, f"ends inside {field}")
        (value,) = struct.unpack_from(self.endian + "I", self.raw, self.pos)
        self.pos = end
        return value

    def block(self, n: int, field: str) -> bytes:
        end = self.pos + n
        if end > len(self.raw):
            raise ContractError(WHAT, f"{field} says {n} bytes, only "
                                f"{max(0, len(self.raw) - self.pos)} follow")
        out = self.raw[self.pos:end]
        self.pos = end
        return out

    def string(self, field: str) -> str:
        n = self.u32(field)
        if not 1 <= n <= MAX_TEXT_BYTES:
            raise ContractError(WHAT, f"{field} length {n} outside [1, {MAX_TEXT_BYTES}]")
        raw = self.block(n, field)
        if raw[-1] != 0 or 0 in raw[:-1]:
            raise ContractError(WHAT, f"{field} is not one NUL-terminated string")
        try:
            return raw[:-1].decode()
        except UnicodeDecodeError:
            raise ContractError(WHAT, f"{field} is not UTF-8") from None


def parse(raw: bytes) -> CompressedVideo:
    """One CDR sample; raises ContractError (``what`` = ``"video sample"``)."""
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise ContractError(WHAT, "not bytes")
    raw = bytes(raw)
    if len(raw) > MAX_SAMPLE_BYTES:
        raise ContractError(WHAT, f"{len(raw)} bytes, more than {MAX_SAMPLE_BYTES}")
    header = raw[:4]
    if header[:2] == CDR_LE[:2]:
        endian = "<"
    elif header[:2] == CDR_BE[:2]:
        endian = ">"
    else:
        raise ContractError(WHAT, f"encapsulation {header[:2].hex() or 'missing'} is not "
                            "plain CDR (0001 little endian or 0000 big endian)")
    r = _Reader(raw, endian)
    sec = r.u32("timestamp.sec")
    sec = sec - 2**32 if sec >= 2**31 else sec
    nsec = r.u32("timestamp.nanosec")
    if nsec >= 1_000_000_000:
        raise ContractError(WHAT, f"timestamp.nanosec {nsec} is not below 1e9")
    frame_id = r.string("frame_id")
    n = r.u32("data")
    data = r.block(n, "data")
    fmt = r.string("format")
    # ROS 2 writers may pad the message to a multiple of 4; anything more is not this type
    if len(raw) - r.pos > 3 or any(raw[r.pos:]):
        raise ContractError(WHAT, f"{len(raw) - r.pos} bytes after the last field")
    return CompressedVideo(sec * 1_000_000_000 + nsec, frame_id, data, fmt)
