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

Rows are streamed to disk as they are read, so a one-hour log needs little memory. A field
that first appears late in a topic gets its column all the same (earlier rows leave it
empty).
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from google.protobuf.message import Message as ProtoMessage

from garbi_hil.review.reader import ReviewLog, iter_messages

LEADING = ("log_time_ns", "t_s", "publish_time_ns", "sequence")
MAX_LIST_COLUMNS = 256
"""Longer lists are written as one JSON-ish column instead of one column per item."""


def csv_name(topic: str) -> str:
    """``/mavlink/in/HEARTBEAT`` -> ``mavlink.in.HEARTBEAT.csv``."""
    name = topic.strip("/").replace("/", ".") or "root"
    return re.sub(r"[^A-Za-z0-9._-]", "_", name) + ".csv"


def flatten(value: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(value, ProtoMessage):
        if value.DESCRIPTOR.full_name == "google.protobuf.Timestamp":
            out[f"{prefix}_ns"] = value.seconds * 1_000_000_000 + value.nanos
            return
        for field in value.DESCRIPTOR.fields:
            flatten(getattr(value, field.name), f"{prefix}.{field.name}" if prefix
                    else field.name, out)
    elif isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), out)
    elif isinstance(value, bytes | bytearray | memoryview):
        out[f"{prefix}_bytes"] = len(value)
    elif isinstance(value, str | bool | int) or value is None:
        out[prefix] = "" if value is None else value
    elif isinstance(value, float):
        out[prefix] = value if math.isfinite(value) else ""
    else:  # lists, tuples, repeated protobuf fields
        items = list(value)
        if len(items) > MAX_LIST_COLUMNS:
            out[prefix] = repr(items)
            return
        for i, item in enumerate(items):
            flatten(item, f"{prefix}.{i}" if prefix else str(i), out)


class TopicCsv:
    """One topic's CSV: rows go to a body file now, the header (all columns) at close."""

    def __init__(self, path: Path):
        self.path = path
        self.body_path = path.with_name(f".{path.name}.body")
        self._body = open(self.body_path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._body)
        self.columns: list[str] = list(LEADING)
        self._index = {c: i for i, c in enumerate(self.columns)}
        self.rows = 0

    def add(self, row: dict[str, Any]) -> None:
        for key in row:
            if key not in self._index:
                self._index[key] = len(self.columns)
                self.columns.append(key)
        values = [""] * len(self.columns)
        for key, value in row.items():
            values[self._index[key]] = value
        self._writer.writerow(values)
        self.rows += 1

    def close(self) -> None:
        self._body.close()
        width = len(self.columns)
        with open(self.path, "w", newline="", encoding="utf-8") as out:
            csv.writer(out).writerow(self.columns)
            with open(self.body_path, newline="", encoding="utf-8") as body:
                writer = csv.writer(out)
                for values in csv.reader(body):
                    writer.writerow(values + [""] * (width - len(values)))
        self.body_path.unlink()

    def discard(self) -> None:
        if not self._body.closed:
            self._body.close()
        self.body_path.unlink(missing_ok=True)


def export_csv(path: str | os.PathLike, out_dir: str | os.PathLike,
               topics: Iterable[str] | None = None,
               log: ReviewLog | None = None) -> list[tuple[Path, int, int]]:
    """Write one CSV per topic into ``out_dir``; returns (path, rows, columns) for each."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = log if log is not None else ReviewLog(path=Path(path))
    files: dict[str, TopicCsv] = {}
    t0: int | None = None
    try:
        for m in iter_messages(path, topics, log):
            if t0 is None:
                t0 = m.log_time_ns
            row: dict[str, Any] = {"log_time_ns": m.log_time_ns,
                                   "t_s": round((m.log_time_ns - t0) / 1e9, 9),
                                   "publish_time_ns": m.publish_time_ns,
                                   "sequence": m.sequence}
            data = m.data
            if isinstance(data, dict | ProtoMessage):
                flatten(data, "", row)
            else:
                flatten(data, "value", row)
            target = files.get(m.topic)
            if target is None:
                name = csv_name(m.topic)
                taken = {f.path.name for f in files.values()}
                n = 2
                while name in taken:  # two topics that map to the same file name
                    name = f"{csv_name(m.topic)[:-4]}-{n}.csv"
                    n += 1
                target = files[m.topic] = TopicCsv(out_dir / name)
            target.add(row)
    except BaseException:
        for f in files.values():
            f.discard()
        raise
    written = []
    for topic in sorted(files):
        f = files[topic]
        f.close()
        written.append((f.path, f.rows, len(f.columns)))
    return written
