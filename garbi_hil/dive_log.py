"""MCAP dive logs: chunked, zstd-compressed, crash-safe; and a reader that survives a crash.

Writing (``DiveLogWriter``)
    Messages go into MCAP chunks compressed with zstd. The open chunk lives in memory until
    it is closed, and only ``finish`` writes the index and footer (mcap#1220), so a killed
    process would lose the open chunk. The writer therefore closes the chunk and hands it
    to the operating system at least every ``flush_interval_s`` (default 0.5 s) and
    whenever it reaches ``chunk_size`` bytes. After a SIGKILL everything logged up to
    ``flush_interval_s`` before the kill is in the file.

    Protobuf channels use the Foxglove schemas (``foxglove.CompressedImage``,
    ``foxglove.PoseInFrame``...), so Foxglove shows video and poses. Every other channel is
    JSON with a JSON Schema, which Foxglove plots.

Reading (``read_dive_log``)
    Reads records front to back with ``mcap.stream_reader.StreamReader``, which needs no
    footer or index, decodes every message, and stops cleanly at a truncated tail. It works
    on finished files and on files cut short by a crash; ``DiveLog.complete`` says which.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

PROFILE = ""  # no ROS profile: protobuf + JSON channels
LIBRARY = "garbi-hil dive_log"


def _finite(obj: Any) -> Any:
    """JSON has no NaN/inf: map them to null, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def json_schema_for(example: dict[str, Any], title: str) -> dict[str, Any]:
    """A JSON Schema describing the shape of ``example`` (types of its top-level fields)."""

    def kind(value: Any) -> dict[str, Any]:
        if isinstance(value, bool):
            return {"type": "boolean"}
        if isinstance(value, int):
            return {"type": "integer"}
        if isinstance(value, float):
            return {"type": ["number", "null"]}
        if isinstance(value, str):
            return {"type": "string"}
        if isinstance(value, list | tuple):
            items = kind(value[0]) if value else {}
            return {"type": "array", "items": items}
        if isinstance(value, dict):
            return {"type": "object", "properties": {k: kind(v) for k, v in value.items()}}
        return {}

    schema = kind(example)
    schema["title"] = title
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


class DiveLogWriter:
    """One MCAP file. Not thread-safe: call it from the thread that runs the dive."""

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = 256 * 1024,
                 flush_interval_s: float = 0.5, compression: str = "zstd"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = defaultdict(int)
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.message_count = 0
        self.finished = False

    # -- registration ------------------------------------------------------------------
    def _json_channel(self, topic: str, example: dict[str, Any], schema_name: str | None,
                      schema: dict[str, Any] | None) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        name = schema_name or topic.strip("/").replace("/", ".")
        schema_id = self._schemas.get(name)
        if schema_id is None:
            body = schema or json_schema_for(example, name)
            schema_id = self._writer.register_schema(name, "jsonschema",
                                                     json.dumps(body).encode())
            self._schemas[name] = schema_id
        channel = self._writer.register_channel(topic, "json", schema_id)
        self._channels[topic] = channel
        return channel

    def _proto_channel(self, topic: str, message: Any) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        name = message.DESCRIPTOR.full_name
        schema_id = self._schemas.get(name)
        if schema_id is None:
            fds = build_file_descriptor_set(type(message))
            schema_id = self._writer.register_schema(name, "protobuf", fds.SerializeToString())
            self._schemas[name] = schema_id
        channel = self._writer.register_channel(topic, "protobuf", schema_id)
        self._channels[topic] = channel
        return channel

    # -- writing -----------------------------------------------------------------------
    def _add(self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int | None):
        seq = self._sequence[channel]
        self._sequence[channel] = seq + 1
        self._writer.add_message(channel, log_time=int(log_time_ns), data=data,
                                 publish_time=int(publish_time_ns if publish_time_ns is not None
                                                  else log_time_ns), sequence=seq)
        self.message_count += 1

    def write_json(self, topic: str, obj: dict[str, Any], log_time_ns: int | None = None,
                   publish_time_ns: int | None = None, *, schema_name: str | None = None,
                   schema: dict[str, Any] | None = None) -> None:
        """Log a JSON object. The first message on a topic fixes its JSON Schema."""
        try:  # fast path: nothing to sanitise
            data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        except ValueError:
            obj = _finite(obj)
            data = json.dumps(obj, separators=(",", ":")).encode()
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._json_channel(topic, _finite(obj), schema_name, schema)
        self._add(channel, data, time.time_ns() if log_time_ns is None else log_time_ns,
                  publish_time_ns)

    def write_json_bytes(self, topic: str, data: bytes, example: dict[str, Any],
                         log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Log already-encoded JSON (e.g. a payload received from the vehicle) as is."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._json_channel(topic, _finite(example), None, None)
        self._add(channel, data, log_time_ns, publish_time_ns)

    def write_proto(self, topic: str, message: Any, log_time_ns: int | None = None,
                    publish_time_ns: int | None = None) -> None:
        channel = self._proto_channel(topic, message)
        self._add(channel, message.SerializeToString(),
                  time.time_ns() if log_time_ns is None else log_time_ns, publish_time_ns)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(_finite(v))
                                         for k, v in data.items()})
        self._file.flush()

    def maybe_flush(self, now_monotonic: float | None = None) -> bool:
        """Close the open chunk if it is older than ``flush_interval_s``. Cheap to call often."""
        now = time.monotonic() if now_monotonic is None else now_monotonic
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        self._last_flush = now
        return True

    def flush(self) -> None:
        self._writer.flush()  # closes the chunk and flushes the Python buffer to the OS

    def finish(self) -> None:
        """Write the index and footer and close the file. Safe to call twice."""
        if self.finished:
            return
        self.finished = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


# ---------------------------------------------------------------------------------------
# Reading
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
    """Why reading stopped early (a truncated tail after a crash), or None."""
    undecodable: int = 0
    """Messages whose bytes did not decode with their channel's schema."""

    @property
    def topics(self) -> set[str]:
        return {m.topic for m in self.messages}

    def on(self, topic: str) -> list[LoggedMessage]:
        return [m for m in self.messages if m.topic == topic]

    def data(self, topic: str) -> list[Any]:
        return [m.data for m in self.messages if m.topic == topic]

    def meta_json(self, name: str, key: str) -> Any:
        return json.loads(self.metadata[name][key])


def read_dive_log(path: str | os.PathLike) -> DiveLog:
    """Decode every message of a dive log, finished or truncated by a crash.

    Never raises on a damaged tail: reading stops at the first record that cannot be read,
    ``error`` says why, and everything before it is returned."""
    path = Path(path)
    log = DiveLog(path=path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    protobuf = DecoderFactory()
    with open(path, "rb") as handle:
        reader = StreamReader(handle, record_size_limit=1 << 30)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    schema = schemas.get(record.schema_id)
                    log.channels[record.topic] = schema.name if schema else ""
                elif isinstance(record, Message):
                    log_message(log, record, channels, schemas, decoders, protobuf)
                elif isinstance(record, Metadata):
                    log.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    log.complete = True
        except Exception as exc:  # a truncated or damaged tail: keep what was read
            log.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return log


def log_message(log: DiveLog, record: Message, channels: dict[int, Channel],
                schemas: dict[int, Schema], decoders: dict[int, Any],
                protobuf: DecoderFactory) -> None:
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
                decoder = protobuf.decoder_for("protobuf", schema)
                decoders[channel.id] = decoder
            data = decoder(record.data)
        else:
            data = bytes(record.data)
    except Exception:
        log.undecodable += 1
        return
    log.messages.append(LoggedMessage(channel.topic, record.log_time, record.publish_time,
                                      record.sequence, schema.name if schema else "",
                                      channel.message_encoding, data))
