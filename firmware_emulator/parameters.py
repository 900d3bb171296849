"""The MAVLink parameter table, as data: one :class:`ParamRow` per parameter, naming the
group of settings it lives in and the field there.

Values travel as float32 (``PARAM_VALUE.param_value``); integer parameters are sent as a
float cast of the integer (ArduPilot's convention, not byte-wise). A set value is rounded to
float32 (or to an integer) before it is checked and stored, so reading it back gives exactly
what was sent. A set is refused, with the reason and the unchanged value, when the name is
unknown, the parameter read-only, the value not finite or out of the row's range, or when
the owner of the group refuses it (:meth:`ParamStore.check`): the vehicle model refuses
values it could not integrate stably (``garbi_hil.core.vehicle.integration_problems``).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Protocol

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
FLOAT32_MAX = 3.4028234663852886e38

FAILSAFE, LINK, MODEL, CAMERA, TASK, RENDER, MISMATCH, INSTRUMENTS, STREAMS = (
    "failsafe", "link", "model", "camera", "task", "render", "mismatch", "instruments",
    "streams")
"""Groups: FailsafeConfig, the MAVLink side, the simulated VehicleParams, the nominal
CameraParams and TaskParams (read-only geometry), RenderOptions, the Mismatch, the
telemetry's InstrumentSettings, and the per-link stream rates (``SRn_``, attr
``"<link index>.<group>"``)."""
FRAME_CUSTOM = 7
"""ArduSub FRAME_CONFIG 7 (Custom): GARBI's two horizontal thrusters, port on SERVO1 and
starboard on SERVO2, match none of ArduSub's stock frames."""


def as_float32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


@dataclass(frozen=True)
class ParamRow:
    name: str
    """At most 16 characters (MAVLink param_id)."""
    group: str
    attr: str
    """The field of the group's settings that holds the value."""
    minimum: float = -math.inf
    maximum: float = math.inf
    integer: bool = False
    writable: bool = True
    doc: str = ""

    @property
    def param_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.integer else MAV_PARAM_TYPE_REAL32


def _ro(name: str, group: str, attr: str, doc: str, integer: bool = False) -> ParamRow:
    return ParamRow(name, group, attr, integer=integer, writable=False, doc=doc)


ROWS: tuple[ParamRow, ...] = (
    ParamRow("FS_PILOT_INPUT", FAILSAFE, "pilot_action", 0, 2, True,
             doc="pilot-input failsafe: 0 off, 1 thrusters neutral, 2 disarm"),
    ParamRow("FS_PILOT_TIMEOUT", FAILSAFE, "pilot_timeout_s", 0.1, 60.0,
             doc="pilot-input timeout [s]"),
    ParamRow("FS_GCS_ENABLE", FAILSAFE, "gcs_action", 0, 2, True,
             doc="GCS failsafe: 0 off, 1 warn, 2 disarm"),
    ParamRow("FS_GCS_TIMEOUT", FAILSAFE, "gcs_timeout_s", 0.5, 120.0,
             doc="GCS heartbeat timeout [s]"),
    ParamRow("ARMING_CHECK", FAILSAFE, "arming_check", 0, 2**24, True,
             doc="pre-arm checks: 0 off, else on (a recent GCS heartbeat when FS_GCS_ENABLE)"),
    ParamRow("SYSID_MYGCS", LINK, "gcs_sysid", 1, 255, True,
             doc="system id whose HEARTBEAT, MANUAL_CONTROL and RC override count"),
    ParamRow("SYSID_ENFORCE", LINK, "enforce_gcs", 0, 1, True,
             doc="1: only SYSID_MYGCS may change parameters, arm or set modes"),
    _ro("SYSID_THISMAV", LINK, "sysid", "this vehicle's system id (set with --sysid)", True),
    _ro("FRAME_CONFIG", LINK, "frame_config", "ArduSub frame: 7 Custom (two horizontal "
        "thrusters)", True),
    ParamRow("SIM_DEPTH_M", INSTRUMENTS, "depth_m", 0.0, 300.0,
             doc="the vehicle's fixed depth [m] (no heave axis): pressure, VFR_HUD alt"),
    ParamRow("SIM_WATER_TEMP", INSTRUMENTS, "water_temp_c", -2.0, 40.0,
             doc="water temperature [degC] (SCALED_PRESSURE2, BATTERY_STATUS)"),
    ParamRow("SIM_OPOS_LAT", INSTRUMENTS, "origin_lat_deg", -89.0, 89.0,
             doc="latitude of the local origin [deg] (GLOBAL_POSITION_INT, GPS_RAW_INT)"),
    ParamRow("SIM_OPOS_LNG", INSTRUMENTS, "origin_lon_deg", -180.0, 180.0,
             doc="longitude of the local origin [deg]"),
    ParamRow("BATT_CAPACITY", INSTRUMENTS, "capacity_mah", 100.0, 1e6,
             doc="battery capacity [mAh] (BATTERY_STATUS, SYS_STATUS remaining)"),
    ParamRow("SIM_SURGE_MASS", MODEL, "surge_mass_kg", 1.0, 1e4, doc="m + m_a [kg]"),
    ParamRow("SIM_SURGE_KL", MODEL, "surge_linear_drag", 0.0, 1e4, doc="K_l [N s/m]"),
    ParamRow("SIM_SURGE_KQ", MODEL, "surge_quadratic_drag", 0.0, 1e4, doc="K_q [N s^2/m^2]"),
    ParamRow("SIM_YAW_INERTIA", MODEL, "yaw_inertia", 0.1, 1e4, doc="I + I_a [kg m^2]"),
    ParamRow("SIM_YAW_NL", MODEL, "yaw_linear_drag", 0.0, 1e4, doc="N_l [N m s]"),
    ParamRow("SIM_YAW_NQ", MODEL, "yaw_quadratic_drag", 0.0, 1e4, doc="N_q [N m s^2]"),
    ParamRow("SIM_THR_MAX_N", MODEL, "thruster_max_force_n", 0.0, 1e4,
             doc="thruster saturation [N]"),
    ParamRow("SIM_THR_ARM_M", MODEL, "thruster_lever_arm_m", 0.0, 10.0, doc="lever arm [m]"),
    ParamRow("SIM_THR_TAU_S", MODEL, "thruster_time_constant_s", 0.01, 10.0,
             doc="thruster lag [s]"),
    ParamRow("SIM_THR_DBAND", MODEL, "thruster_dead_band", 0.0, 1.0,
             doc="dead band [fraction]"),
    _ro("SIM_SUBSTEP_S", MODEL, "substep_s", "integration sub-step [s]"),
    _ro("CAM_HFOV_DEG", CAMERA, "horizontal_fov_deg", "horizontal field of view [deg]"),
    _ro("CAM_VFOV_DEG", CAMERA, "vertical_fov_deg", "the paper's vertical FOV [deg]"),
    _ro("CAM_RATE_HZ", CAMERA, "frame_rate_hz", "frame rate [Hz]"),
    _ro("CAM_WIDTH", CAMERA, "image_width_px", "image width [px]", True),
    _ro("CAM_HEIGHT", CAMERA, "image_height_px", "image height [px]", True),
    _ro("CAM_OFFSET_M", CAMERA, "forward_offset_m", "camera ahead of the centre [m]"),
    _ro("TGT_DIAM_M", TASK, "target_diameter_m", "target sphere diameter [m]"),
    ParamRow("CAM_NOISE", RENDER, "noise_std", 0.0, 128.0, doc="sensor noise [grey levels]"),
    ParamRow("CAM_BLUR", RENDER, "blur_sigma_px", 0.0, 20.0, doc="blur sigma [px]"),
    ParamRow("CAM_TURBIDITY", RENDER, "turbidity_per_m", 0.0, 10.0,
             doc="contrast loss [1/m]"),
    ParamRow("CAM_LIGHT", RENDER, "light_gain", 0.0, 4.0, doc="illumination gain"),
    ParamRow("CAM_DROP_PROB", MISMATCH, "frame_drop_prob", 0.0, 1.0,
             doc="frame drop probability"),
)


STREAM_HZ_MAX = 50


def stream_rows(n_links: int) -> tuple[ParamRow, ...]:
    """``SRn_<GROUP>`` for each link n: the group's rate on that link [Hz], 0 off (as
    ArduPilot's; REQUEST_DATA_STREAM on link n sets the same value)."""
    from garbi_hil.contract.mavlink import STREAM_GROUPS

    return tuple(ParamRow(f"SR{n}_{g.name}", STREAMS, f"{n}.{g.name}", 0, STREAM_HZ_MAX, True,
                          doc=f"link {n}: {g.name} stream rate [Hz]")
                 for n in range(n_links) for g in STREAM_GROUPS)


class ParamStore(Protocol):
    """Where the values live: the emulator answers for every group."""

    def get(self, row: ParamRow) -> float: ...

    def check(self, row: ParamRow, value: float, source: int) -> str:
        """Why ``source`` (a MAVLink system id) may not set ``value`` ("" if it may)."""

    def put(self, row: ParamRow, value: float) -> None: ...


class ParamTable:
    def __init__(self, rows: tuple[ParamRow, ...] | list[ParamRow], store: ParamStore):
        names = [r.name for r in rows]
        if len(set(names)) != len(names):
            raise ValueError("duplicate parameter names")
        for name in names:
            if not (0 < len(name) <= 16) or not name.isascii():
                raise ValueError(f"bad parameter name {name!r}")
        self.rows = tuple(rows)
        self.store = store
        self._index = {r.name: i for i, r in enumerate(self.rows)}

    def __len__(self) -> int:
        return len(self.rows)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def value(self, index: int) -> float:
        row = self.rows[index]
        v = float(self.store.get(row))
        return float(int(round(v))) if row.integer else as_float32(v)

    def set(self, name: str, value: float, source: int = 0) -> tuple[int | None, str]:
        """Set ``name`` to ``value`` for system ``source``. Returns (index or None if
        unknown, error text or "")."""
        index = self._index.get(name)
        if index is None:
            return None, f"unknown parameter {name!r}"
        row = self.rows[index]
        if not row.writable:
            return index, f"{name} is read-only"
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            return index, f"{name}: value must be a finite number"
        if abs(value) > FLOAT32_MAX:
            return index, f"{name}: {value:g} does not fit a float32"
        value = float(int(round(value))) if row.integer else as_float32(float(value))
        if not row.minimum <= value <= row.maximum:
            return index, f"{name}: {value:g} outside [{row.minimum:g}, {row.maximum:g}]"
        refusal = self.store.check(row, value, source)
        if refusal:
            return index, refusal
        self.store.put(row, value)
        return index, ""
