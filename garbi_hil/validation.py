"""Strict checks for values that come from outside (a peer's JSON, a policy file's
metadata, a Zenoh payload): one copy, shared by the contract (``contract.messages``), the
policy files (``policy_file``) and the agent's link (``agent.link``).

A bool is not an integer and a string is not a number; a float must be finite. ``get_int``,
``get_float`` and ``get_bool`` raise ``ContractError(what, why)``: ``what`` names the
message, so a counter or a log event can say which kind of input was refused."""

from __future__ import annotations

import math
from typing import Any

from garbi_hil.contract.errors import ContractError

_REQUIRED = object()


def is_int(value: Any) -> bool:
    """An integer, and not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value: Any) -> bool:
    """A finite int or float, and not a bool."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def as_bytes(data: Any) -> bytes:
    """Zenoh ``ZBytes`` (or plain bytes) as bytes; None as empty."""
    if data is None:
        return b""
    to_bytes = getattr(data, "to_bytes", None)
    return to_bytes() if to_bytes is not None else bytes(data)


def finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: they become null, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


def _missing(what: str, name: str) -> ContractError:
    return ContractError(what, f"{name} is missing")


_REQUIRED = object()


def get_int(obj: dict, name: str, what: str, lo: int, hi: int, default: Any = _REQUIRED) -> int:
    value = obj.get(name, _REQUIRED)
    if value is _REQUIRED:
        if default is _REQUIRED:
            raise _missing(what, name)
        return default
    if isinstance(value, bool) or not isinstance(value, int):
        raise ContractError(what, f"{name} must be an integer, not {type(value).__name__}")
    if not lo <= value <= hi:
        raise ContractError(what, f"{name} = {value} outside [{lo}, {hi}]")
    return value


def get_float(obj: dict, name: str, what: str, lo: float, hi: float,
              default: Any = _REQUIRED) -> float:
    value = obj.get(name, _REQUIRED)
    if value is _REQUIRED:
        if default is _REQUIRED:
            raise _missing(what, name)
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ContractError(what, f"{name} must be a number, not {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:  # an integer beyond float range
        raise ContractError(what, f"{name} is out of range") from None
    if not math.isfinite(value):
        raise ContractError(what, f"{name} must be finite")
    if not lo <= value <= hi:
        raise ContractError(what, f"{name} = {value:g} outside [{lo:g}, {hi:g}]")
    return value


def get_bool(obj: dict, name: str, what: str, default: Any = _REQUIRED) -> bool:
    value = obj.get(name, _REQUIRED)
    if value is _REQUIRED:
        if default is _REQUIRED:
            raise _missing(what, name)
        return default
    if not isinstance(value, bool):
        raise ContractError(what, f"{name} must be true or false")
    return value
