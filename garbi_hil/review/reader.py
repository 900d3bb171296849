"""Read a dive log fast and selectively, finished or cut short by a crash.

``garbi_hil.dive_log.read_dive_log`` decodes every record of a log into memory, images
included. That is right for tests and short dives, but a one-hour dive is about 600 MB and
three quarters of a million records, most of which a review does not need. This reader
walks the same MCAP records itself (mmap, ``struct``), looks only at the channel ID of each
message, and builds and decodes (with ``dive_log.log_message``, the same decoding as
``read_dive_log``) only the messages of the topics asked for. It also counts every message
per topic for free.

Like ``read_dive_log`` it never needs the footer or the index and stops cleanly at a
damaged tail. It goes one step further on a chunk cut in the middle (a crash while the
chunk was being written, or a copy cut short): it decompresses what is there of it and
keeps every message record that is whole, so ``summary``, ``plot``, ``export`` and
``recover`` all see the same, largest possible prefix.

Chunk CRCs are checked only when asked (``recover`` asks); a chunk that fails its CRC or
does not decompress is skipped and counted, and reading goes on with the next record.
"""

from __future__ import annotations

import fnmatch
import io
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap_protobuf.decoder import DecoderFactory

from garbi_hil.cli_common import CommandError
from garbi_hil.dive_log import DiveLog, LoggedMessage, log_message

MAGIC = b"\x89MCAP0\r\n"
_HEADER = struct.Struct("<BQ")  # opcode, record length
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_KNOWN_OPCODES = {int(op) for op in Opcode}


class LogError(CommandError):
    """A dive log that cannot be read at all (missing, not MCAP, unreadable): exit code 2."""


@dataclass
class ReadReport:
    """How far reading got, and what the file holds."""

    path: Path
    size_bytes: int = 0
    read_bytes: int = 0
    """Bytes up to the end of the last record read whole (a cut chunk, from which whole
    messages may still be salvaged, is not counted)."""
    complete: bool = False
    """The footer was reached: the file was finished properly."""
    data_end: bool = False
    """The DataEnd record was reached: every message of the file was read (the summary
    section after it holds only indexes and repeats)."""
    error: str | None = None
    """Why reading stopped before the footer (None for a finished file)."""
    chunks: int = 0
    bad_chunks: int = 0
    """Chunks skipped because they failed their CRC or did not decompress."""
    cut_chunk: bool = False
    """The file ends inside a chunk."""
    salvaged_messages: int = 0
    """Messages taken from the chunk the file ends in."""
    orphan_messages: int = 0
    """Messages on a channel whose Channel record was never seen (cannot be decoded)."""
    message_counts: dict[str, int] = field(default_factory=dict)
    """topic -> number of messages, for every topic, decoded or not."""
    start_ns: int | None = None
    """log_time of the earliest message (from the chunk headers and the salvaged messages)."""
    end_ns: int | None = None

    @property
    def messages(self) -> int:
        return sum(self.message_counts.values())

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def state(self) -> str:
        """One line: finished, or truncated and how."""
        if self.complete:
            return "finished (index and footer present)"
        where = f"readable up to byte {self.read_bytes:,} of {self.size_bytes:,}"
        return f"TRUNCATED, no index or footer ({where}: {self.error})"


@dataclass
class ReviewLog(DiveLog):
    """``dive_log.DiveLog`` with the selected topics decoded, plus how the read went."""

    report: ReadReport | None = None

    def agent_meta(self, key: str, default: Any = None) -> Any:
        """A JSON value of the agent's metadata record, or ``default``."""
        try:
            return self.meta_json("garbi-agent", key)
        except (KeyError, ValueError):
            return default


def topic_filter(patterns: Iterable[str] | None) -> Callable[[str], bool]:
    """Exact topic names or shell patterns (``/mavlink/in/*``); None selects everything."""
    if patterns is None:
        return lambda _topic: True
    exact = {p for p in patterns if not any(c in p for c in "*?[")}
    globs = [p for p in patterns if p not in exact]
    if not globs:
        return exact.__contains__
    return lambda topic: topic in exact or any(fnmatch.fnmatchcase(topic, g) for g in globs)


def open_log(path: str | os.PathLike) -> tuple[Any, int]:
    """Open a dive log for reading; LogError with a one-line reason if that is impossible."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a dive log")
    try:
        handle = open(path, "rb")  # noqa: SIM115 - returned to the caller
    except OSError as exc:
        raise LogError(f"{path}: cannot open ({exc.strerror})") from exc
    size = os.fstat(handle.fileno()).st_size
    head = handle.read(len(MAGIC))
    if head != MAGIC:
        handle.close()
        what = "empty file" if size == 0 else "no MCAP magic at the start"
        raise LogError(f"{path}: not an MCAP dive log ({what})")
    return handle, size


def _parse(record_type, body: memoryview):
    return record_type.read(ReadDataStream(io.BytesIO(body)))


def _decompress(compression: str, data: memoryview, size: int, cut: bool) -> bytes | memoryview:
    """The records of a chunk; for a cut chunk, as much of them as the data gives."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        if not cut:
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        out = zstandard.ZstdDecompressor().decompressobj()
        try:
            return out.decompress(bytes(data))
        except zstandard.ZstdError:
            return b""
    if compression == "lz4":
        import lz4.frame

        if not cut:
            return lz4.frame.decompress(bytes(data))
        try:
            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data))
        except RuntimeError:
            return b""
    raise ValueError(f"unsupported chunk compression {compression!r}")


def iter_records(path: str | os.PathLike, want: Callable[[str], bool],
                 report: ReadReport, *, validate_crc: bool = False) -> Iterator[Any]:
    """Schema, Channel, Metadata, Attachment and (wanted) Message records, in file order.

    ``want(topic)`` decides, once per channel, whether its messages are built at all. Stops
    cleanly at the first record that cannot be read; ``report`` says how far it got."""
    handle, size = open_log(path)
    report.size_bytes = size
    report.read_bytes = len(MAGIC)
    channels: dict[int, Channel] = {}
    wanted: set[int] = set()
    counts: dict[int, int] = {}
    with handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        view = memoryview(mm)
        try:
            yield from _walk(view, size, channels, wanted, want, counts, report, validate_crc)
        finally:
            view.release()
    report.message_counts = {channels[c].topic if c in channels else f"<channel {c}>": n
                             for c, n in counts.items()}


def _walk(view: memoryview, size: int, channels: dict[int, Channel], wanted: set[int],
          want: Callable[[str], bool], counts: dict[int, int], report: ReadReport,
          validate_crc: bool) -> Iterator[Any]:
    pos = len(MAGIC)
    in_summary = False

    def times(start: int, end: int) -> None:
        if report.start_ns is None or start < report.start_ns:
            report.start_ns = start
        if report.end_ns is None or end > report.end_ns:
            report.end_ns = end

    def inner(records: bytes | memoryview, cut: bool) -> Iterator[Any]:
        """The records inside a chunk (a cut chunk: up to the last whole one)."""
        p, n = 0, len(records)
        while p + 9 <= n:
            op, length = _HEADER.unpack_from(records, p)
            start = p + 9
            end = start + length
            if end > n:
                break
            if op == Opcode.MESSAGE:
                cid = _U16.unpack_from(records, start)[0]
                counts[cid] = counts.get(cid, 0) + 1
                if cut:
                    report.salvaged_messages += 1
                    log_time = _U64.unpack_from(records, start + 6)[0]
                    times(log_time, log_time)
                if cid in wanted:
                    cid, seq, log_time, pub = _MESSAGE_HEAD.unpack_from(records, start)
                    yield Message(channel_id=cid, sequence=seq, log_time=log_time,
                                  publish_time=pub, data=bytes(records[start + 22:end]))
                elif cid not in channels:
                    report.orphan_messages += 1
            elif op == Opcode.CHANNEL:
                yield channel(_parse(Channel, records[start:end]))
            elif op == Opcode.SCHEMA:
                yield _parse(Schema, records[start:end])
            p = end

    def channel(record: Channel) -> Channel:
        channels[record.id] = record
        if want(record.topic):
            wanted.add(record.id)
        return record

    def chunk(body: memoryview, cut: bool) -> Iterator[Any]:
        if len(body) < _CHUNK_HEAD.size:
            return
        start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
        p = _CHUNK_HEAD.size + clen
        if len(body) < p + 8:
            return
        compression = bytes(body[_CHUNK_HEAD.size:p]).decode("utf-8", "replace")
        dlen = _U64.unpack_from(body, p)[0]
        data = body[p + 8:p + 8 + dlen]
        try:
            records = _decompress(compression, data, usize, cut)
            if not cut and validate_crc and crc and zlib.crc32(records) != crc:
                raise ValueError("CRC mismatch")
        except Exception as exc:  # a damaged chunk: skip it, keep reading
            report.bad_chunks += 1
            report.error = report.error or f"chunk skipped ({type(exc).__name__}: {exc})"
            return
        report.chunks += 1
        if not cut:
            times(start, end)
        yield from inner(records, cut)

    while True:
        if pos >= size:
            report.error = "the file ends without a footer"
            return
        if pos + 9 > size:
            report.error = f"cut inside a record header at byte {pos:,}"
            return
        op, length = _HEADER.unpack_from(view, pos)
        body_start = pos + 9
        body_end = body_start + length
        if op not in _KNOWN_OPCODES and (op == 0 or body_end > size):
            report.error = f"damaged record (opcode 0x{op:02x}) at byte {pos:,}"
            return
        if body_end > size:
            what = Opcode(op).name.lower()
            report.error = (f"cut inside a {what} record at byte {pos:,} "
                            f"({size - body_start:,} of {length:,} bytes present)")
            if op == Opcode.CHUNK and not in_summary:
                report.cut_chunk = True
                yield from chunk(view[body_start:size], cut=True)
            return
        body = view[body_start:body_end]
        if op == Opcode.FOOTER:
            report.read_bytes = body_end
            if bytes(view[body_end:body_end + len(MAGIC)]) != MAGIC:
                report.error = "the file ends inside its closing magic"
                return
            report.complete = True
            report.read_bytes = body_end + len(MAGIC)
            if not report.bad_chunks:
                report.error = None
            return
        if in_summary:
            pass  # indexes and repeated schemas/channels: the data section had it all
        elif op == Opcode.CHUNK:
            yield from chunk(body, cut=False)
        elif op == Opcode.MESSAGE:  # an unchunked file
            cid, seq, log_time, pub = _MESSAGE_HEAD.unpack_from(body, 0)
            counts[cid] = counts.get(cid, 0) + 1
            times(log_time, log_time)
            if cid in wanted:
                yield Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=pub,
                              data=bytes(body[22:]))
        elif op == Opcode.CHANNEL:
            yield channel(_parse(Channel, body))
        elif op == Opcode.SCHEMA:
            yield _parse(Schema, body)
        elif op == Opcode.METADATA:
            yield _parse(Metadata, body)
        elif op == Opcode.ATTACHMENT:
            yield _parse(Attachment, body)
        elif op == Opcode.DATA_END:
            in_summary = True
            report.data_end = True
        pos = body_end
        report.read_bytes = pos


def iter_messages(path: str | os.PathLike, topics: Iterable[str] | None = None,
                  log: ReviewLog | None = None) -> Iterator[LoggedMessage]:
    """The decoded messages of ``topics`` (names or shell patterns; None: all), one at a
    time, in file order. ``log`` (if given) receives the metadata records, the channels,
    the count of undecodable messages and the read report as reading goes."""
    path = Path(path)
    if log is None:
        log = ReviewLog(path=path)
    report = log.report = ReadReport(path=path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    protobuf = DecoderFactory()
    holder = DiveLog(path=path)  # dive_log.log_message appends to holder.messages
    try:
        for record in iter_records(path, topic_filter(topics), report):
            if isinstance(record, Message):
                log_message(holder, record, channels, schemas, decoders, protobuf)
                if holder.messages:
                    yield holder.messages.pop()
            elif isinstance(record, Channel):
                channels[record.id] = record
                schema = schemas.get(record.schema_id)
                log.channels[record.topic] = schema.name if schema else ""
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                log.metadata[record.name] = dict(record.metadata)
    except OSError as exc:
        raise LogError(f"{path}: read error ({exc.strerror or exc})") from exc
    finally:
        log.undecodable = holder.undecodable
        log.complete = report.complete
        log.error = report.error


def read_log(path: str | os.PathLike, topics: Iterable[str] | None = None) -> ReviewLog:
    """Decode the messages of ``topics`` (names or shell patterns; None: all) and every
    metadata record into memory. Raises LogError only if the file cannot be read at all."""
    log = ReviewLog(path=Path(path))
    log.messages.extend(iter_messages(path, topics, log))
    return log
