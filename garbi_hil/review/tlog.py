"""``garbi-log export --format tlog``: the logged MAVLink messages as a telemetry log.

garbi-agent logs every MAVLink message it sends and receives as JSON on
``/mavlink/out/<TYPE>`` and ``/mavlink/in/<TYPE>``: the message's fields (pymavlink's
``to_dict``) plus ``_header`` = ``{srcSystem, srcComponent, seq, msgId, signed}``. This
rebuilds each message with pymavlink (MAVLink 2, dialect ardupilotmega) with the logged
source system, component and sequence number, and writes it as a ``.tlog``: for each
message an 8-byte big-endian timestamp in microseconds (the MCAP log time, the agent's wall
clock) followed by the packed packet. pymavlink's ``mavutil.mavlink_connection(path)``,
``mavlogdump.py``, MAVProxy and MAVExplorer read it.

What cannot be kept: a message that was signed on the link is written unsigned (the key is
not in the log), and MAVLink 2 drops trailing zero bytes of a payload as any sender does. A
record that does not make a message (another dialect's message ID, a missing or mistyped
field, an ID out of range) is skipped and counted.
"""

from __future__ import annotations

import inspect
import os
import struct
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported (docs/field-notes.md)
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from garbi_hil.cli_common import CommandError
from garbi_hil.contract import log_topics as topics
from garbi_hil.errors import GarbiError
from garbi_hil.io.atomic import atomic_save
from garbi_hil.review.fields import integer, record  # noqa: E402
from garbi_hil.review.reader import ReviewLog, iter_messages  # noqa: E402

TOPICS = (topics.MAVLINK_IN_PREFIX + "*", topics.MAVLINK_OUT_PREFIX + "*")
_PREFIXES = (topics.MAVLINK_IN_PREFIX, topics.MAVLINK_OUT_PREFIX)
_TIMESTAMP = struct.Struct(">Q")
_FLOATS = {"float", "double"}


class NotAMessage(GarbiError, ValueError):
    """A logged record that does not rebuild into a MAVLink message."""


@dataclass
class TlogResult:
    path: Path
    written: int = 0
    skipped: int = 0
    signed: int = 0
    """Messages that were signed on the link (written unsigned)."""
    types: Counter = field(default_factory=Counter)
    """Message type -> number written."""


def _parameters(cls) -> dict[str, bool]:
    """Constructor fields of a message class -> whether they have a default (extensions)."""
    cached = getattr(cls, "_garbi_parameters", None)
    if cached is None:
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        cached = {p.name: p.default is not inspect.Parameter.empty for p in params}
        cls._garbi_parameters = cached
    return cached


def _scalar(value: Any, ftype: str, name: str) -> Any:
    if ftype in _FLOATS:
        if value is None:  # the agent logs NaN as null
            return float("nan")
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise NotAMessage(f"{name} is not a number")
    if isinstance(value, int) and not isinstance(value, bool):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    raise NotAMessage(f"{name} is not an integer")


def _value(value: Any, ftype: str, length: int, name: str) -> Any:
    if ftype == "char":
        if isinstance(value, str):
            return value.encode("utf-8", "replace")
        if isinstance(value, list) and all(isinstance(v, int) and 0 <= v < 256 for v in value):
            return bytes(value)
        raise NotAMessage(f"{name} is not text")
    if length:
        if not isinstance(value, list) or len(value) > length:
            raise NotAMessage(f"{name} is not an array of at most {length}")
        items = [_scalar(v, ftype, name) for v in value]
        return items + [0.0 if ftype in _FLOATS else 0] * (length - len(items))
    return _scalar(value, ftype, name)


def packet(mav, data: Any) -> tuple[bytes, str, bool]:
    """The MAVLink 2 packet of one logged message record: (bytes, type name, was signed).
    NotAMessage if the record does not make one."""
    data = record(data)
    header = record(data.get("_header"))
    msg_id = integer(header.get("msgId"))
    cls = mavlink.mavlink_map.get(msg_id) if msg_id is not None else None
    if cls is None:
        raise NotAMessage(f"message ID {header.get('msgId')!r} is not in the dialect")
    ids = [integer(header.get(k)) for k in ("srcSystem", "srcComponent", "seq")]
    if any(v is None or not 0 <= v <= 255 for v in ids):
        raise NotAMessage("source system, component or sequence out of range")
    kwargs = {}
    optional = _parameters(cls)
    # fieldtypes follow fieldnames (declaration order); array_lengths follow the wire order
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = lengths[name]
        if name not in data:
            if optional.get(name):
                continue  # an extension field the sender did not have
            raise NotAMessage(f"field {name} missing")
        kwargs[name] = _value(data[name], ftype, length, name)
    try:
        msg = cls(**kwargs)
        mav.srcSystem, mav.srcComponent, mav.seq = ids
        buf = msg.pack(mav)
    except (struct.error, TypeError, ValueError, OverflowError, IndexError) as exc:
        raise NotAMessage(f"does not pack ({exc})") from exc
    return buf, cls.msgname, bool(header.get("signed"))


def export_tlog(path: str | os.PathLike, out_dir: str | os.PathLike,
                topics: Iterable[str] | None = None,
                log: ReviewLog | None = None) -> TlogResult:
    """Write ``out_dir/<log name>.tlog`` with every logged MAVLink message (of ``topics``,
    default both directions), in log order."""
    path, out_dir = Path(path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = TlogResult(out_dir / f"{path.stem or 'dive'}.tlog")
    mav = mavlink.MAVLink(None)
    with atomic_save(result.path, durable=False) as out:
        for m in iter_messages(path, topics if topics is not None else TOPICS, log):
            if not m.topic.startswith(_PREFIXES):
                continue
            try:
                buf, name, signed = packet(mav, m.data)
            except NotAMessage:
                result.skipped += 1
                continue
            out.write(_TIMESTAMP.pack(m.log_time_ns // 1000) + buf)
            result.written += 1
            result.signed += signed
            result.types[name] += 1
        if not result.written:  # leaves no empty .tlog behind
            what = f" ({result.skipped} records that are not MAVLink messages)" \
                if result.skipped else ""
            raise CommandError(f"{path}: no MAVLink messages to export{what}")
    return result
