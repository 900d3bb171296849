"""Zenoh keys of one vehicle: everything lives under ``garbi/<vehicle-id>/``."""

from __future__ import annotations

from dataclasses import dataclass

from garbi_hil.contract.errors import ContractError

ROOT = "garbi"
IMAGE = "camera/image"
INFO = "camera/info"
THRUSTERS = "thrusters"
STATE = "sim/state"
STEP = "sim/step"
RESET = "sim/reset"
ALIVE = "alive"
SUFFIXES = (IMAGE, INFO, THRUSTERS, STATE, STEP, RESET, ALIVE)

BLUEOS_RAW_OUT = "mavlink_raw/out"
BLUEOS_RAW_IN = "mavlink_raw/in"
BLUEOS_JSON_OUT = "mavlink/out"
BLUEOS_JSON_IN = "mavlink/in"
"""BlueOS's MAVLink on Zenoh (its ``mavlink-server``, a client of the vehicle's router):
frames from the vehicle as bytes on ``mavlink_raw/out`` and to it on ``mavlink_raw/in``; the
same messages as JSON (``garbi_hil.link.mavlink_json``) on ``mavlink/out`` and
:func:`blueos_message_key`, and to the vehicle on ``mavlink/in``. These keys are BlueOS's, so
they are not under ``garbi/<vehicle-id>/``: one vehicle per router, as on BlueOS."""

_FORBIDDEN = set("/*$#?")


def blueos_message_key(sysid: int, compid: int, name: str) -> str:
    """``mavlink/{sysid}/{compid}/{MESSAGE_NAME}``: one message kind from one component."""
    return f"mavlink/{sysid}/{compid}/{name}"


def check_vehicle_id(vehicle_id: str) -> str:
    """A vehicle id is one Zenoh key chunk: non-empty, no '/', no wildcards or specials."""
    if not isinstance(vehicle_id, str) or not vehicle_id or _FORBIDDEN & set(vehicle_id) \
            or not vehicle_id.isprintable() or vehicle_id.strip() != vehicle_id:
        raise ContractError("vehicle id", f"{vehicle_id!r} is not a single Zenoh key chunk "
                            "(letters, digits, '-', '_', '.'; no '/', '*', '$', '#', '?')")
    return vehicle_id


@dataclass(frozen=True)
class VehicleKeys:
    vehicle_id: str = "garbi"

    def __post_init__(self) -> None:
        check_vehicle_id(self.vehicle_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.vehicle_id}"

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def image(self) -> str:
        return self.key(IMAGE)

    @property
    def info(self) -> str:
        return self.key(INFO)

    @property
    def thrusters(self) -> str:
        return self.key(THRUSTERS)

    @property
    def state(self) -> str:
        return self.key(STATE)

    @property
    def step(self) -> str:
        return self.key(STEP)

    @property
    def reset(self) -> str:
        return self.key(RESET)

    @property
    def alive(self) -> str:
        return self.key(ALIVE)
