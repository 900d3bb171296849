"""MAVLink messages as JSON, the way BlueOS carries them on Zenoh (``mavlink/out``, ``mavlink/in``).

The form is the Rust ``mavlink`` crate's serde form, as BlueOS's ``mavlink-server``,
mavlink2rest and Cockpit use it::

    {"header": {"system_id": 1, "component_id": 1, "sequence": 7, "message_id": 0},
     "message": {"type": "HEARTBEAT", "custom_mode": 19,
                 "mavtype": {"type": "MAV_TYPE_SUBMARINE"}, ...}}

* the message's name is ``message.type``, so a field named ``type`` is renamed ``mavtype``;
* an enum field is ``{"type": "NAME"}``;
* a bit mask field is ``"A | B"`` (newer crates; ``""`` when empty, unknown bits as hex), or
  ``{"bits": 81}`` (older crates, mavlink2rest's examples): both are read, the first is
  written;
* a char array is a string (older crates wrote an array of one-character strings: read too);
  other arrays are JSON arrays of their full length; 64-bit integers are plain numbers;
* ``header.sequence`` and ``header.message_id`` may be missing on input; MAVLink 2 extension
  fields may be missing too (they default to zero, as in the crate).

Written from the crate's serde tests and mavlink-server's Zenoh driver, with pymavlink's
message tables (``fieldenums_by_name``, ``fielddisplays_by_name``, ``array_lengths``) as the
one source of field names, types and enums. Where the crate would fail on a value it cannot
name (an enum value outside the dialect) the number is written as it is; it is read back.

:func:`parse` is written for hostile input: the size is checked before decoding, every field
for its type and range, and anything else raises :class:`MavlinkJsonError` whose ``reason``
is one of :data:`REASONS` (a counter's name). :func:`parse` then :func:`to_json` of a message
gives the same message.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2

MAX_JSON_BYTES = 64 * 1024
"""The largest message (FILE_TRANSFER_PROTOCOL: 251 payload bytes) is about 1.3 kB of JSON."""
REASONS = ("too_large", "not_json", "not_mavlink", "unknown_type", "bad_field")
"""Why an input was refused: more than :data:`MAX_JSON_BYTES`; not UTF-8 JSON; not a
``{"header", "message"}`` object with a valid header; a message name the dialect lacks; a
field missing, unknown, of the wrong type or out of range."""

_INT_RANGES = {
    "int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1),
    "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
    "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1),
    "uint8_t_mavlink_version": (0, 2**8 - 1),
}
_FLOATS = ("float", "double")
_RENAMED = {"type": "mavtype"}
"""pymavlink field name -> the crate's (``type`` is a Rust keyword)."""


class MavlinkJsonError(ValueError):
    """A JSON input that is not a MAVLink message; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason.replace('_', ' ')}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Header:
    system_id: int
    component_id: int
    sequence: int


@dataclass(frozen=True)
class _Field:
    name: str
    """pymavlink's name."""
    key: str
    """The JSON key."""
    wire: str
    """The MAVLink type: uint8_t, float, char, ..."""
    length: int
    """Array length; 0 for a scalar."""
    enum: str | None
    bitmask: bool
    extension: bool


# ----------------------------------------------------------------------------- tables
@lru_cache(maxsize=1)
def _classes_by_name() -> dict[str, type]:
    return {cls.msgname: cls for cls in m.mavlink_map.values()}


def _crc_extra(cls, base: list[str], types: dict[str, str], lengths: dict[str, int]) -> int:
    """The CRC_EXTRA seed of ``cls`` if ``base`` (wire order) were its base fields."""
    crc = adapter.x25crc((cls.msgname + " ").encode())
    for name in base:
        wire = "uint8_t" if types[name] == "uint8_t_mavlink_version" else types[name]
        crc.accumulate((wire + " ").encode())
        crc.accumulate((name + " ").encode())
        if lengths[name]:
            crc.accumulate(bytes([lengths[name]]))
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


@cache
def _fields(cls) -> tuple[_Field, ...]:
    """The fields of a message class, in pymavlink's constructor order.

    pymavlink does not mark MAVLink 2 extension fields; they are the tail of the wire
    order that CRC_EXTRA does not cover, so the split is the one whose seed matches."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    ordered = list(cls.ordered_fieldnames)
    n_base = len(ordered)
    for k in range(len(ordered), 0, -1):
        if ordered[k:] != list(cls.fieldnames[len(cls.fieldnames) - (len(ordered) - k):]):
            break
        if _crc_extra(cls, ordered[:k], types, lengths) == cls.crc_extra:
            n_base = k
            break
    extensions = set(ordered[n_base:])
    enums = getattr(cls, "fieldenums_by_name", {})
    displays = getattr(cls, "fielddisplays_by_name", {})
    return tuple(_Field(name, _RENAMED.get(name, name), types[name], lengths[name],
                        enums.get(name), displays.get(name) == "bitmask" and name in enums,
                        name in extensions)
                 for name in cls.fieldnames)


@cache
def _enum_names(enum: str) -> tuple[dict[int, str], dict[str, int]]:
    entries = m.enums.get(enum, {})
    by_value = {v: e.name for v, e in entries.items() if not e.name.endswith("_ENUM_END")}
    return by_value, {name: v for v, name in by_value.items()}


@cache
def _flags(enum: str) -> tuple[tuple[int, str], ...]:
    """The single-bit values of a bit-mask enum, lowest first, with their names."""
    by_value, _ = _enum_names(enum)
    return tuple((bit, by_value[bit]) for bit in sorted(by_value)
                 if bit > 0 and bit & (bit - 1) == 0)


# ----------------------------------------------------------------------------- writing
def to_json(msg) -> dict[str, Any]:
    """The JSON form of a packed or parsed pymavlink message (its header included)."""
    cls = type(msg)
    body: dict[str, Any] = {"type": msg.get_type()}
    for f in _fields(cls):
        body[f.key] = _write_value(f, getattr(msg, f.name))
    return {"header": {"system_id": msg.get_srcSystem(), "component_id": msg.get_srcComponent(),
                       "sequence": msg.get_seq(), "message_id": msg.get_msgId()},
            "message": body}


def dumps(msg) -> bytes:
    """:func:`to_json` as compact UTF-8 (non-finite floats as ``null``, as serde_json)."""
    return json.dumps(to_json(msg), separators=(",", ":"), allow_nan=False).encode()


def _write_value(f: _Field, value: Any) -> Any:
    if f.wire == "char":
        if isinstance(value, bytes):
            value = value.decode("ascii", "replace")
        text = str(value).split("\0", 1)[0]
        return text if f.length else (ord(text) if text else 0)
    if f.length:
        return [_write_scalar(f, v) for v in value]
    return _write_scalar(f, value)


def _write_scalar(f: _Field, value: Any) -> Any:
    if f.wire in _FLOATS:
        value = float(value)
        return value if math.isfinite(value) else None
    value = int(value)
    if f.enum is None:
        return value
    if f.bitmask:
        return _bits_text(value, _flags(f.enum))
    name = _enum_names(f.enum)[0].get(value)
    return {"type": name} if name is not None else value


def _bits_text(value: int, flags: tuple[tuple[int, str], ...]) -> str:
    names, rest = [], value
    for bit, name in flags:
        if value & bit:
            names.append(name)
            rest &= ~bit
    if rest:
        names.append(hex(rest))  # bits the dialect does not name, as the bitflags crate
    return " | ".join(names)


# ----------------------------------------------------------------------------- reading
def parse(data: bytes | str | dict) -> tuple[Header, Any]:
    """(header, pymavlink message) from the JSON form; raises :class:`MavlinkJsonError`."""
    obj = _decode(data)
    if not isinstance(obj, dict) or not isinstance(obj.get("header"), dict) \
            or not isinstance(obj.get("message"), dict):
        raise MavlinkJsonError("not_mavlink", 'expected {"header": {...}, "message": {...}}')
    unknown_top = set(obj) - {"header", "message"}
    if unknown_top:
        raise MavlinkJsonError("not_mavlink", f"unknown keys {sorted(unknown_top)[:3]}")
    header = _header(obj["header"])
    body = obj["message"]
    name = body.get("type")
    if not isinstance(name, str):
        raise MavlinkJsonError("not_mavlink", "message.type is not a message name")
    cls = _classes_by_name().get(name)
    if cls is None:
        raise MavlinkJsonError("unknown_type", f"{name[:40]!r} is not an ardupilotmega message")
    msg_id = obj["header"].get("message_id")
    if msg_id is not None and msg_id != cls.id:
        raise MavlinkJsonError("not_mavlink", f"header.message_id {msg_id!r} is not {name}'s "
                               f"{cls.id}")
    fields = _fields(cls)
    known = {f.key for f in fields} | {"type"}
    unknown = [k for k in body if k not in known]
    if unknown:
        raise MavlinkJsonError("bad_field", f"{name} has no field {str(unknown[0])[:40]!r}")
    values = []
    for f in fields:
        if f.key not in body:
            if not f.extension:
                raise MavlinkJsonError("bad_field", f"{name}.{f.key} is missing")
            values.append(_default(f))
            continue
        try:
            values.append(_read_value(f, body[f.key]))
        except (TypeError, ValueError, OverflowError) as exc:
            raise MavlinkJsonError("bad_field", f"{name}.{f.key}: {exc}") from None
    return header, cls(*values)


def _decode(data: bytes | str | dict) -> Any:
    if isinstance(data, dict):
        return data
    size = len(data)
    if size > MAX_JSON_BYTES:
        raise MavlinkJsonError("too_large", f"{size} bytes, more than {MAX_JSON_BYTES}")
    try:
        return json.loads(data)
    except RecursionError:
        raise MavlinkJsonError("not_json", "nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise MavlinkJsonError("not_json", str(exc).splitlines()[0][:80]) from None


def _header(h: dict) -> Header:
    def byte(key: str, default: int | None) -> int:
        value = h.get(key, default)
        if value is None:
            raise MavlinkJsonError("not_mavlink", f"header.{key} is missing")
        if not _is_int(value) or not 0 <= value <= 255:
            raise MavlinkJsonError("not_mavlink", f"header.{key} {str(value)[:20]!r} is not "
                                   "an integer in [0, 255]")
        return value
    return Header(byte("system_id", None), byte("component_id", None), byte("sequence", 0))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _default(f: _Field) -> Any:
    if f.wire == "char":
        return b"" if f.length else 0
    zero = 0.0 if f.wire in _FLOATS else 0
    return [zero] * f.length if f.length else zero


def _read_value(f: _Field, value: Any) -> Any:
    if f.wire == "char":
        return _read_chars(f, value)
    if f.length:
        if not isinstance(value, list) or len(value) != f.length:
            raise ValueError(f"expected an array of {f.length}")
        return [_read_scalar(f, v) for v in value]
    return _read_scalar(f, value)


def _read_chars(f: _Field, value: Any) -> bytes | int:
    if not f.length:  # a single char: a number, as the crate writes it, or one character
        if isinstance(value, str) and len(value) == 1:
            value = ord(value)
        return _check_int(value, 0, 255)
    if isinstance(value, list):  # older crates: an array of one-character strings
        if not all((isinstance(c, str) and len(c) == 1) or _is_int(c) for c in value):
            raise ValueError("a char array holds one-character strings")
        value = "".join(c if isinstance(c, str) else chr(_check_int(c, 0, 255)) for c in value)
    if not isinstance(value, str):
        raise ValueError("expected a string")
    raw = value.encode("utf-8")
    if len(raw) > f.length:
        raise ValueError(f"longer than {f.length} bytes")
    return raw


def _read_scalar(f: _Field, value: Any) -> Any:
    if f.wire in _FLOATS:
        if value is None:
            return math.nan  # serde_json writes non-finite floats as null
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError("expected a number")
        value = float(value)
        if f.wire == "float" and math.isfinite(value):
            struct.pack("<f", value)  # OverflowError beyond float32
        return value
    low, high = _INT_RANGES[f.wire]
    if f.enum is not None:
        _, by_name = _enum_names(f.enum)
        if f.bitmask:
            value = _read_bits(value, by_name)
        elif isinstance(value, dict):
            if set(value) != {"type"} or not isinstance(value["type"], str):
                raise ValueError(f'expected {{"type": "<{f.enum} name>"}}')
            value = _named(value["type"], by_name, f.enum)
        elif isinstance(value, str):
            value = _named(value, by_name, f.enum)
    return _check_int(value, low, high)


def _named(name: str, by_name: dict[str, int], enum: str) -> int:
    if name not in by_name:
        raise ValueError(f"{name[:40]!r} is not in {enum}")
    return by_name[name]


def _read_bits(value: Any, by_name: dict[str, int]) -> Any:
    if isinstance(value, dict):  # {"bits": 81}, older crates
        if set(value) != {"bits"}:
            raise ValueError('expected "A | B" or {"bits": N}')
        return value["bits"]
    if not isinstance(value, str):
        return value
    bits = 0
    for part in (p.strip() for p in value.split("|")):
        if not part:
            if value.strip():
                raise ValueError(f"empty flag in {value[:60]!r}")
            continue
        if part in by_name:
            bits |= by_name[part]
        elif part.lower().startswith("0x"):
            bits |= int(part, 16)
        else:
            raise ValueError(f"{part[:40]!r} is not a flag")
    return bits


def _check_int(value: Any, low: int, high: int) -> int:
    if not _is_int(value):
        raise ValueError(f"expected an integer, got {str(value)[:20]!r}")
    if not low <= value <= high:
        shown = value if value.bit_length() <= 64 else "a number"  # no huge decimal text
        raise ValueError(f"{shown} is outside [{low}, {high}]")
    return value


def pack(header: Header, msg) -> bytes:
    """``msg`` as one MAVLink 2 frame from ``header``'s system, component and sequence
    (unsigned: a JSON message carries no signature)."""
    try:
        return adapter.pack_as(msg, header.system_id, header.component_id, header.sequence)
    except (struct.error, TypeError, ValueError, OverflowError) as exc:
        raise MavlinkJsonError("bad_field", f"{msg.get_type()}: {exc}") from None
