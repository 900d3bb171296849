"""``garbi-log recover``: rewrite a dive log cut short by a crash into a valid MCAP file.

A killed agent leaves a file with no index and no footer (``dive_log`` keeps the loss to the
last chunk-flush interval, but ``mcap.reader.make_reader`` and tools that seek refuse the
file, mcap#1220). This reads every record that can be read (``mcap_records.iter_records``: whole
chunks, CRC-checked, plus the whole messages of a chunk the file ends in) and writes them
again with ``mcap.writer.Writer``: schemas, channels, messages with their log and publish
times and sequence numbers, metadata and attachments, then the summary section (chunk and
message indexes, statistics) and the footer. A metadata record ``garbi-log-recover`` says
where the file came from and what was lost.

The output is written with ``io.atomic.atomic_save`` (a temporary file next to it, checked
with the indexed reader, then renamed), so it never exists half written, and a FIFO or
device node at ``--out`` is refused, not replaced. The source is never modified. Damaged
chunks and records of the source are skipped and counted; everything before the first
damage that stops reading (and every whole chunk around a damaged one) is kept.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from garbi_hil.cli_common import CommandError
from garbi_hil.io.atomic import UnsafeSaveTarget, atomic_save
from garbi_hil.io.provenance import code_version
from garbi_hil.review.mcap_records import ReadReport, iter_records, open_log

CHUNK_SIZE = 1024 * 1024


def _same_file(a: Path, b: Path) -> bool:
    try:
        return b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def recover_log(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, Any]:
    """Rewrite ``src`` as a valid, indexed MCAP file ``dst``; returns what was saved."""
    src, dst = Path(src), Path(dst)
    open_log(src)[0].close()  # LogError now if it is not a readable MCAP file
    if _same_file(src, dst):
        raise CommandError(f"--out {dst} is the log itself; write the recovered file "
                           "elsewhere (the source is never modified)")
    report = ReadReport(path=src)
    counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0,
              "dropped_messages": 0}
    first_ns: int | None = None
    last_ns: int | None = None
    try:
        with atomic_save(dst, "w+b") as handle:
            writer = Writer(handle, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"garbi-log recover {code_version()}")
            schema_ids: dict[int, int] = {0: 0}
            channel_ids: dict[int, int] = {}
            for record in iter_records(src, lambda _topic: True, report, validate_crc=True,
                                       attachments=True):
                if isinstance(record, Message):
                    channel = channel_ids.get(record.channel_id)
                    if channel is None:
                        counts["dropped_messages"] += 1
                        continue
                    writer.add_message(channel, log_time=record.log_time, data=record.data,
                                       publish_time=record.publish_time,
                                       sequence=record.sequence)
                    counts["messages"] += 1
                    if first_ns is None or record.log_time < first_ns:
                        first_ns = record.log_time
                    if last_ns is None or record.log_time > last_ns:
                        last_ns = record.log_time
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data)
                        counts["schemas"] += 1
                elif isinstance(record, Channel):
                    if record.id not in channel_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding,
                            schema_ids.get(record.schema_id, 0), dict(record.metadata))
                        counts["channels"] += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
                    counts["attachments"] += 1
            lost_bytes = report.size_bytes - report.read_bytes
            writer.add_metadata("garbi-log-recover", {
                "source": str(src.resolve()), "source_size_bytes": str(report.size_bytes),
                "source_complete": str(report.complete).lower(),
                "read_bytes": str(report.read_bytes), "unread_bytes": str(lost_bytes),
                "stopped_because": report.error or "",
                "salvaged_from_cut_chunk": str(report.salvaged_messages),
                "skipped_bad_chunks": str(report.bad_chunks),
                "skipped_bad_records": str(report.bad_records),
                "recovered_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "code_version": code_version()})
            writer.finish()
            handle.flush()
            verify(handle, dst, counts["messages"])
    except UnsafeSaveTarget as exc:
        raise CommandError(f"--out {exc.strerror or exc}") from exc
    except OSError as exc:
        raise CommandError(f"cannot write {dst}: {exc.strerror or exc}") from exc
    span = (last_ns - first_ns) / 1e9 if first_ns is not None else 0.0
    return {
        "source": str(src), "out": str(dst), **counts,
        "seconds": span,
        "first_utc": _utc(first_ns), "last_utc": _utc(last_ns),
        "source_complete": report.complete,
        "source_size_bytes": report.size_bytes, "read_bytes": report.read_bytes,
        "unread_bytes": report.size_bytes - report.read_bytes,
        "stopped_because": report.error,
        "salvaged_from_cut_chunk": report.salvaged_messages,
        "skipped_bad_chunks": report.bad_chunks,
        "skipped_bad_records": report.bad_records,
        "out_size_bytes": dst.stat().st_size,
    }


def verify(handle, path: Path, messages: int) -> None:
    """The written file must open with the indexed reader and agree on the count."""
    handle.seek(0)
    summary = make_reader(handle).get_summary()
    if summary is None or summary.statistics is None:  # pragma: no cover - a bug here
        raise CommandError(f"{path}: the rewritten file has no summary section", code=1)
    if summary.statistics.message_count != messages:  # pragma: no cover - a bug here
        raise CommandError(f"{path}: rewritten file holds {summary.statistics.message_count} "
                           f"messages, expected {messages}", code=1)


def _utc(ns: int | None) -> str | None:
    if ns is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + \
        f".{(ns % 1_000_000_000) // 1_000_000:03d}Z"


def describe(result: dict[str, Any]) -> str:
    """One line for the terminal."""
    r = result
    saved = (f"{r['messages']:,} messages on {r['channels']} channels, "
             f"{r['seconds']:.1f} s of dive ({r['first_utc']} to {r['last_utc']})"
             if r["messages"] else "no messages")
    lost = f"the last {r['unread_bytes']:,} bytes ({r['stopped_because']})"
    if r["salvaged_from_cut_chunk"]:
        lost += (f", except {r['salvaged_from_cut_chunk']:,} whole messages saved from "
                 "the cut chunk")
    damage = "".join(x for x in (
        f"; {r['skipped_bad_chunks']} damaged chunks skipped" if r["skipped_bad_chunks"] else "",
        f"; {r['skipped_bad_records']} damaged records skipped"
        if r["skipped_bad_records"] else ""))
    if r["source_complete"]:
        return (f"wrote {r['out']}: {saved}; the log was already complete"
                + (damage if damage else ", nothing was lost"))
    return f"recovered {r['out']}: saved {saved}; lost {lost}{damage}"
