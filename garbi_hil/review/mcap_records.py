"""The raw MCAP record walk under ``garbi_hil.review.reader``: fast, selective, and safe on
any file.

``iter_records(path, want, report)`` walks the MCAP records itself (``struct`` over plain
reads), looks only at the channel ID of each message, builds only the messages of the
channels ``want`` picks, and counts every message per topic all the same in the
``ReadReport``. Decoding is the reader's.

Finished or not
    The walk never needs the footer or the index, so it reads logs cut short by a crash.
    On a chunk cut in the middle (a crash while the chunk was being written, or a copy cut
    short) it decompresses what is there and keeps every message record that is whole, so
    ``summary``, ``plot``, ``export`` and ``recover`` all see the same, largest possible
    prefix. ``ReadReport.complete`` says whether the footer was reached.

Damaged or hostile files
    Nothing in a file makes the walk raise: it raises ``LogError`` only when the file
    cannot be read at all (missing, not a regular file, not MCAP, an I/O error). Within a
    file:

    * a record that does not parse (a malformed Schema, Channel or Metadata record) is
      skipped and counted (``ReadReport.bad_records``); the messages of a channel whose
      record was skipped are counted as orphans;
    * a chunk that does not decompress, or is larger than ``MAX_CHUNK_BYTES`` uncompressed,
      declared or actual, is skipped and counted (``bad_chunks``); decompression is
      streamed and stops at the limit, so a small file cannot make the reader allocate more
      than that. A chunk that fails its CRC (checked when asked: ``recover`` asks) is
      counted too and its messages are dropped, but its Schema and Channel records are
      kept, or every later message on those channels would be lost;
    * a record header that is damaged (opcode 0, or an unknown opcode whose length runs
      past the end of the file) ends the reading there: everything before it is kept.

    ``ReadReport.error`` says what went wrong first.
"""

from __future__ import annotations

import io
import os
import stat
import struct
import threading
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Message, Metadata, Schema

from garbi_hil.errors import GarbiError

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 64 * 1024 * 1024
"""Largest uncompressed chunk read (declared or actual). The agent writes 256 kB chunks and
``recover`` 1 MB ones; common MCAP writers use 4 MB or less."""
MAX_RECORD_BYTES = 64 * 1024 * 1024
"""Largest Schema, Channel, Metadata, Attachment or unchunked Message record read."""

_HEADER = struct.Struct("<BQ")  # opcode, record length
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_KNOWN_OPCODES = {int(op) for op in Opcode}
_ZSTD_MAX_WINDOW = 1 << 26
_local = threading.local()


class LogError(GarbiError):
    """A dive log that cannot be read at all (missing, not MCAP, unreadable): exit code 2."""


class ChunkError(GarbiError, ValueError):
    """A chunk that cannot be used (too large, does not decompress, bad CRC)."""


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
    """Why reading stopped before the footer, or the first thing skipped (None for a
    finished, undamaged file)."""
    chunks: int = 0
    bad_chunks: int = 0
    """Chunks skipped: failed their CRC, did not decompress, or were over the size limit."""
    bad_records: int = 0
    """Records skipped because they did not parse (e.g. a malformed Schema or Channel)."""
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
            damage = ", ".join(x for x in (
                f"{self.bad_chunks} damaged chunks skipped" if self.bad_chunks else "",
                f"{self.bad_records} damaged records skipped" if self.bad_records else "")
                if x)
            return "finished (index and footer present)" + (f"; {damage}" if damage else "")
        where = f"readable up to byte {self.read_bytes:,} of {self.size_bytes:,}"
        return f"TRUNCATED, no index or footer ({where}: {self.error})"

    first_damage: str | None = None
    """The first thing skipped (a bad chunk or record), even if reading went on."""

    def note(self, what: str) -> None:
        """Something was skipped; reading goes on."""
        if self.first_damage is None:
            self.first_damage = what
        if self.error is None:
            self.error = what

    def stop(self, what: str) -> None:
        """Reading stopped here, before the footer."""
        self.error = what


def open_log(path: str | os.PathLike) -> tuple[BinaryIO, int]:
    """Open a dive log for reading; LogError with a one-line reason if that is impossible."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot open ({exc.strerror or exc})") from exc
    if stat.S_ISDIR(mode):
        raise LogError(f"{path}: is a directory, not a dive log")
    if not stat.S_ISREG(mode):  # a FIFO would block, a device never end
        raise LogError(f"{path}: not a regular file, not a dive log")
    try:
        handle = open(path, "rb", buffering=1 << 16)  # noqa: SIM115 - returned to the caller
        size = os.fstat(handle.fileno()).st_size
        head = handle.read(len(MAGIC))
    except OSError as exc:
        raise LogError(f"{path}: cannot open ({exc.strerror or exc})") from exc
    if head != MAGIC:
        handle.close()
        what = "empty file" if size == 0 else "no MCAP magic at the start"
        raise LogError(f"{path}: not an MCAP dive log ({what})")
    return handle, size


def _parse(record_type, body, report: ReadReport, where: str):
    """A record parsed with the mcap library's reader, or None (counted) if it is malformed."""
    try:
        return record_type.read(ReadDataStream(io.BytesIO(body)))
    except Exception as exc:  # any damage inside a record: skip that record
        report.bad_records += 1
        report.note(f"malformed {record_type.__name__} record {where} skipped "
                    f"({type(exc).__name__})")
        return None


def _zstd_context():
    """One zstd decompression context per thread, reused from chunk to chunk."""
    import zstandard

    dctx = getattr(_local, "zstd", None)
    if dctx is None:
        dctx = _local.zstd = zstandard.ZstdDecompressor(max_window_size=_ZSTD_MAX_WINDOW)
    return dctx


def _zstd(data, cap: int, cut: bool) -> bytes | bytearray:
    import zstandard

    dctx = _zstd_context()
    if not cut:
        # One call, but never beyond ``cap``: a size in the frame header is allocated as
        # is, so it is checked first; without one, the buffer is ``cap`` bytes.
        declared = zstandard.frame_content_size(data)
        if declared > cap:
            raise ChunkError(f"its zstd frame declares {declared:,} bytes, more than {cap:,}")
        try:
            return dctx.decompress(data, max_output_size=cap if declared < 0 else 0)
        except zstandard.ZstdError:
            if declared >= 0:
                raise
            # more than ``cap``, or damaged: streaming tells which (more: over cap)
    # Stream, stop just beyond ``cap``; a cut chunk keeps what decompresses before the cut.
    reader = dctx.stream_reader(data, read_across_frames=False)
    out = bytearray()  # grown in place: the peak stays near the output's size
    try:
        while len(out) <= cap:
            piece = reader.read(min(1 << 20, cap + 1 - len(out)))
            if not piece:
                break
            out += piece
    except zstandard.ZstdError:
        if not cut and len(out) <= cap:
            raise
    return out


def _lz4(data, cap: int, cut: bool) -> bytes:
    import lz4.frame

    try:
        return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data), max_length=cap + 1)
    except RuntimeError:
        if not cut:
            raise
        return b""


def _decompress(compression: str, data, usize: int, cut: bool, limit: int):
    """The records of a chunk; for a cut chunk, as much of them as the data gives. Never
    more than ``min(usize, limit)`` bytes (ChunkError beyond that)."""
    if usize > limit:
        raise ChunkError(f"declares {usize:,} bytes uncompressed, over the limit of "
                         f"{limit:,}")
    cap = usize if usize else limit
    if compression == "":
        records = data
    elif compression == "zstd":
        records = _zstd(data, cap, cut)
    elif compression == "lz4":
        records = _lz4(data, cap, cut)
    else:
        raise ChunkError(f"unsupported chunk compression {compression[:40]!r}")
    if len(records) > cap:
        if not cut:
            raise ChunkError(f"decompresses to more than {cap:,} bytes (declared {usize:,}, "
                             f"limit {limit:,})")
        if isinstance(records, bytearray):
            del records[cap:]
        else:
            records = records[:cap]
    return records


@dataclass
class _State:
    want: Callable[[str], bool]
    report: ReadReport
    validate_crc: bool
    attachments: bool
    max_chunk_bytes: int
    channels: dict[int, Channel] = field(default_factory=dict)
    wanted: set[int] = field(default_factory=set)
    counts: dict[int, int] = field(default_factory=dict)

    def times(self, start: int, end: int) -> None:
        r = self.report
        if r.start_ns is None or start < r.start_ns:
            r.start_ns = start
        if r.end_ns is None or end > r.end_ns:
            r.end_ns = end

    def channel(self, record: Channel | None) -> Channel | None:
        if record is None:
            return None
        self.channels[record.id] = record
        try:
            wanted = self.want(record.topic)
        except Exception:  # a topic the filter cannot handle
            wanted = False
        if wanted:
            self.wanted.add(record.id)
        return record


def iter_records(path: str | os.PathLike, want: Callable[[str], bool],
                 report: ReadReport, *, validate_crc: bool = False,
                 attachments: bool = False,
                 max_chunk_bytes: int = MAX_CHUNK_BYTES) -> Iterator[Any]:
    """Schema, Channel, Metadata, (wanted) Message and, if asked, Attachment records, in
    file order.

    ``want(topic)`` decides, once per channel, whether its messages are built at all. Never
    raises on the content of the file (see the module docstring); ``report`` says how far
    reading got and what was skipped. LogError if the file cannot be read at all."""
    handle, size = open_log(path)
    report.size_bytes = size
    report.read_bytes = len(MAGIC)
    st = _State(want, report, validate_crc, attachments, max_chunk_bytes)
    try:
        with handle:
            yield from _walk(handle, size, st)
    except OSError as exc:
        raise LogError(f"{path}: read error ({exc.strerror or exc})") from exc
    finally:
        counts: dict[str, int] = {}
        for cid, n in st.counts.items():
            topic = st.channels[cid].topic if cid in st.channels else f"<channel {cid}>"
            counts[topic] = counts.get(topic, 0) + n
        report.message_counts = counts


def _inner(records, cut: bool, st: _State, where: int,
           definitions_only: bool = False) -> Iterator[Any]:
    """The records inside a chunk (a cut chunk: up to the last whole one). With
    ``definitions_only`` (a chunk that failed its CRC) only its Schema and Channel records,
    which later chunks need; its messages are dropped."""
    report = st.report
    counts, wanted, channels = st.counts, st.wanted, st.channels
    p, n = 0, len(records)
    while p + 9 <= n:
        op, length = _HEADER.unpack_from(records, p)
        start = p + 9
        end = start + length
        if end > n:
            if not cut and not definitions_only:
                report.bad_records += 1
                report.note(f"chunk at byte {where:,}: a record runs past its end")
            break
        if op == Opcode.MESSAGE and definitions_only:
            pass
        elif op == Opcode.MESSAGE:
            if length < _MESSAGE_HEAD.size:
                report.bad_records += 1
                report.note(f"chunk at byte {where:,}: a message record of {length} bytes")
                p = end
                continue
            cid = _U16.unpack_from(records, start)[0]
            counts[cid] = counts.get(cid, 0) + 1
            if cut:
                report.salvaged_messages += 1
                log_time = _U64.unpack_from(records, start + 6)[0]
                st.times(log_time, log_time)
            if cid in wanted:
                cid, seq, log_time, pub = _MESSAGE_HEAD.unpack_from(records, start)
                yield Message(channel_id=cid, sequence=seq, log_time=log_time,
                              publish_time=pub, data=bytes(records[start + 22:end]))
            elif cid not in channels:
                report.orphan_messages += 1
        elif op == Opcode.CHANNEL:
            record = st.channel(_parse(Channel, records[start:end], report,
                                       f"in the chunk at byte {where:,}"))
            if record is not None:
                yield record
        elif op == Opcode.SCHEMA:
            record = _parse(Schema, records[start:end], report,
                            f"in the chunk at byte {where:,}")
            if record is not None:
                yield record
        elif op == 0:  # not a record: the rest of the chunk is garbage
            if not definitions_only:
                report.bad_records += 1
                report.note(f"chunk at byte {where:,}: damaged records")
            break
        p = end


def _chunk(body, cut: bool, st: _State, where: int) -> Iterator[Any]:
    report = st.report

    def bad(why: str) -> None:
        report.bad_chunks += 1
        report.note(f"chunk at byte {where:,} skipped ({why})")

    if len(body) < _CHUNK_HEAD.size:
        if not cut:
            bad("too short for a chunk header")
        return
    start, end, usize, crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    p = _CHUNK_HEAD.size + clen
    if len(body) < p + 8:
        if not cut:
            bad("damaged chunk header")
        return
    compression = bytes(body[_CHUNK_HEAD.size:p]).decode("utf-8", "replace")
    dlen = _U64.unpack_from(body, p)[0]
    if not cut and p + 8 + dlen > len(body):
        bad("its records run past the chunk record")
        return
    data = memoryview(body)[p + 8:p + 8 + dlen]
    try:
        records = _decompress(compression, data, usize, cut, st.max_chunk_bytes)
    except Exception as exc:  # a damaged chunk: skip it, keep reading
        bad(str(exc) if isinstance(exc, ChunkError) else f"{type(exc).__name__}: {exc}")
        return
    if not cut and st.validate_crc and crc and zlib.crc32(records) != crc:
        # Its messages cannot be trusted; its schemas and channels are kept (a damaged one
        # does not parse, or does not decode), or every later message on them would be lost.
        bad("CRC mismatch: its messages dropped, its schemas and channels kept")
        yield from _inner(records, cut, st, where, definitions_only=True)
        return
    report.chunks += 1
    if not cut:
        st.times(start, end)
    yield from _inner(records, cut, st, where)


def _walk(f: BinaryIO, size: int, st: _State) -> Iterator[Any]:
    report = st.report
    pos = len(MAGIC)
    in_summary = False
    chunk_overhead = _CHUNK_HEAD.size + 8 + 1024  # header, records length, compression name
    while True:
        if pos >= size:
            report.stop("the file ends without a footer")
            return
        if pos + 9 > size:
            report.stop(f"cut inside a record header at byte {pos:,}")
            return
        f.seek(pos)
        head = f.read(9)
        if len(head) < 9:
            report.stop(f"the file shrank while it was read (at byte {pos:,})")
            return
        op, length = _HEADER.unpack(head)
        body_start = pos + 9
        body_end = body_start + length
        if op == 0 or (op not in _KNOWN_OPCODES and body_end > size):
            report.stop(f"damaged record (opcode 0x{op:02x}) at byte {pos:,}")
            return
        if body_end > size:
            report.stop(f"cut inside a {Opcode(op).name.lower()} record at byte {pos:,} "
                        f"({size - body_start:,} of {length:,} bytes present)")
            if op == Opcode.CHUNK and not in_summary:
                report.cut_chunk = True
                body = f.read(min(size - body_start, st.max_chunk_bytes + chunk_overhead))
                yield from _chunk(body, True, st, pos)
            return
        if op == Opcode.FOOTER:
            report.read_bytes = body_end
            f.seek(body_end)
            if f.read(len(MAGIC)) != MAGIC:
                report.stop("the file ends inside its closing magic")
                return
            report.complete = True
            report.read_bytes = body_end + len(MAGIC)
            report.error = report.first_damage
            return
        where = f"at byte {pos:,}"
        if in_summary or op not in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL,
                                    Opcode.SCHEMA, Opcode.METADATA, Opcode.ATTACHMENT,
                                    Opcode.DATA_END):
            pass  # indexes, statistics, repeats, unknown records: nothing to read
        elif op == Opcode.CHUNK:
            if length > st.max_chunk_bytes + chunk_overhead:
                report.bad_chunks += 1
                report.note(f"chunk {where} skipped ({length:,} bytes, over the limit of "
                            f"{st.max_chunk_bytes:,})")
            else:
                yield from _chunk(f.read(length), False, st, pos)
        elif op == Opcode.DATA_END:
            in_summary = True
            report.data_end = True
        elif length > MAX_RECORD_BYTES:
            report.bad_records += 1
            report.note(f"{Opcode(op).name.lower()} record {where} skipped ({length:,} "
                        f"bytes, over the limit of {MAX_RECORD_BYTES:,})")
        elif op == Opcode.MESSAGE:  # an unchunked file
            yield from _top_message(f, length, st)
        elif op == Opcode.CHANNEL:
            record = st.channel(_parse(Channel, f.read(length), report, where))
            if record is not None:
                yield record
        elif op == Opcode.SCHEMA:
            record = _parse(Schema, f.read(length), report, where)
            if record is not None:
                yield record
        elif op == Opcode.METADATA:
            record = _parse(Metadata, f.read(length), report, where)
            if record is not None:
                yield record
        elif op == Opcode.ATTACHMENT and st.attachments:
            record = _parse(Attachment, f.read(length), report, where)
            if record is not None:
                yield record
        pos = body_end
        report.read_bytes = pos


def _top_message(f: BinaryIO, length: int, st: _State) -> Iterator[Message]:
    report = st.report
    if length < _MESSAGE_HEAD.size:
        report.bad_records += 1
        report.note(f"a message record of {length} bytes skipped")
        return
    head = f.read(_MESSAGE_HEAD.size)
    if len(head) < _MESSAGE_HEAD.size:
        report.stop("the file shrank while it was read")
        return
    cid, seq, log_time, pub = _MESSAGE_HEAD.unpack(head)
    st.counts[cid] = st.counts.get(cid, 0) + 1
    st.times(log_time, log_time)
    if cid in st.wanted:
        yield Message(channel_id=cid, sequence=seq, log_time=log_time, publish_time=pub,
                      data=f.read(length - _MESSAGE_HEAD.size))
    elif cid not in st.channels:
        report.orphan_messages += 1
