"""The dive log writer: MCAP, chunked, zstd-compressed, crash-safe.

Messages go into MCAP chunks compressed with zstd. The open chunk lives in memory until it is
closed, and only ``finish`` writes the index and footer (mcap#1220), so a killed process
would lose the open chunk. The writer therefore closes the chunk and hands it to the
operating system at least every ``flush_interval_s`` (default 0.5 s) and whenever it reaches
``chunk_size`` bytes. After a SIGKILL everything logged up to ``flush_interval_s`` before
the kill is in the file.

Protobuf channels use the Foxglove schemas (``foxglove.CompressedImage``,
``foxglove.PoseInFrame``...), so Foxglove shows video and poses. Every other channel is JSON
with a JSON Schema, which Foxglove plots.

Two kinds of trouble are handled here rather than by every caller:

* A record time that is not an integer in [0, 2^63) would make the mcap writer fail half-way
  through a record and corrupt the open chunk. Such a time is replaced by the writer's own
  clock and counted in ``bad_times``.
* A failing disk (full, quota, a file size limit) raises :class:`LogWriteError` once; from
  then on the writer is ``failed`` and drops every record, counting them in ``dropped``,
  so the caller can still leave the vehicle safe without the log raising again.

The reader is ``garbi_hil.review.reader`` (``read_dive_log``, ``read_log``).
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from garbi_hil.contract.log_topics import encode_record, json_schema_for
from garbi_hil.errors import GarbiError
from garbi_hil.validation import finite

PROFILE = ""  # no ROS profile: protobuf + JSON channels
LIBRARY = "garbi-hil dive_log"
MAX_LOG_TIME_NS = 2**63
"""MCAP stores times as unsigned 64-bit; the readers in use take them as signed."""


class LogWriteError(GarbiError, OSError):
    """Writing the dive log failed (disk full, file too large, I/O error)."""


def valid_time(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and \
        0 <= value < MAX_LOG_TIME_NS


class DiveLogWriter:
    """One MCAP file. Not thread-safe: call it from the thread that runs the dive."""

    def __init__(self, path: str | os.PathLike, *, chunk_size: int = 256 * 1024,
                 flush_interval_s: float = 0.5, compression: str = "zstd",
                 time_ns=time.time_ns, monotonic=time.monotonic):
        self.path = Path(path)
        self._time_ns = time_ns
        self._monotonic = monotonic
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = defaultdict(int)
        self.flush_interval_s = flush_interval_s
        self._last_flush = monotonic()
        self.message_count = 0
        self.bad_times = 0
        """Record times refused (not an int in [0, 2^63)) and replaced by the writer's clock."""
        self.dropped = 0
        """Records dropped because an earlier write failed."""
        self.failed: LogWriteError | None = None
        self.finished = False
        self._guarded(self._writer.start, profile=PROFILE, library=LIBRARY)

    def _guarded(self, fn, *args, **kwargs) -> bool:
        """Run one writer operation; False (and counted) if the log has already failed."""
        if self.failed is not None:
            self.dropped += 1
            return False
        try:
            fn(*args, **kwargs)
        except OSError as exc:
            self.failed = LogWriteError(exc.errno, f"cannot write dive log {self.path}: "
                                        f"{exc.strerror or exc}")
            raise self.failed from exc
        return True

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

    def _time(self, value: Any) -> int:
        if valid_time(value):
            return value
        self.bad_times += 1
        return self._time_ns()

    # -- writing -----------------------------------------------------------------------
    def _add(self, channel_of, data: bytes, log_time_ns: Any,
             publish_time_ns: Any) -> None:
        def add() -> None:
            channel = channel_of()
            log_time = self._time(log_time_ns)
            publish_time = log_time if publish_time_ns is None else self._time(publish_time_ns)
            seq = self._sequence[channel]
            self._sequence[channel] = seq + 1
            self._writer.add_message(channel, log_time=log_time, data=data,
                                     publish_time=publish_time, sequence=seq)
            self.message_count += 1
        self._guarded(add)

    def write_json(self, topic: str, obj: dict[str, Any], log_time_ns: int | None = None,
                   publish_time_ns: int | None = None, *, schema_name: str | None = None,
                   schema: dict[str, Any] | None = None) -> None:
        """Log a JSON object. The first message on a topic fixes its JSON Schema."""
        if self.failed is not None:
            self.dropped += 1
            return
        data = encode_record(obj)

        def channel() -> int:
            known = self._channels.get(topic)
            return known if known is not None else self._json_channel(
                topic, finite(obj), schema_name, schema)
        self._add(channel, data, self._time_ns() if log_time_ns is None else log_time_ns,
                  publish_time_ns)

    def write_json_bytes(self, topic: str, data: bytes, example: dict[str, Any],
                         log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Log already-encoded JSON (e.g. a payload received from the vehicle) as is."""
        def channel() -> int:
            known = self._channels.get(topic)
            return known if known is not None else self._json_channel(
                topic, finite(example), None, None)
        self._add(channel, data, log_time_ns, publish_time_ns)

    def write_proto(self, topic: str, message: Any, log_time_ns: int | None = None,
                    publish_time_ns: int | None = None) -> None:
        if self.failed is not None:
            self.dropped += 1
            return
        self._add(lambda: self._proto_channel(topic, message), message.SerializeToString(),
                  self._time_ns() if log_time_ns is None else log_time_ns, publish_time_ns)

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        record = {k: v if isinstance(v, str) else json.dumps(finite(v))
                  for k, v in data.items()}
        if self._guarded(self._writer.add_metadata, name, record):
            self._guarded(self._file.flush)

    def maybe_flush(self, now_monotonic: float | None = None) -> bool:
        """Close the open chunk if it is older than ``flush_interval_s``. Cheap to call often."""
        now = self._monotonic() if now_monotonic is None else now_monotonic
        if now - self._last_flush < self.flush_interval_s:
            return False
        self.flush()
        self._last_flush = now
        return True

    def flush(self) -> None:
        # closes the chunk and flushes the Python buffer to the OS
        self._guarded(self._writer.flush)

    def finish(self) -> None:
        """Write the index and footer and close the file. Safe to call twice. After a
        failed write it only closes the file, as far as the disk lets it."""
        if self.finished:
            return
        self.finished = True
        try:
            if self.failed is None:
                self._guarded(self._writer.finish)
                self._guarded(self._file.flush)
                self._guarded(os.fsync, self._file.fileno())
        finally:
            try:
                self._file.close()
            except OSError:  # the buffer could not be written out: the failure is known
                pass
