"""``garbi-log export``: one CSV per topic.

Every row starts with ``log_time_ns`` (the agent's wall clock), ``t_s`` (seconds since the
first exported message), ``publish_time_ns`` (simulated time where the agent had it) and
``sequence``. Then the message's fields, flattened:

* JSON: nested objects become dotted columns (``robot.x_m``), lists become indexed
  columns (``theta.0`` ... ``theta.30``); strings stay strings (``detail`` is itself JSON).
* protobuf (Foxglove schemas): the same, by field name (``pose.position.x``); a
  ``google.protobuf.Timestamp`` becomes one integer column in ns (``timestamp_ns``);
  ``bytes`` fields (the JPEG of ``/camera/image``) are not written, only their length
  (``data_bytes``).

A topic has at most ``MAX_COLUMNS`` (1,000) columns: a foreign or hostile log with a new
key in every record would otherwise make a table as wide as the log is long. Past the cap,
each row's fields that have no column go into the last column, ``extra_fields``, as one JSON
object (flattened name -> value), and the export says how many values went there.

Rows are streamed to disk as they are read, so a one-hour log needs little memory. A field
that first appears late in a topic gets its column all the same (earlier rows leave it
empty). Each CSV is written atomically; a FIFO or device node where a CSV would go is
refused, never written into.

``--format parquet`` (``parquet.py``) writes the same tables, rows and columns as typed
Parquet files. Given a folder (a season of dives, a fleet), every ``*.mcap`` below it goes
into the same one file per topic, each row with ``dive`` (the log's path in the folder,
without ``.mcap``) and ``vehicle`` (the agent's ``--vehicle-id``) after the leading
columns, and ``t_s`` counted from each dive's own first message.

``export_tlog`` (``--format tlog``, in ``tlog.py``) writes the MAVLink messages instead, as
a ``.tlog`` that pymavlink, MAVProxy and mavlogdump read.
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import re
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from google.protobuf.message import Message as ProtoMessage

from garbi_hil.io.atomic import atomic_save
from garbi_hil.review.columns import TopicColumns
from garbi_hil.review.reader import ReviewLog, iter_messages

MAX_LIST_COLUMNS = 256
"""Longer lists are written as one JSON-ish column instead of one column per item."""
MAX_DEPTH = 32
"""Deeper nesting is written as one column (no real record comes close)."""
MAX_NAME = 200
"""Longest CSV file name (file systems stop at 255 bytes)."""
SPILL_ROWS = 2000
"""Rows of a topic kept in memory before they go to its temporary file."""


def csv_name(topic: str) -> str:
    """``/mavlink/in/HEARTBEAT`` -> ``mavlink.in.HEARTBEAT.csv`` (a very long topic name is
    shortened, with a hash of the whole name to keep it apart)."""
    name = topic.strip("/").replace("/", ".") or "root"
    name = re.sub(r"[^A-Za-z0-9._-]", "_", name)
    if len(name) > MAX_NAME:
        digest = hashlib.sha256(topic.encode("utf-8", "surrogatepass")).hexdigest()[:12]
        name = f"{name[:MAX_NAME - 13]}-{digest}"
    return name + ".csv"


def flatten(value: Any, prefix: str, out: dict[str, Any], depth: int = 0) -> None:
    if depth > MAX_DEPTH:  # deeper than any real record: one column holding the rest
        out[prefix] = repr(value)[:10_000]
        return
    if isinstance(value, ProtoMessage):
        if value.DESCRIPTOR.full_name == "google.protobuf.Timestamp":
            out[f"{prefix}_ns"] = value.seconds * 1_000_000_000 + value.nanos
            return
        for field in value.DESCRIPTOR.fields:
            flatten(getattr(value, field.name), f"{prefix}.{field.name}" if prefix
                    else field.name, out, depth + 1)
    elif isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), out, depth + 1)
    elif isinstance(value, bytes | bytearray | memoryview):
        out[f"{prefix}_bytes"] = len(value)
    elif isinstance(value, str | bool | int) or value is None:
        out[prefix] = value  # None: an empty CSV cell, a Parquet null
    elif isinstance(value, float):
        out[prefix] = value if math.isfinite(value) else None
    else:  # lists, tuples, repeated protobuf fields
        items = list(value)
        if len(items) > MAX_LIST_COLUMNS:
            out[prefix] = repr(items)
            return
        for i, item in enumerate(items):
            flatten(item, f"{prefix}.{i}" if prefix else str(i), out, depth + 1)


class TopicCsv:
    """One topic's CSV: rows are kept (in memory, then in an anonymous temporary file once
    there are many), and the file is written at close with the header first (all columns,
    including those that appeared late), atomically (``io.atomic.atomic_save``)."""

    def __init__(self, path: Path):
        self.path = path
        self.layout = TopicColumns()
        self.columns = self.layout.names
        self.rows = 0
        self._pending: list[list[Any]] = []
        self._body = None  # tempfile.TemporaryFile once the rows are many

    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(self.layout.values(row, ""))
        self.rows += 1
        if len(self._pending) >= SPILL_ROWS:
            self._spill()

    def _spill(self) -> None:
        if self._body is None:  # no name: nothing is left behind if the process dies
            self._body = tempfile.TemporaryFile("w+", newline="", encoding="utf-8",
                                                errors="backslashreplace",
                                                dir=self.path.parent)
        csv.writer(self._body).writerows(self._pending)
        self._pending = []

    def _all_rows(self) -> Iterator[list[Any]]:
        if self._body is not None:
            self._body.seek(0)
            yield from csv.reader(self._body)
        yield from self._pending

    def close(self) -> None:
        width = len(self.columns)
        try:
            with atomic_save(self.path, "w", durable=False, newline="", encoding="utf-8",
                             errors="backslashreplace") as out:
                writer = csv.writer(out)
                writer.writerow(self.columns)
                for values in self._all_rows():
                    writer.writerow(values + [""] * (width - len(values)))
        finally:
            self.discard()

    def discard(self) -> None:
        if self._body is not None:
            self._body.close()
            self._body = None
        self._pending = []


def table_name(topic: str, ext: str) -> str:
    """``csv_name`` with another extension."""
    return csv_name(topic)[:-4] + ext


def find_logs(folder: str | os.PathLike) -> list[tuple[Path, str]]:
    """Every ``*.mcap`` below ``folder``, with its ``dive`` name (path in the folder
    without ``.mcap``)."""
    folder = Path(folder)
    return [(p, p.relative_to(folder).with_suffix("").as_posix())
            for p in sorted(folder.rglob("*.mcap")) if p.is_file()]


def export_csv(path: str | os.PathLike, out_dir: str | os.PathLike,
               topics: Iterable[str] | None = None,
               log: ReviewLog | None = None) -> list[tuple[Path, int, int]]:
    """Write one CSV per topic into ``out_dir``; returns (path, rows, columns) for each."""
    return export_tables([(Path(path), None, log)], out_dir, topics, "csv")


def export_tables(dives: list[tuple[Path, str | None, ReviewLog | None]],
                  out_dir: str | os.PathLike, topics: Iterable[str] | None = None,
                  fmt: str = "csv", on_unreadable=None,
                  on_capped=None) -> list[tuple[Path, int, int]]:
    """One table per topic (``fmt`` ``csv`` or ``parquet``) in ``out_dir`` from the dive
    logs ``dives``: (path, dive name, log). A dive name (not None) adds the ``dive`` and
    ``vehicle`` columns. ``on_unreadable(path, error, partly_read)``, if given, is told of
    a log that cannot be read (missing, not MCAP, or an I/O error part way: the rows read
    before it stay) and the others go on; without it the error is raised.
    ``on_capped(topic, path, values, rows)``, if given, is told of a table that reached
    ``MAX_COLUMNS``: ``values`` values in ``rows`` rows are in its ``EXTRA`` column. Returns
    (path, rows, columns) for each table written."""
    from garbi_hil.review.mcap_records import LogError

    if fmt == "parquet":
        from garbi_hil.review.parquet import TopicParquet as Table
        ext = ".parquet"
    elif fmt == "csv":
        Table, ext = TopicCsv, ".csv"
    else:
        raise ValueError(f"unknown table format {fmt!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, Any] = {}
    taken: set[str] = set()
    topics = list(topics) if topics is not None else None
    try:
        for path, dive, log in dives:
            log = log if log is not None else ReviewLog(path=path)
            t0: int | None = None
            vehicle: str | None = None
            try:
                for m in iter_messages(path, topics, log):
                    if t0 is None:
                        t0 = m.log_time_ns
                        # the agent writes its metadata before its first message
                        vehicle = log.agent_meta_dict("config").get("vehicle_id")
                        vehicle = vehicle if isinstance(vehicle, str) else None
                    row: dict[str, Any] = {"log_time_ns": m.log_time_ns,
                                           "t_s": round((m.log_time_ns - t0) / 1e9, 9),
                                           "publish_time_ns": m.publish_time_ns,
                                           "sequence": m.sequence}
                    if dive is not None:
                        row["dive"], row["vehicle"] = dive, vehicle
                    data = m.data
                    if isinstance(data, dict | ProtoMessage):
                        flatten(data, "", row)
                    else:
                        flatten(data, "value", row)
                    target = files.get(m.topic)
                    if target is None:
                        name = table_name(m.topic, ext)
                        n = 2
                        while name in taken:  # two topics that map to the same file name
                            name = f"{table_name(m.topic, '')}-{n}{ext}"
                            n += 1
                        taken.add(name)
                        target = files[m.topic] = Table(out_dir / name)
                    target.add(row)
            except LogError as exc:  # cannot be opened; rarely, a read error part way
                if on_unreadable is None:
                    raise
                on_unreadable(path, exc, t0 is not None)
        written = []
        for topic in sorted(files):
            f = files[topic]
            f.close()
            written.append((f.path, f.rows, len(f.columns)))
            if f.layout.extra_values and on_capped is not None:
                on_capped(topic, f.path, f.layout.extra_values, f.layout.extra_rows)
    finally:
        for f in files.values():
            f.discard()
    return written
