"""The one reader of dive logs (MCAP): fast, selective, and safe on any file.

``read_dive_log(path)`` decodes everything; ``read_log(path, topics)`` and
``iter_messages(path, topics)`` decode only the topics asked for (a one-hour dive is about
600 MB and three quarters of a million records, most of which a review does not need).
Both walk the MCAP records themselves (``mcap_records.iter_records``: ``struct`` over plain
reads), look only at the channel ID of each message, and build and decode (``log_message``)
only the messages of the wanted topics. Every message is counted per topic all the same.

Finished or not, damaged or hostile: the reader never needs the footer or the index, so it
reads logs cut short by a crash (``DiveLog.complete`` says whether the footer was reached);
nothing in a file makes it raise: what does not parse or decompress is skipped and counted
(``ReviewLog.report``, a ``ReadReport``), and ``LogError`` is raised only when the file
cannot be read at all (missing, not a regular file, not MCAP, an I/O error). The rules, in
full, are ``garbi_hil.review.mcap_records``'.
"""

from __future__ import annotations

import fnmatch
import json
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Metadata, Schema
from mcap_protobuf.decoder import DecoderFactory

from garbi_hil.review.mcap_records import (
    MAX_CHUNK_BYTES,
    LogError,  # noqa: F401 - read_log's documented error
    ReadReport,
    iter_records,
)

# ---------------------------------------------------------------------------------------
# What a read gives
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LoggedMessage:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    schema_name: str
    encoding: str
    data: Any
    """The decoded message: a dict for JSON channels, a protobuf message for protobuf."""


@dataclass
class DiveLog:
    path: Path
    messages: list[LoggedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)
    """topic -> schema name, for every channel seen."""
    complete: bool = False
    """The footer was reached: the file was finished, not cut short."""
    error: str | None = None
    """Why reading stopped early (a truncated tail after a crash) or what was skipped, or
    None."""
    undecodable: int = 0
    """Messages whose bytes did not decode with their channel's schema (and, when every
    topic is read, messages on a channel whose Channel record is missing)."""

    @property
    def topics(self) -> set[str]:
        return {m.topic for m in self.messages}

    def on(self, topic: str) -> list[LoggedMessage]:
        return [m for m in self.messages if m.topic == topic]

    def data(self, topic: str) -> list[Any]:
        return [m.data for m in self.messages if m.topic == topic]

    def meta_json(self, name: str, key: str) -> Any:
        return json.loads(self.metadata[name][key])


@dataclass
class ReviewLog(DiveLog):
    """A ``DiveLog`` with the selected topics decoded, plus how the read went."""

    report: ReadReport | None = None

    def agent_meta(self, key: str, default: Any = None) -> Any:
        """A JSON value of the agent's metadata record, or ``default``."""
        try:
            return self.meta_json("garbi-agent", key)
        except (KeyError, ValueError, TypeError, RecursionError):
            return default

    def agent_meta_dict(self, key: str) -> dict[str, Any]:
        """A JSON object of the agent's metadata record; {} if missing or not an object."""
        value = self.agent_meta(key, None)
        return value if isinstance(value, dict) else {}


# ---------------------------------------------------------------------------------------
# Decoding one message
# ---------------------------------------------------------------------------------------

_NO_DECODER = object()


def log_message(log: DiveLog, record: Message, channels: dict[int, Channel],
                schemas: dict[int, Schema], decoders: dict[int, Any],
                protobuf: DecoderFactory) -> None:
    """Decode ``record`` with its channel's schema and append it to ``log.messages``; count
    it in ``log.undecodable`` if that fails."""
    channel = channels.get(record.channel_id)
    if channel is None:
        log.undecodable += 1
        return
    schema = schemas.get(channel.schema_id)
    try:
        if channel.message_encoding == "json":
            data = json.loads(record.data)
        elif channel.message_encoding == "protobuf":
            decoder = decoders.get(channel.id)
            if decoder is None:
                try:
                    decoder = protobuf.decoder_for("protobuf", schema)
                except Exception:  # a malformed or missing schema: every message fails
                    decoder = _NO_DECODER
                decoders[channel.id] = decoder
            if decoder is _NO_DECODER or decoder is None:
                raise ValueError("no decoder")
            data = decoder(record.data)
        else:
            data = bytes(record.data)
    except Exception:
        log.undecodable += 1
        return
    log.messages.append(LoggedMessage(channel.topic, record.log_time, record.publish_time,
                                      record.sequence, schema.name if schema else "",
                                      channel.message_encoding, data))


# ---------------------------------------------------------------------------------------
# Which topics
# ---------------------------------------------------------------------------------------

def topic_filter(patterns: Iterable[str] | None) -> Callable[[str], bool]:
    """Exact topic names or shell patterns (``/mavlink/in/*``); None selects everything."""
    if patterns is None:
        return lambda _topic: True
    exact = {p for p in patterns if not any(c in p for c in "*?[")}
    globs = [p for p in patterns if p not in exact]
    if not globs:
        return exact.__contains__
    return lambda topic: topic in exact or any(fnmatch.fnmatchcase(topic, g) for g in globs)


# ---------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------

def iter_messages(path: str | os.PathLike, topics: Iterable[str] | None = None,
                  log: ReviewLog | None = None, *,
                  max_chunk_bytes: int = MAX_CHUNK_BYTES) -> Iterator[LoggedMessage]:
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
    holder = DiveLog(path=path)  # log_message appends to holder.messages
    try:
        for record in iter_records(path, topic_filter(topics), report,
                                   max_chunk_bytes=max_chunk_bytes):
            if isinstance(record, Message):
                log_message(holder, record, channels, schemas, decoders, protobuf)
                if holder.messages:
                    yield holder.messages.pop()
            elif isinstance(record, Channel):
                channels[record.id] = record
                decoders.pop(record.id, None)
                schema = schemas.get(record.schema_id)
                log.channels[record.topic] = schema.name if schema else ""
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                log.metadata[record.name] = dict(record.metadata)
    finally:
        log.undecodable = holder.undecodable + (report.orphan_messages if topics is None
                                                else 0)
        log.complete = report.complete
        log.error = report.error


def read_log(path: str | os.PathLike, topics: Iterable[str] | None = None, *,
             max_chunk_bytes: int = MAX_CHUNK_BYTES) -> ReviewLog:
    """Decode the messages of ``topics`` (names or shell patterns; None: all) and every
    metadata record into memory. Raises LogError only if the file cannot be read at all."""
    log = ReviewLog(path=Path(path))
    log.messages.extend(iter_messages(path, topics, log, max_chunk_bytes=max_chunk_bytes))
    return log


def read_dive_log(path: str | os.PathLike) -> ReviewLog:
    """Decode every message of a dive log, finished or truncated by a crash.

    Never raises on a damaged tail or damaged records: reading stops at the first record
    header that cannot be read, skips what does not parse, ``error`` says why, and everything
    else is returned. (Raises LogError if the file cannot be read at all.)"""
    return read_log(path, None)
