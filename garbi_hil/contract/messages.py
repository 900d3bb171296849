"""What travels on the Zenoh keys, as typed dataclasses with strict parsers.

Every ``parse`` is written for input from a peer that may be broken or hostile: any Zenoh
peer on the vehicle network can publish on these keys or answer ``sim/reset``. A parser
checks size before decoding, then every field for type (``True`` is not an integer),
finiteness and range, and raises :class:`ContractError` for anything else. Nothing it
returns can overflow a time stamp, a counter or the physics downstream.

The ``to_json`` side is what the emulator sends; ``parse(to_json(x)) == x``.
"""

from __future__ import annotations

import json
import math
import secrets
import struct
from dataclasses import dataclass
from typing import Any

from garbi_hil.contract.errors import ContractError
from garbi_hil.core import vehicle as vehicle_model
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState

# ----------------------------------------------------------------------------- limits
MAX_ATTACHMENT_BYTES = 4096
"""A frame attachment is about 130 bytes of JSON."""
MAX_JSON_BYTES = 64 * 1024
"""sim/state, sim/reset replies, thrusters and camera/info are well under 2 kB."""
MAX_JPEG_BYTES = 4 * 1024 * 1024
MIN_IMAGE_SIDE_PX = 16
MAX_IMAGE_SIDE_PX = 4096
"""Frames outside these sides are refused from the JPEG header, before any decoding: an
8000 x 8000 frame would stall control for a second, a 1 x 1 one has no geometry."""
MAX_SIM_TIME_S = 1e9
"""About 32 years of simulated time: far beyond any dive, far inside int64 nanoseconds."""
MAX_WALL_TIME_NS = 2**63 - 1
MAX_COUNTER = 2**53
"""Sequence numbers, steps and reset counts: exact in a JSON double."""
MAX_FRAME_SEQ_GAP = 1250
"""A forward jump in frame ``seq`` of more than this (100 s of frames at 12.5 Hz) is not
counted as dropped frames: it is a discontinuity (a new vehicle, or a forged frame)."""
MAX_POSITION_M = 1000.0
"""Reset positions (robot and target) must lie within this distance of the origin on each
axis; the task is played within a few metres."""
SEED_LIMIT = 2**32


# ----------------------------------------------------------------------------- helpers
def decode_json_object(data: bytes | bytearray | memoryview | None, what: str,
                       max_bytes: int = MAX_JSON_BYTES) -> dict[str, Any]:
    """A JSON object from bytes; size-checked first, nesting-safe."""
    if data is None:
        raise ContractError(what, "missing")
    raw = bytes(data)
    if len(raw) > max_bytes:
        raise ContractError(what, f"{len(raw)} bytes, more than {max_bytes}")
    try:
        obj = json.loads(raw)
    except RecursionError:
        raise ContractError(what, "JSON nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ContractError(what, f"not JSON ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise ContractError(what, f"a JSON {type(obj).__name__}, not an object")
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


def _only(obj: dict, allowed: set[str], what: str) -> None:
    unknown = set(obj) - allowed
    if unknown:
        raise ContractError(what, f"unknown fields {sorted(unknown)}")


def _bytes(data: Any) -> bytes | None:
    """Zenoh ``ZBytes`` or plain bytes, as bytes."""
    if data is None:
        return None
    to_bytes = getattr(data, "to_bytes", None)
    return to_bytes() if to_bytes is not None else bytes(data)


# ----------------------------------------------------------------------------- JPEG
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header without decoding it; None if there is no
    readable header (not a JPEG, or cut before its SOF marker)."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image or start of scan before any SOF
            return None
        length = struct.unpack_from(">H", data, i + 2)[0]
        if length < 2:
            return None
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            height, width = struct.unpack_from(">HH", data, i + 5)
            return width, height
        i += 2 + length
    return None


# ----------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class FrameAttachment:
    """The attachment of a ``camera/image`` sample (the payload is the JPEG)."""

    WHAT = "frame attachment"

    seq: int
    """Global frame number; a gap means frames were dropped."""
    sim_time_s: float
    """Capture time on the vehicle's simulated clock."""
    wall_time_ns: int
    """Capture time on the vehicle's wall clock [ns since the Unix epoch]."""
    reset_count: int
    """Episodes started so far on the vehicle: tells an old episode's frame from a new one."""
    width: int
    height: int

    def to_bytes(self) -> bytes:
        return json.dumps({"seq": self.seq, "sim_time_s": self.sim_time_s,
                           "wall_time_ns": self.wall_time_ns,
                           "reset_count": self.reset_count, "width": self.width,
                           "height": self.height}).encode()

    @classmethod
    def parse(cls, data: Any) -> FrameAttachment:
        w = cls.WHAT
        obj = decode_json_object(_bytes(data), w, MAX_ATTACHMENT_BYTES)
        return cls(
            seq=get_int(obj, "seq", w, 0, MAX_COUNTER),
            sim_time_s=get_float(obj, "sim_time_s", w, 0.0, MAX_SIM_TIME_S),
            wall_time_ns=get_int(obj, "wall_time_ns", w, 0, MAX_WALL_TIME_NS),
            reset_count=get_int(obj, "reset_count", w, 0, MAX_COUNTER),
            width=get_int(obj, "width", w, MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX),
            height=get_int(obj, "height", w, MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX))


def check_jpeg(jpeg: bytes, attachment: FrameAttachment) -> None:
    """The payload of a ``camera/image`` sample: size-bounded, a JPEG whose header agrees
    with its attachment. Raises :class:`ContractError`."""
    what = "camera frame"
    if not jpeg:
        raise ContractError(what, "empty payload")
    if len(jpeg) > MAX_JPEG_BYTES:
        raise ContractError(what, f"{len(jpeg)} bytes, more than {MAX_JPEG_BYTES}")
    size = jpeg_size(jpeg)
    if size is None:
        raise ContractError(what, "not a JPEG (no frame header)")
    if size != (attachment.width, attachment.height):
        raise ContractError(what, f"JPEG is {size[0]}x{size[1]}, attachment says "
                            f"{attachment.width}x{attachment.height}")


# ----------------------------------------------------------------------------- lockstep
@dataclass(frozen=True)
class StepMarker:
    """``sim/step``: published after a lockstep period's frames and ground truth."""

    WHAT = "sim/step marker"

    step: int
    sim_time_s: float
    reset_count: int
    frame_seq: int
    """The last camera frame published so far (-1 before the first)."""

    def to_json(self) -> dict[str, Any]:
        return {"step": self.step, "sim_time_s": self.sim_time_s,
                "reset_count": self.reset_count, "frame_seq": self.frame_seq}

    def to_bytes(self) -> bytes:
        return json.dumps(self.to_json()).encode()

    @property
    def order(self) -> tuple[int, int]:
        """Markers compare by (reset_count, step): a reset starts a new series."""
        return self.reset_count, self.step

    @classmethod
    def parse(cls, data: Any) -> StepMarker:
        w = cls.WHAT
        obj = data if isinstance(data, dict) else decode_json_object(_bytes(data), w)
        return cls(step=get_int(obj, "step", w, 0, MAX_COUNTER),
                   sim_time_s=get_float(obj, "sim_time_s", w, 0.0, MAX_SIM_TIME_S),
                   reset_count=get_int(obj, "reset_count", w, 0, MAX_COUNTER),
                   frame_seq=get_int(obj, "frame_seq", w, -1, MAX_COUNTER))


# ----------------------------------------------------------------------------- resets
@dataclass(frozen=True)
class ResetLimits:
    """Bounds on what a reset may ask for, derived from the model being simulated."""

    max_position_m: float
    max_surge_mps: float
    max_yaw_rate_rps: float

    @classmethod
    def for_model(cls, params: GarbiParams) -> ResetLimits:
        surge, yaw = vehicle_model.speed_limits(params.vehicle)
        return cls(MAX_POSITION_M, surge, yaw)


@dataclass(frozen=True)
class ResetRequest:
    """``sim/reset`` request: where the next episode starts.

    Exactly one placement: ``seed`` (the task's reset distribution from that seed),
    ``target_xy`` (world frame), ``target_polar`` (bearing [rad], distance [m] from the
    robot's camera), or none of them (the emulator's own random stream)."""

    WHAT = "sim/reset request"

    seed: int | None = None
    target_xy: tuple[float, float] | None = None
    target_polar: tuple[float, float] | None = None
    robot: VehicleState = VehicleState()
    query_id: int | None = None
    """The asker's number for this query, echoed in the reply: a reply that does not carry
    it answers some other query (a canned or replayed one from another queryable)."""

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.query_id is not None:
            out["query_id"] = self.query_id
        if self.seed is not None:
            out["seed"] = self.seed
        if self.target_xy is not None:
            out["target"] = {"x_m": self.target_xy[0], "y_m": self.target_xy[1]}
        if self.target_polar is not None:
            out["target"] = {"bearing_rad": self.target_polar[0],
                             "distance_m": self.target_polar[1]}
        if self.robot != VehicleState():
            r = self.robot
            out["robot"] = {"x_m": r.x_m, "y_m": r.y_m, "heading_rad": r.heading_rad,
                            "surge_mps": r.surge_mps, "yaw_rate_rps": r.yaw_rate_rps}
        return out

    @classmethod
    def parse(cls, data: Any, limits: ResetLimits) -> ResetRequest:
        """From request bytes (empty means "random") or an already decoded object."""
        w = cls.WHAT
        if isinstance(data, dict):
            obj = data
        else:
            raw = _bytes(data)
            if raw is None or not raw.strip():
                return cls()
            obj = decode_json_object(raw, w)
        _only(obj, {"seed", "target", "robot", "query_id"}, w)
        robot = _parse_robot(obj.get("robot"), limits)
        query_id = get_int(obj, "query_id", w, 0, MAX_COUNTER, None)
        if "target" in obj and "seed" in obj:
            raise ContractError(w, "give either seed or target, not both")
        if "seed" in obj:
            return cls(seed=get_int(obj, "seed", w, 0, SEED_LIMIT - 1), robot=robot,
                       query_id=query_id)
        if "target" not in obj:
            return cls(robot=robot, query_id=query_id)
        target = obj["target"]
        if not isinstance(target, dict):
            raise ContractError(w, "target must be a JSON object")
        keys = set(target)
        pos = limits.max_position_m
        if keys and keys <= {"x_m", "y_m"}:
            return cls(target_xy=(get_float(target, "x_m", w, -pos, pos, 0.0),
                                  get_float(target, "y_m", w, -pos, pos, 0.0)), robot=robot,
                       query_id=query_id)
        bearings = keys & {"bearing_deg", "bearing_rad"}
        if keys <= {"bearing_deg", "bearing_rad", "distance_m"} and "distance_m" in keys \
                and len(bearings) == 1:
            distance = get_float(target, "distance_m", w, 0.0, pos)
            if distance <= 0.0:
                raise ContractError(w, "distance_m must be positive")
            bearing = (math.radians(get_float(target, "bearing_deg", w, -360.0, 360.0))
                       if "bearing_deg" in target
                       else get_float(target, "bearing_rad", w, -2 * math.pi, 2 * math.pi))
            return cls(target_polar=(bearing, distance), robot=robot, query_id=query_id)
        raise ContractError(w, "target needs {x_m, y_m} or {bearing_deg (or bearing_rad), "
                            "distance_m}")


def _parse_robot(data: Any, limits: ResetLimits) -> VehicleState:
    w = ResetRequest.WHAT + " robot"
    if data is None:
        return VehicleState()
    if not isinstance(data, dict):
        raise ContractError(w, "must be a JSON object")
    _only(data, {"x_m", "y_m", "heading_rad", "heading_deg", "surge_mps", "yaw_rate_rps"}, w)
    if "heading_rad" in data and "heading_deg" in data:
        raise ContractError(w, "give heading_rad or heading_deg, not both")
    heading = (math.radians(get_float(data, "heading_deg", w, -360.0, 360.0))
               if "heading_deg" in data
               else get_float(data, "heading_rad", w, -2 * math.pi, 2 * math.pi, 0.0))
    pos, u, r = limits.max_position_m, limits.max_surge_mps, limits.max_yaw_rate_rps
    return VehicleState(x_m=get_float(data, "x_m", w, -pos, pos, 0.0),
                        y_m=get_float(data, "y_m", w, -pos, pos, 0.0),
                        heading_rad=heading,
                        surge_mps=get_float(data, "surge_mps", w, -u, u, 0.0),
                        yaw_rate_rps=get_float(data, "yaw_rate_rps", w, -r, r, 0.0))


def new_query_id() -> int:
    """A fresh ``query_id`` for a ``sim/reset`` request: random, so that no other
    queryable can have a reply to it ready."""
    return secrets.randbelow(MAX_COUNTER + 1)


@dataclass(frozen=True)
class ResetReply:
    """A ``sim/reset`` reply: the new ground truth. The agent needs ``reset_count`` and
    ``step`` to tell the reset's own ``sim/step`` marker from the first command's; the
    whole object is logged as it came.

    A well-formed reply can still be a lie, and the counters it carries steer the agent's
    lockstep series and its frame filter: ``parse`` with the request's ``query_id`` refuses
    a reply to any other query, and ``garbi_hil.agent.lockstep.ResetExpectation`` refuses
    counters that do not follow the vehicle's own."""

    WHAT = "sim/reset reply"

    reset_count: int
    step: int
    state: dict[str, Any]

    @classmethod
    def parse(cls, data: Any, query_id: int | None = None) -> ResetReply:
        """``query_id``: the one the request carried, which the reply must echo."""
        w = cls.WHAT
        obj = decode_json_object(_bytes(data), w)
        if query_id is not None:
            echoed = get_int(obj, "query_id", w, 0, MAX_COUNTER, None)
            if echoed != query_id:
                raise ContractError(w, "answers another query (query_id "
                                    f"{'missing' if echoed is None else echoed}, "
                                    f"not {query_id})")
        return cls(reset_count=get_int(obj, "reset_count", w, 0, MAX_COUNTER),
                   step=get_int(obj, "step", w, 0, MAX_COUNTER), state=obj)


# ----------------------------------------------------------------------------- ground truth
@dataclass(frozen=True)
class SimPose:
    """The robot pose in a ``sim/state`` message (ground truth, for the log's 3D view)."""

    WHAT = "sim/state"

    sim_time_s: float
    x_m: float
    y_m: float
    heading_rad: float

    @classmethod
    def parse(cls, obj: dict[str, Any]) -> SimPose:
        w = cls.WHAT
        robot = obj.get("robot")
        if not isinstance(robot, dict):
            raise ContractError(w, "robot must be a JSON object")
        big = 1e12
        return cls(sim_time_s=get_float(obj, "sim_time_s", w, 0.0, MAX_SIM_TIME_S),
                   x_m=get_float(robot, "x_m", w, -big, big),
                   y_m=get_float(robot, "y_m", w, -big, big),
                   heading_rad=get_float(robot, "heading_rad", w, -big, big))
