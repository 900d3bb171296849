"""The MAVLink parameter table: names, limits and where each value lives.

Values travel as float32 (``PARAM_VALUE.param_value``); integer parameters are sent as a
float cast of the integer (ArduPilot's convention, not byte-wise). A set value is rounded to
float32 before it is stored, so reading it back gives exactly what was sent. Read-only
parameters (the camera geometry the agent calibrates against) reject a set and answer with
their unchanged value.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


def as_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


@dataclass(frozen=True)
class ParamDef:
    name: str
    """At most 16 characters (MAVLink param_id)."""
    get: Callable[[], float]
    set: Callable[[float], None] | None
    """None for a read-only parameter."""
    minimum: float = -math.inf
    maximum: float = math.inf
    integer: bool = False
    doc: str = ""

    @property
    def param_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.integer else MAV_PARAM_TYPE_REAL32


class ParamTable:
    def __init__(self, defs: list[ParamDef]):
        names = [d.name for d in defs]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names")
        for name in names:
            if not (0 < len(name) <= 16) or not name.isascii():
                raise ValueError(f"bad parameter name {name!r}")
        self.defs = list(defs)
        self._index = {d.name: i for i, d in enumerate(self.defs)}

    def __len__(self) -> int:
        return len(self.defs)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def value(self, index: int) -> float:
        d = self.defs[index]
        v = float(d.get())
        return float(int(round(v))) if d.integer else as_float32(v)

    def set(self, name: str, value: float) -> tuple[int | None, str]:
        """Set ``name`` to ``value``. Returns (index or None if unknown, error text or "")."""
        index = self._index.get(name)
        if index is None:
            return None, f"unknown parameter {name!r}"
        d = self.defs[index]
        if d.set is None:
            return index, f"{name} is read-only"
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return index, f"{name}: value must be a finite number"
        value = float(int(round(value))) if d.integer else as_float32(float(value))
        if not d.minimum <= value <= d.maximum:
            return index, f"{name}: {value:g} outside [{d.minimum:g}, {d.maximum:g}]"
        d.set(value)
        return index, ""
