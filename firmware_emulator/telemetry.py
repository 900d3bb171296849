"""What the vehicle tells: HEARTBEAT, the streamed messages and the messages sent on request.

:class:`Telemetry` builds each message from the vehicle as it is now (a read-only
:class:`~firmware_emulator.host.VehicleView`) and sends, after each control period, the
streams due on each link (when: :mod:`~firmware_emulator.streams`). Every figure follows
from the simulated state through :mod:`garbi_hil.core.instruments` (and
:class:`~firmware_emulator.instruments.InstrumentSettings`): depth and pressure, the water
temperature, the battery, the geodetic position from an origin, the IMU.
"""

from __future__ import annotations

import math
import time

from firmware_emulator.host import VehicleView
from firmware_emulator.instruments import Instruments, InstrumentSettings
from firmware_emulator.streams import Streams
from garbi_hil.contract import mavlink as contract
from garbi_hil.core import instruments as ins
from garbi_hil.io.provenance import code_version
from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2

SENSOR_WIDTH_MM = 3.6
"""A nominal 1/4" sensor, 3.6 mm wide, gives CAMERA_INFORMATION its focal length in mm."""
STATUS = {"standby": m.MAV_STATE_STANDBY, "active": m.MAV_STATE_ACTIVE,
          "critical": m.MAV_STATE_CRITICAL}
SENSORS = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | m.MAV_SYS_STATUS_SENSOR_3D_MAG | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | m.MAV_SYS_STATUS_SENSOR_GPS | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | m.MAV_SYS_STATUS_SENSOR_RC_RECEIVER | m.MAV_SYS_STATUS_AHRS
           | m.MAV_SYS_STATUS_GEOFENCE | m.MAV_SYS_STATUS_SENSOR_BATTERY
           | m.MAV_SYS_STATUS_PREARM_CHECK)
"""Present and enabled. GEOFENCE is the emulated world's box (a reset or a step beyond it
is refused), so it is always healthy; AHRS (the state) is unhealthy during a physics fault;
PREARM_CHECK is healthy when an arm would be accepted now (as ArduPilot, whose pre-arm
state MAVSDK reads as ``is_armable``)."""
BASE_MODE = (m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
             | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
"""HEARTBEAT base_mode as ArduSub sends it: 81 disarmed, 209 armed (| SAFETY_ARMED)."""
EKF_HEALTHY = (m.EKF_ATTITUDE | m.EKF_VELOCITY_HORIZ | m.EKF_VELOCITY_VERT
               | m.EKF_POS_HORIZ_REL | m.EKF_POS_HORIZ_ABS | m.EKF_POS_VERT_ABS
               | m.EKF_PRED_POS_HORIZ_REL | m.EKF_PRED_POS_HORIZ_ABS)
EKF_VARIANCE_OK, EKF_VARIANCE_BAD = 0.02, 2.0
"""EKF_STATUS_REPORT variances [normalised test ratio]: ArduSub's EKF failsafe trips at
FS_EKF_THRESH (0.8 by default)."""
FLIGHT_SW_VERSION = (4 << 24) | (1 << 16) | (0 << 8) | m.FIRMWARE_VERSION_TYPE_OFFICIAL
"""AUTOPILOT_VERSION.flight_sw_version: ArduSub 4.1.0 official, the version whose
behaviour the emulator follows (major << 24 | minor << 16 | patch << 8 | type)."""
VENDOR_ID, PRODUCT_ID = 0x1209, 0x5741
"""The USB ids ArduPilot boards report under (pid.codes' ArduPilot range)."""
CAMERA_COMPID = m.MAV_COMP_ID_CAMERA


def _text(value: str, size: int) -> bytes:
    return value.encode("ascii", "replace")[:size]


class Telemetry:
    """Encodes the vehicle's state (``view``) and sends the due streams on ``links`` (the
    :class:`~firmware_emulator.dispatch.MavlinkVehicle`'s list: a link added later is
    served once :meth:`Streams.add_schedule` gave it a schedule)."""

    def __init__(self, view: VehicleView, links: list, sysid: int, compid: int,
                 lockstep: bool = False, settings: InstrumentSettings | None = None):
        self.view, self.links = view, links
        self.sysid = sysid
        self.mav = adapter.new_parser(None, sysid, compid)  # an encoder only
        self.settings = settings or InstrumentSettings()
        self.instruments = Instruments(self.settings)
        self.streams = Streams(len(links), view.sim.period_us, lockstep)

    def send_due(self, time_us: int) -> None:
        """Advance the instruments to simulated time ``time_us`` and send the streams due
        then on every link."""
        sim = self.view.sim
        self.instruments.advance(time_us, sim.vehicle, sim.params.vehicle)
        cache: dict[int, list] = {}
        for link, schedule in zip(self.links, self.streams.schedules, strict=True):
            for msg_id in schedule.due(time_us):
                if msg_id not in cache:
                    cache[msg_id] = self.stream_messages(msg_id)
                for msg in cache[msg_id]:
                    link.send(msg)

    # ------------------------------------------------------------------ messages
    def heartbeat(self):
        view = self.view
        base_mode = BASE_MODE | (m.MAV_MODE_FLAG_SAFETY_ARMED if view.arming.armed else 0)
        return self.mav.heartbeat_encode(m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base_mode, view.mode.number,
                                         STATUS[view.arming.status], 3)

    def stream_messages(self, msg_id: int) -> list:
        """What one due stream sends: usually one message; NAMED_VALUE_FLOAT sends all of
        ArduSub's names at once."""
        if msg_id == m.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            return self.named_floats()
        msg = self.message_by_id(msg_id)
        return [] if msg is None else [msg]

    def message_by_id(self, msg_id: int):
        """The message ``msg_id`` as the vehicle would send it now, or None."""
        builder = self._builders().get(msg_id)
        return builder() if builder is not None else None

    def _builders(self) -> dict:
        b = getattr(self, "_builder_table", None)
        if b is None:
            b = self._builder_table = {
                m.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
                m.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
                m.MAVLINK_MSG_ID_AHRS2: self.ahrs2,
                m.MAVLINK_MSG_ID_AHRS: self.ahrs,
                m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
                m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
                m.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw_int,
                m.MAVLINK_MSG_ID_VFR_HUD: self.vfr_hud,
                m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self.servo_output_raw,
                m.MAVLINK_MSG_ID_RC_CHANNELS: self.rc_channels,
                m.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
                m.MAVLINK_MSG_ID_SYSTEM_TIME: self.system_time,
                m.MAVLINK_MSG_ID_BATTERY_STATUS: self.battery_status,
                m.MAVLINK_MSG_ID_POWER_STATUS: lambda: self.mav.power_status_encode(
                    5000, 0, m.MAV_POWER_STATUS_USB_CONNECTED),
                m.MAVLINK_MSG_ID_HWSTATUS: lambda: self.mav.hwstatus_encode(5000, 0),
                m.MAVLINK_MSG_ID_MEMINFO: lambda: self.mav.meminfo_encode(
                    0, 65535, 180_000),
                m.MAVLINK_MSG_ID_VIBRATION: self.vibration,
                m.MAVLINK_MSG_ID_MOUNT_STATUS: lambda: self.mav.mount_status_encode(
                    0, 0, 0, 0, 0, m.MAV_MOUNT_MODE_RC_TARGETING),
                m.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self.nav_controller_output,
                m.MAVLINK_MSG_ID_MISSION_CURRENT: lambda: self.mav.mission_current_encode(
                    0, 0, m.MISSION_STATE_NO_MISSION),
                m.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self.ekf_status_report,
                m.MAVLINK_MSG_ID_RAW_IMU: self.raw_imu,
                m.MAVLINK_MSG_ID_SCALED_IMU2: self.scaled_imu2,
                m.MAVLINK_MSG_ID_SCALED_PRESSURE: self.scaled_pressure,
                m.MAVLINK_MSG_ID_SCALED_PRESSURE2: self.scaled_pressure2,
                m.MAVLINK_MSG_ID_SENSOR_OFFSETS: lambda: self.mav.sensor_offsets_encode(
                    0, 0, 0, 0.0, int(ins.pressure_pa(0.0, self.settings.water)), 3000,
                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                m.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
                m.MAVLINK_MSG_ID_CAMERA_INFORMATION: self.camera_information,
                m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION: lambda: self.video_streams()[0],
                m.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            }
        return b

    @property
    def boot_ms(self) -> int:
        return (self.view.sim.time_us // 1000) & 0xFFFFFFFF

    def _geodetic(self) -> tuple[float, float, float]:
        v = self.view.sim.vehicle
        return ins.ned_to_geodetic(v.x_m, v.y_m, self.settings.depth_m, self.settings.origin)

    def _velocity_ned(self) -> tuple[float, float]:
        v = self.view.sim.vehicle
        return v.surge_mps * math.cos(v.heading_rad), v.surge_mps * math.sin(v.heading_rad)

    def _heading_deg(self) -> float:
        return math.degrees(self.view.sim.vehicle.heading_rad) % 360.0

    def attitude(self):
        v = self.view.sim.vehicle
        return self.mav.attitude_encode(self.boot_ms, 0.0, 0.0, _wrap_pi(v.heading_rad), 0.0,
                                        0.0, v.yaw_rate_rps)

    def ahrs2(self):
        lat, lon, alt = self._geodetic()
        return self.mav.ahrs2_encode(0.0, 0.0, _wrap_pi(self.view.sim.vehicle.heading_rad),
                                     alt, int(round(lat * 1e7)), int(round(lon * 1e7)))

    def ahrs(self):
        bad = self.view.arming.fault is not None
        return self.mav.ahrs_encode(0.0, 0.0, 0.0, 0.0, 0.0, 1.0 if bad else 0.01,
                                    1.0 if bad else 0.01)

    def local_position_ned(self):
        v = self.view.sim.vehicle
        vn, ve = self._velocity_ned()
        return self.mav.local_position_ned_encode(self.boot_ms, v.x_m, v.y_m,
                                                  self.settings.depth_m, vn, ve, 0.0)

    def global_position_int(self):
        lat, lon, alt = self._geodetic()
        vn, ve = self._velocity_ned()
        return self.mav.global_position_int_encode(
            self.boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000)), int(round(-self.settings.depth_m * 1000)),
            int(round(vn * 100)), int(round(ve * 100)), 0,
            int(round(self._heading_deg() * 100)) % 36000)

    def gps_raw_int(self):
        """An emulated positioning fix (as an acoustic USBL/UGPS system gives an ROV)."""
        lat, lon, alt = self._geodetic()
        speed = abs(self.view.sim.vehicle.surge_mps)
        vn, ve = self._velocity_ned()
        cog = math.degrees(math.atan2(ve, vn)) % 360.0 if speed > 0 else 0.0
        return self.mav.gps_raw_int_encode(
            self.view.sim.time_us, m.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
            int(round(lon * 1e7)), int(round(alt * 1000)), 100, 100,
            int(round(speed * 100)), int(round(cog * 100)) % 36000, 10)

    def vfr_hud(self):
        """ArduSub's: airspeed = groundspeed (m/s), heading (deg), throttle (%), alt = minus
        the depth (m), climb (m/s)."""
        v = self.view.sim.vehicle
        speed = abs(v.surge_mps)
        port, stbd = self.view.sim.thruster_fractions()
        throttle = int(round(50 * (port + stbd) / 2 + 50))
        return self.mav.vfr_hud_encode(speed, speed, int(self._heading_deg()) % 360,
                                       throttle, -self.settings.depth_m, 0.0)

    def servo_output_raw(self):
        """SERVO1 port, SERVO2 starboard thruster (ESC PWM, 1500 neutral); 3-8 unused at
        neutral."""
        port, stbd = self.view.sim.thruster_fractions()
        return self.mav.servo_output_raw_encode(
            self.view.sim.time_us & 0xFFFFFFFF, 0, contract.fraction_to_pwm(port),
            contract.fraction_to_pwm(stbd), *[contract.PWM_NEUTRAL] * 6)

    def rc_channels(self):
        """The pilot's input as ArduSub's RC channels: 4 yaw, 5 forward, 3 throttle
        (neutral), the rest neutral; 1500 +- 400 us."""
        surge, yaw = self.view.pilot_cmd
        ch = [contract.PWM_NEUTRAL] * 18
        ch[3] = contract.fraction_to_pwm(yaw)
        ch[4] = contract.fraction_to_pwm(surge)
        return self.mav.rc_channels_encode(self.boot_ms, 8, *ch, 255)

    def system_time(self):
        return self.mav.system_time_encode(time.time_ns() // 1000, self.boot_ms)

    def battery_status(self):
        b, p = self.instruments.battery, self.settings.battery
        cell_mv = int(round(b.voltage_v * 1000 / p.cells))
        voltages = [cell_mv] * p.cells + [65535] * (10 - p.cells)
        return self.mav.battery_status_encode(
            0, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LION,
            int(round(self.settings.water.temperature_c * 100)), voltages,
            int(round(b.current_a * 100)), int(round(b.consumed_mah)),
            int(round(b.consumed_wh * 36)), ins.remaining_pct(b, p))

    def vibration(self):
        return self.mav.vibration_encode(self.view.sim.time_us, 0.01, 0.01, 0.01, 0, 0, 0)

    def nav_controller_output(self):
        heading = int(round(self._heading_deg()))
        return self.mav.nav_controller_output_encode(0.0, 0.0, heading, heading, 0, 0.0, 0.0,
                                                     0.0)

    def ekf_status_report(self):
        """Healthy flags and small variances; during a physics fault (the state could not
        be integrated) no estimate is good and the variances are over the failsafe's
        threshold."""
        if self.view.arming.fault is not None:
            return self.mav.ekf_status_report_encode(0, *[EKF_VARIANCE_BAD] * 5)
        return self.mav.ekf_status_report_encode(EKF_HEALTHY, *[EKF_VARIANCE_OK] * 5)

    def _imu(self):
        """(acc [mG] x, y, z, gyro z [mrad/s], mag [mgauss] x, y) from the state."""
        v = self.view.sim.vehicle
        ax, ay, az = ins.body_specific_force(self.instruments.surge_accel_mps2, v.surge_mps,
                                             v.yaw_rate_rps)
        mg = 1000.0 / ins.GRAVITY_MPS2
        # a horizontal field of 250 mgauss pointing north, seen in the body frame
        mag_x = 250.0 * math.cos(v.heading_rad)
        mag_y = -250.0 * math.sin(v.heading_rad)
        return (_i16(ax * mg), _i16(ay * mg), _i16(az * mg), _i16(v.yaw_rate_rps * 1000),
                _i16(mag_x), _i16(mag_y))

    def raw_imu(self):
        ax, ay, az, gz, mx, my = self._imu()
        return self.mav.raw_imu_encode(self.view.sim.time_us, ax, ay, az, 0, 0, gz, mx, my,
                                       400)

    def scaled_imu2(self):
        ax, ay, az, gz, mx, my = self._imu()
        return self.mav.scaled_imu2_encode(self.boot_ms, ax, ay, az, 0, 0, gz, mx, my, 400)

    def scaled_pressure(self):
        """The enclosure's barometer: air inside the hull, at surface pressure."""
        w = self.settings.water
        return self.mav.scaled_pressure_encode(self.boot_ms, w.atmospheric_pa / 100.0, 0.0,
                                               int(round(w.enclosure_temperature_c * 100)))

    def scaled_pressure2(self):
        """The depth sensor (ArduSub's external pressure sensor, Bar30-like): water
        pressure at the vehicle's depth, and the water temperature."""
        w = self.settings.water
        return self.mav.scaled_pressure2_encode(
            self.boot_ms, ins.pressure_pa(self.settings.depth_m, w) / 100.0, 0.0,
            int(round(w.temperature_c * 100)))

    def named_floats(self) -> list:
        values = {"PilotGain": 0.5}
        return [self.mav.named_value_float_encode(self.boot_ms, name.encode(),
                                                  values.get(name, 0.0))
                for name in contract.NAMED_FLOATS]

    def home_position(self):
        lat, lon, alt = ins.ned_to_geodetic(0.0, 0.0, 0.0, self.settings.origin)
        return self.mav.home_position_encode(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0.0, 0.0,
            0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time.time_ns() // 1000)

    def autopilot_version(self):
        """The firmware ArduSub 4.1.0 would report, with this project's git commit (its
        first 8 characters, as ArduPilot's) as the custom version and a uid made of
        "GARBI" and the system id."""
        caps = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_COMPASS_CALIBRATION)
        custom = list(_text(_git_hash(), 8).ljust(8, b"\0"))
        uid = 0x4741524249000000 | self.sysid  # "GARBI" + the system id
        return self.mav.autopilot_version_encode(
            caps, FLIGHT_SW_VERSION, 0, 0, 0, custom, [0] * 8, [0] * 8, VENDOR_ID,
            PRODUCT_ID, uid)

    def sys_status(self):
        c = [link.counters for link in self.links]

        def total(values) -> int:
            return min(sum(values), 65535)

        health = SENSORS
        if self.view.arming.fault:
            health &= ~m.MAV_SYS_STATUS_AHRS
        if self.view.arming.prearm_failure(time.monotonic()):
            health &= ~m.MAV_SYS_STATUS_PREARM_CHECK
        b = self.instruments.battery
        return self.mav.sys_status_encode(
            SENSORS, SENSORS, health, 0, int(round(b.voltage_v * 1000)),
            int(round(b.current_a * 100)), ins.remaining_pct(b, self.settings.battery), 0,
            total(x.rejected for x in c),
            total(x.malformed for x in c),
            total(x.unsigned for x in c),
            total(x.bad_signature + x.replayed for x in c),
            total(x.invalid for x in c))

    # ------------------------------------------------------------------ camera
    def camera_heartbeat(self):
        """The camera component's (compid 100) HEARTBEAT; send with the camera's packer."""
        return self.mav.heartbeat_encode(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                         m.MAV_STATE_ACTIVE, 3)

    def camera_information(self):
        sim = self.view.sim
        cam = sim.nominal.camera
        pitch_mm = SENSOR_WIDTH_MM / cam.image_width_px
        return self.mav.camera_information_encode(
            self.boot_ms, list(b"GARBI-HIL".ljust(32, b"\0")),
            list(b"emulated forward camera".ljust(32, b"\0")), 0,
            cam.focal_length_px * pitch_mm, SENSOR_WIDTH_MM,
            cam.image_height_px * pitch_mm, cam.image_width_px, cam.image_height_px, 0,
            m.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM, 0,
            f"zenoh:{self.view.keys.info}".encode()[:140])

    def video_streams(self) -> list:
        """One VIDEO_STREAM_INFORMATION per source: 1 the H.264 stream (what
        QGroundControl plays: RTP on UDP, or the RTSP server's URL when only that runs), 2 the
        Zenoh JPEG frames (the agent's contract)."""
        cam = self.view.sim.nominal.camera
        key = self.view.keys.image
        common = (cam.frame_rate_hz, cam.image_width_px, cam.image_height_px, 0, 0,
                  int(round(cam.horizontal_fov_deg)))
        uri = self.settings.video_uri
        rtsp = uri.startswith("rtsp://")
        return [
            self.mav.video_stream_information_encode(
                1, 2, m.VIDEO_STREAM_TYPE_RTSP if rtsp else m.VIDEO_STREAM_TYPE_RTPUDP,
                m.VIDEO_STREAM_STATUS_FLAGS_RUNNING, *common,
                b"RTSP H.264" if rtsp else b"RTP H.264", uri.encode()[:160],
                m.VIDEO_STREAM_ENCODING_H264),
            self.mav.video_stream_information_encode(
                2, 2, m.VIDEO_STREAM_TYPE_TCP_MPEG, m.VIDEO_STREAM_STATUS_FLAGS_RUNNING,
                *common, key.encode()[:32], f"zenoh:{key}".encode()[:160],
                m.VIDEO_STREAM_ENCODING_UNKNOWN),
        ]


def _git_hash() -> str:
    """The commit of this code (``code_version``'s ``+g<hash>``), else the version."""
    version = code_version()
    return version.split("+g", 1)[1] if "+g" in version else version


def _wrap_pi(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def _i16(value: float) -> int:
    return max(-32768, min(32767, int(round(value))))
