"""What the vehicle tells: HEARTBEAT, the telemetry streams and the messages sent on request.

Streams (ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW 10 Hz; SYS_STATUS, SYSTEM_TIME 1 Hz
by default) are scheduled per link on *simulated* time, so in lockstep they go out with
each step. ``SET_MESSAGE_INTERVAL`` changes one link's rate: intervals shorter than one
control period are raised to one period (the ACK is ACCEPTED with ``result_param2`` = the
interval applied, and a STATUSTEXT says so), ``0`` restores the default, ``-1`` stops the
stream, and other negative or over-long (beyond int32 microseconds) intervals are DENIED.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2

DEFAULT_INTERVALS_US = {
    m.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    m.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    m.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
}
HEARTBEAT_INTERVAL_S = 1.0
INT32_MAX = 2**31 - 1
MAX_MESSAGE_ID = 2**24 - 1
"""MAVLink 2 message ids have 24 bits (MESSAGE_INTERVAL carries only 16)."""
SENSOR_WIDTH_MM = 3.6
"""A nominal 1/4" sensor, 3.6 mm wide, gives CAMERA_INFORMATION its focal length in mm."""
STATUS = {"standby": m.MAV_STATE_STANDBY, "active": m.MAV_STATE_ACTIVE,
          "critical": m.MAV_STATE_CRITICAL}
SENSORS = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | m.MAV_SYS_STATUS_SENSOR_RC_RECEIVER | m.MAV_SYS_STATUS_AHRS
           | m.MAV_SYS_STATUS_GEOFENCE)
"""Present and enabled. GEOFENCE is the emulated world's box (a reset or a step beyond it
is refused), so it is always healthy; AHRS (the state) is unhealthy during a physics fault."""


@dataclass
class Schedule:
    """One link's stream intervals [us] (-1 = off) and next due times (simulated us)."""

    intervals_us: dict[int, int] = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict[int, int] = field(default_factory=dict)


def message_id(value: float) -> int | None:
    """A command parameter that names a MAVLink message id, or None if it cannot."""
    if not math.isfinite(value) or not value.is_integer() or not 0 <= value <= MAX_MESSAGE_ID:
        return None
    return int(value)


class Telemetry:
    """Encodes the emulator's state. ``emu`` is the Emulator, ``vehicle`` its
    :class:`~firmware_emulator.dispatch.MavlinkVehicle` (for the link counters)."""

    def __init__(self, emu, vehicle, sysid: int, compid: int, n_links: int):
        self.emu, self.vehicle = emu, vehicle
        self.mav = adapter.new_parser(None, sysid, compid)  # an encoder only
        self.schedules = [Schedule() for _ in range(n_links)]
        self.min_interval_us = emu.sim.period_us

    def add_schedule(self) -> None:
        """For a link added after start-up (``MavlinkVehicle.add_link``)."""
        self.schedules.append(Schedule())

    # ------------------------------------------------------------------ rates
    def set_interval(self, link_id: int, msg_id: int, interval_us: float) -> tuple[int, int,
                                                                                   str]:
        """(MAV_RESULT, interval applied or 0, a note for the operator or "")."""
        if msg_id not in DEFAULT_INTERVALS_US:
            return m.MAV_RESULT_UNSUPPORTED, 0, ""
        schedule = self.schedules[link_id]
        if interval_us == 0:
            applied = DEFAULT_INTERVALS_US[msg_id]
        elif interval_us == -1:
            applied = -1
        elif interval_us < 0 or interval_us > INT32_MAX:
            return m.MAV_RESULT_DENIED, 0, ""
        else:
            applied = max(int(interval_us), self.min_interval_us)
        note = ""
        if 0 < interval_us < self.min_interval_us:
            note = f"Msg {msg_id} interval raised to {applied} us"
        schedule.intervals_us[msg_id] = applied
        schedule.next_due_us.pop(msg_id, None)
        return m.MAV_RESULT_ACCEPTED, applied, note

    def interval(self, link_id: int, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: > 0 the interval, -1 off, 0 not available."""
        if msg_id in DEFAULT_INTERVALS_US:
            return self.schedules[link_id].intervals_us[msg_id]
        if msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            return int(HEARTBEAT_INTERVAL_S * 1e6)
        return 0

    def send_due(self, time_us: int) -> None:
        """Send the streams due at simulated time ``time_us`` on every link."""
        cache: dict[int, object] = {}
        for link, schedule in zip(self.vehicle.links, self.schedules, strict=True):
            for msg_id, interval in schedule.intervals_us.items():
                if interval <= 0:
                    continue
                due = schedule.next_due_us.get(msg_id)
                if due is not None and time_us < due:
                    continue
                nxt = (due if due is not None else time_us) + interval
                schedule.next_due_us[msg_id] = nxt if nxt > time_us else time_us + interval
                if msg_id not in cache:
                    cache[msg_id] = self.message_by_id(msg_id)
                link.send(cache[msg_id])

    def reset_schedules(self) -> None:
        for schedule in self.schedules:
            schedule.next_due_us.clear()

    # ------------------------------------------------------------------ messages
    def heartbeat(self):
        emu = self.emu
        base_mode = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if emu.arming.armed:
            base_mode |= m.MAV_MODE_FLAG_SAFETY_ARMED
        return self.mav.heartbeat_encode(m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base_mode, emu.mode.number,
                                         STATUS[emu.arming.status], 3)

    def message_by_id(self, msg_id: int):
        """The message ``msg_id`` as the vehicle would send it now, or None."""
        emu, mav = self.emu, self.mav
        sim = emu.sim
        boot_ms = (sim.time_us // 1000) & 0xFFFFFFFF
        v = sim.vehicle
        if msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id == m.MAVLINK_MSG_ID_ATTITUDE:
            return mav.attitude_encode(boot_ms, 0.0, 0.0, v.heading_rad, 0.0, 0.0,
                                       v.yaw_rate_rps)
        if msg_id == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(
                boot_ms, v.x_m, v.y_m, 0.0, v.surge_mps * math.cos(v.heading_rad),
                v.surge_mps * math.sin(v.heading_rad), 0.0)
        if msg_id == m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            port, stbd = sim.thruster_fractions()
            pwm = [int(round(1500 + 400 * f)) for f in (port, stbd)]
            return mav.servo_output_raw_encode(sim.time_us & 0xFFFFFFFF, 0, pwm[0], pwm[1],
                                               1500, 1500, 1500, 0, 0, 0)
        if msg_id == m.MAVLINK_MSG_ID_SYS_STATUS:
            return self.sys_status()
        if msg_id == m.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.system_time_encode(time.time_ns() // 1000, boot_ms)
        if msg_id == m.MAVLINK_MSG_ID_HOME_POSITION:
            # home is the local origin; the emulated world has no geodetic position
            return mav.home_position_encode(0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                            0.0, 0.0, 0.0, time.time_ns() // 1000)
        if msg_id == m.MAVLINK_MSG_ID_CAMERA_INFORMATION:
            return self._camera_information()
        if msg_id == m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION:
            return self._video_stream_information()
        if msg_id == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.autopilot_version_encode(
                m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)
        return None

    def sys_status(self):
        c = [link.counters for link in self.vehicle.links]

        def total(values) -> int:
            return min(sum(values), 65535)

        health = SENSORS
        if self.emu.arming.fault:
            health &= ~m.MAV_SYS_STATUS_AHRS
        return self.mav.sys_status_encode(
            SENSORS, SENSORS, health, 0, 16000, -1, -1, 0,
            total(x.rejected for x in c),
            total(x.malformed for x in c),
            total(x.unsigned for x in c),
            total(x.bad_signature + x.replayed for x in c),
            total(x.invalid for x in c))

    def _camera_information(self):
        sim = self.emu.sim
        cam = sim.nominal.camera
        pitch_mm = SENSOR_WIDTH_MM / cam.image_width_px
        return self.mav.camera_information_encode(
            (sim.time_us // 1000) & 0xFFFFFFFF, list(b"GARBI-HIL".ljust(32, b"\0")),
            list(b"emulated forward camera".ljust(32, b"\0")), 0,
            cam.focal_length_px * pitch_mm, SENSOR_WIDTH_MM,
            cam.image_height_px * pitch_mm, cam.image_width_px, cam.image_height_px, 0,
            m.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM, 0,
            f"zenoh:{self.emu.keys.info}".encode()[:140])

    def _video_stream_information(self):
        cam = self.emu.sim.nominal.camera
        key = self.emu.keys.image
        return self.mav.video_stream_information_encode(
            1, 1, m.VIDEO_STREAM_TYPE_TCP_MPEG, m.VIDEO_STREAM_STATUS_FLAGS_RUNNING,
            cam.frame_rate_hz, cam.image_width_px, cam.image_height_px, 0, 0,
            int(round(cam.horizontal_fov_deg)), key.encode()[:32],
            f"zenoh:{key}".encode()[:160], m.VIDEO_STREAM_ENCODING_UNKNOWN)
