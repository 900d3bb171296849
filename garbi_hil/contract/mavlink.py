"""The MAVLink side of the HIL contract: how the agent drives and what the vehicle streams.

The emulator (``firmware_emulator``) and the agent (``garbi_hil.agent.link``) both take these
from here, so the axes, their scaling and the stream groups are written once.

* MANUAL_CONTROL: ``x`` is surge, ``r`` is yaw, each a command in [-1, 1] times
  :data:`AXIS_SCALE` (1000), as ArduSub reads them; ``y`` (lateral) is 0 and ``z``
  (throttle) is :data:`Z_NEUTRAL` (500, "hold depth"), because GARBI has neither axis.
* RC and servo pulse widths: a fraction of full command or thrust in [-1, 1] is
  :data:`PWM_NEUTRAL` (1500 us) plus :data:`PWM_SPAN` (400 us) times it, as ArduSub's RC
  overrides (1100-1900 us) and thruster outputs.
* Flight modes: :data:`ARDUSUB_MODES`, ArduSub's HEARTBEAT ``custom_mode`` numbers.
* Stream groups: ArduPilot's ``SRn_*`` groups with ArduSub's membership (ArduPilot's
  GCS_MAVLink stream tables, 4.1 era). ``REQUEST_DATA_STREAM`` sets a group's rate for one
  link, ``SRn_<GROUP>`` is the same rate as a parameter, ``SET_MESSAGE_INTERVAL`` overrides
  one message. Message ids are MAVLink's (common and ardupilotmega dialects).
* :data:`AGENT_TELEMETRY`: the messages the agent asks for (SET_MESSAGE_INTERVAL at its
  ``telemetry_hz``) and reads.
"""

from __future__ import annotations

from dataclasses import dataclass

AXIS_SCALE = 1000
"""MANUAL_CONTROL x, y, r range over [-AXIS_SCALE, AXIS_SCALE]; z over [0, AXIS_SCALE]."""
Z_NEUTRAL = 500
"""MANUAL_CONTROL z with no heave command (ArduSub: 500 is neutral)."""
AXIS_INVALID = 32767
"""INT16_MAX in x or r: MAVLink's "this axis is not used"; a command with it is refused."""


def axis_to_field(command: float) -> int:
    """A command in [-1, 1] (clamped) as a MANUAL_CONTROL x or r field."""
    return int(round(AXIS_SCALE * max(-1.0, min(1.0, command))))


def field_to_axis(value: int) -> float:
    """A MANUAL_CONTROL x or r field (clamped to +-AXIS_SCALE) as a command in [-1, 1]."""
    return max(-AXIS_SCALE, min(AXIS_SCALE, value)) / AXIS_SCALE


PWM_NEUTRAL = 1500
"""An RC channel or thruster output with no command [us]."""
PWM_SPAN = 400
"""Full command or thrust, either way, from PWM_NEUTRAL [us] (1100-1900)."""


def fraction_to_pwm(fraction: float) -> int:
    """A command or thrust fraction in [-1, 1] (clamped) as a pulse width [us]."""
    return int(round(PWM_NEUTRAL + PWM_SPAN * max(-1.0, min(1.0, fraction))))


def pwm_to_fraction(pwm: int) -> float:
    """A pulse width [us] (clamped to PWM_NEUTRAL +- PWM_SPAN) as a fraction in [-1, 1]."""
    return (min(PWM_NEUTRAL + PWM_SPAN, max(PWM_NEUTRAL - PWM_SPAN, pwm))
            - PWM_NEUTRAL) / PWM_SPAN


ARDUSUB_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED",
                 7: "CIRCLE", 9: "SURFACE", 16: "POSHOLD", 19: "MANUAL", 20: "MOTOR_DETECT",
                 21: "SURFTRAK"}
"""ArduSub's flight modes: HEARTBEAT ``custom_mode`` (and DO_SET_MODE's) number -> name."""
MODE_NUMBERS = {name: number for number, name in ARDUSUB_MODES.items()}
"""ArduSub's flight modes: name -> number."""


def manual_control_fields(surge: float, yaw: float) -> tuple[int, int, int, int]:
    """(x, y, z, r) of a MANUAL_CONTROL carrying ``surge`` and ``yaw`` in [-1, 1]."""
    return axis_to_field(surge), 0, Z_NEUTRAL, axis_to_field(yaw)


# MAVLink message ids (stable across dialect versions)
HEARTBEAT = 0
SYS_STATUS = 1
SYSTEM_TIME = 2
GPS_RAW_INT = 24
RAW_IMU = 27
SCALED_PRESSURE = 29
ATTITUDE = 30
LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
SERVO_OUTPUT_RAW = 36
MISSION_CURRENT = 42
NAV_CONTROLLER_OUTPUT = 62
RC_CHANNELS = 65
VFR_HUD = 74
SCALED_IMU2 = 116
POWER_STATUS = 125
SCALED_PRESSURE2 = 137
BATTERY_STATUS = 147
AUTOPILOT_VERSION = 148
SENSOR_OFFSETS = 150
MEMINFO = 152
AHRS = 163
HWSTATUS = 165
AHRS2 = 178
EKF_STATUS_REPORT = 193
VIBRATION = 241
NAMED_VALUE_FLOAT = 251
MOUNT_STATUS = 158
CAMERA_INFORMATION = 259
VIDEO_STREAM_INFORMATION = 269

AGENT_TELEMETRY = {
    "ATTITUDE": ATTITUDE,
    "LOCAL_POSITION_NED": LOCAL_POSITION_NED,
    "SERVO_OUTPUT_RAW": SERVO_OUTPUT_RAW,
    "SYS_STATUS": SYS_STATUS,
    "SYSTEM_TIME": SYSTEM_TIME,
}
"""Name -> id of the telemetry the agent requests and reads."""


@dataclass(frozen=True)
class StreamGroup:
    """One ArduPilot stream group (``SRn_<name>``)."""

    name: str
    """The parameter suffix: ``SR0_<name>``."""
    data_stream: int | None
    """Its MAV_DATA_STREAM id for REQUEST_DATA_STREAM (None: it has none)."""
    messages: tuple[int, ...]
    ardusub_default_hz: int
    """ArduSub's default rate of the group [Hz]."""


STREAM_GROUPS = (
    StreamGroup("RAW_SENS", 1, (RAW_IMU, SCALED_IMU2, SCALED_PRESSURE, SCALED_PRESSURE2,
                                SENSOR_OFFSETS), 2),
    StreamGroup("EXT_STAT", 2, (SYS_STATUS, POWER_STATUS, MEMINFO, MISSION_CURRENT,
                                GPS_RAW_INT, NAV_CONTROLLER_OUTPUT, NAMED_VALUE_FLOAT), 2),
    StreamGroup("RC_CHAN", 3, (SERVO_OUTPUT_RAW, RC_CHANNELS), 2),
    StreamGroup("RAW_CTRL", 4, (), 0),
    StreamGroup("POSITION", 6, (GLOBAL_POSITION_INT, LOCAL_POSITION_NED), 3),
    StreamGroup("EXTRA1", 10, (ATTITUDE, AHRS2), 10),
    StreamGroup("EXTRA2", 11, (VFR_HUD,), 10),
    StreamGroup("EXTRA3", 12, (AHRS, HWSTATUS, SYSTEM_TIME, BATTERY_STATUS, MOUNT_STATUS,
                               EKF_STATUS_REPORT, VIBRATION), 3),
    StreamGroup("PARAMS", None, (), 0),
    StreamGroup("ADSB", None, (), 0),
)
"""ArduSub's groups. RAW_CTRL, PARAMS and ADSB have no member the emulator sends (PARAMS
paces a parameter download, which the emulator sends at once; ADSB carries traffic)."""
DATA_STREAM_ALL = 0
"""REQUEST_DATA_STREAM's MAV_DATA_STREAM_ALL: every group with a data stream id."""
GROUP_OF = {msg: g.name for g in STREAM_GROUPS for msg in g.messages}
"""Message id -> the name of its group."""
RATE_DIVISOR = {SENSOR_OFFSETS: 10}
"""Messages sent slower than their group: SENSOR_OFFSETS came at 0.2 Hz from a real ArduSub
4.1 with RAW_SENS at 2 Hz (the issue 17 log)."""
NAMED_FLOATS = ("CamTilt", "CamPan", "TetherTrn", "Lights1", "Lights2", "PilotGain",
                "InputHold", "RollPitch")
"""The NAMED_VALUE_FLOAT names ArduSub sends together, each time its group is due."""


def group(name: str) -> StreamGroup:
    return next(g for g in STREAM_GROUPS if g.name == name)


def group_for_data_stream(stream_id: int) -> list[StreamGroup]:
    """The groups a REQUEST_DATA_STREAM ``req_stream_id`` names (ALL: every one)."""
    if stream_id == DATA_STREAM_ALL:
        return [g for g in STREAM_GROUPS if g.data_stream is not None]
    return [g for g in STREAM_GROUPS if g.data_stream == stream_id]
