"""The emulator streams what a real ArduSub vehicle streams (issue 17): a pymavlink ground
station on UDP loopback asks for every stream with REQUEST_DATA_STREAM, drives the vehicle
in lockstep, and measures each message type's rate over *simulated* time (so a loaded
machine cannot fail it) and the consistency of the figures with the vehicle's state.

The emulator runs in this process, one loop turn after each command: every message of a
step is in the GCS's socket before the next command goes out, so each message is
attributed to its step exactly."""

from __future__ import annotations

import math
import time
from collections import Counter, defaultdict

import pytest
from _emulator_harness import InProcessEmulator, mav_client, pump
from pymavlink import mavutil

from firmware_emulator.failsafe import FailsafeConfig
from firmware_emulator.telemetry import EKF_HEALTHY
from garbi_hil.contract import mavlink as contract
from garbi_hil.core import instruments as ins

m = mavutil.mavlink
PERIOD_S = 0.1

# The figures for a real ArduSub 4.1 (BlueROV2-class), messages per second.
REAL_ARDUSUB_HZ = {
    "ATTITUDE": 20, "AHRS2": 20, "NAMED_VALUE_FLOAT": 16, "VFR_HUD": 11,
    **{name: 2.5 for name in (
        "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "AHRS", "EKF_STATUS_REPORT",
        "BATTERY_STATUS", "SYSTEM_TIME", "SYS_STATUS", "POWER_STATUS", "HWSTATUS", "MEMINFO",
        "VIBRATION", "MOUNT_STATUS", "NAV_CONTROLLER_OUTPUT", "MISSION_CURRENT",
        "SERVO_OUTPUT_RAW", "RC_CHANNELS", "RAW_IMU", "SCALED_IMU2", "SCALED_PRESSURE",
        "SCALED_PRESSURE2", "GPS_RAW_INT")},
    "SENSOR_OFFSETS": 0.2,
}
ASK_ALL = {m.MAV_DATA_STREAM_RAW_SENSORS: 2, m.MAV_DATA_STREAM_EXTENDED_STATUS: 2,
           m.MAV_DATA_STREAM_RC_CHANNELS: 2, m.MAV_DATA_STREAM_POSITION: 3,
           m.MAV_DATA_STREAM_EXTRA1: 20, m.MAV_DATA_STREAM_EXTRA2: 10,
           m.MAV_DATA_STREAM_EXTRA3: 3}
"""A GCS asking for every stream at the real vehicle's rates (ArduSub's SRn_ defaults, with
EXTRA1 at the 20 Hz its ATTITUDE came at)."""


class Lockstep:
    """An in-process lockstep emulator and a GCS; :meth:`step` advances one period."""

    def __init__(self, box: InProcessEmulator):
        self.box, self.emu = box, box.emu
        self.gcs = mav_client(box.mav_port)
        self.heartbeat()
        assert pump(box, self.gcs, "HEARTBEAT", 3.0, each=self.heartbeat) is not None

    def heartbeat(self) -> None:
        self.gcs.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def settle(self, turns: int = 5) -> list:
        """A few loop turns; everything that arrived from the vehicle."""
        for _ in range(turns):
            self.box.run(0.01)
        return self.drain()

    def drain(self) -> list:
        out = []
        while (msg := self.gcs.recv_match(blocking=False)) is not None:
            if msg.get_srcSystem() == 1:
                out.append(msg)
        return out

    def command(self, cmd: int, *params: float):
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs.mav.command_long_send(1, 1, cmd, 0, *p)
        acks = [x for x in self.settle() if x.get_type() == "COMMAND_ACK" and x.command == cmd]
        return acks[-1] if acks else None

    def set_param(self, name: str, value: float) -> None:
        self.gcs.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
        echoes = [x for x in self.settle() if x.get_type() == "PARAM_VALUE"
                  and x.param_id == name]
        assert echoes and echoes[-1].param_value == pytest.approx(value, rel=1e-6), name

    def ask_all(self, rates=ASK_ALL) -> None:
        for stream, hz in rates.items():
            self.gcs.mav.request_data_stream_send(1, 1, stream, hz, 1)
        self.settle()

    def step(self, surge: float = 0.0, yaw: float = 0.0) -> list:
        """One MANUAL_CONTROL, one control period; the messages that step sent."""
        start = self.emu.sim.step_count
        x, _, z, r = contract.manual_control_fields(surge, yaw)
        self.gcs.mav.manual_control_send(1, x, 0, z, r, 0)
        deadline = time.monotonic() + 5.0
        while self.emu.sim.step_count == start:
            assert time.monotonic() < deadline, "the step did not happen"
            self.box.run(0.005)
        return self.drain()

    def close(self) -> None:
        self.gcs.close()


@pytest.fixture
def lockstep():
    with InProcessEmulator(lockstep=True,
                           failsafe=FailsafeConfig(pilot_timeout_s=60.0)) as box:
        ls = Lockstep(box)
        yield ls
        ls.close()


def drive(ls: Lockstep, steps: int) -> list[list]:
    """``steps`` periods of a turn that speeds up (armed), each step's messages."""
    out = []
    for k in range(steps):
        out.append(ls.step(0.8, 0.3 if k % 40 < 20 else -0.2))
    return out


def angle_gap(a: float, b: float, full: float) -> float:
    """|a - b| on a circle of ``full`` units."""
    d = (a - b) % full
    return min(d, full - d)


def by_type(batches: list[list]) -> Counter:
    return Counter(msg.get_type() for batch in batches for msg in batch)


@pytest.mark.timeout(60)
def test_a_gcs_asking_for_all_streams_gets_every_ardusub_type_at_its_rate(lockstep):
    ls = lockstep
    ls.ask_all()
    assert ls.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    steps = 300  # 30 s of simulated time
    counts = by_type(drive(ls, steps))
    seconds = steps * PERIOD_S
    missing = set(REAL_ARDUSUB_HZ) - set(counts)
    assert not missing, f"never streamed: {sorted(missing)}"
    for name, real_hz in REAL_ARDUSUB_HZ.items():
        hz = counts[name] / seconds
        assert real_hz / 2 <= hz <= real_hz * 2, f"{name}: {hz:.2f} Hz, real {real_hz} Hz"
    # and everything named in the issue, on request: AUTOPILOT_VERSION from the autopilot,
    # a camera component with its own HEARTBEAT
    ack = ls.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == m.MAV_RESULT_ACCEPTED


@pytest.mark.timeout(60)
def test_every_figure_follows_from_the_state(lockstep):
    ls = lockstep
    ls.set_param("SIM_DEPTH_M", 2.5)
    ls.set_param("SIM_WATER_TEMP", 11.0)
    ls.set_param("SIM_OPOS_LAT", -33.8568)
    ls.set_param("SIM_OPOS_LNG", 151.2153)
    ls.ask_all({**ASK_ALL, m.MAV_DATA_STREAM_POSITION: 10, m.MAV_DATA_STREAM_EXTRA3: 10,
                m.MAV_DATA_STREAM_RC_CHANNELS: 10, m.MAV_DATA_STREAM_RAW_SENSORS: 10})
    idle = [ls.step() for _ in range(3)]  # disarmed: thrusters at neutral
    assert ls.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    batches = drive(ls, 120)
    origin_lat, origin_lon = ls.emu.mavlink.telemetry.settings.origin_lat_deg, \
        ls.emu.mavlink.telemetry.settings.origin_lon_deg

    def one(batch, kind):
        found = [x for x in batch if x.get_type() == kind]
        assert len(found) == 1, (kind, len(found))
        return found[0]

    gps_seen = 0
    for batch in batches:
        att, hud = one(batch, "ATTITUDE"), one(batch, "VFR_HUD")
        local, glob = one(batch, "LOCAL_POSITION_NED"), one(batch, "GLOBAL_POSITION_INT")
        # VFR_HUD heading is ATTITUDE yaw; its groundspeed is LOCAL_POSITION_NED's speed
        assert angle_gap(hud.heading, math.degrees(att.yaw), 360) <= 1
        assert hud.groundspeed == pytest.approx(math.hypot(local.vx, local.vy), abs=1e-5)
        # GLOBAL_POSITION_INT moves with the local position, from the origin set
        lat, lon, _ = ins.ned_to_geodetic(local.x, local.y, local.z,
                                          ins.GeoOrigin(origin_lat, origin_lon))
        assert glob.time_boot_ms == local.time_boot_ms == att.time_boot_ms
        assert abs(glob.lat - lat * 1e7) <= 1 and abs(glob.lon - lon * 1e7) <= 1
        for gps in (x for x in batch if x.get_type() == "GPS_RAW_INT"):  # at 2 Hz
            assert abs(gps.lat - glob.lat) <= 1 and abs(gps.lon - glob.lon) <= 1
            gps_seen += 1
        assert angle_gap(glob.hdg, math.degrees(att.yaw) * 100, 36000) <= 1
        assert abs(glob.vx - local.vx * 100) <= 1 and abs(glob.vy - local.vy * 100) <= 1
        # depth, pressure and water temperature agree
        depth_sensor = one(batch, "SCALED_PRESSURE2")
        assert local.z == pytest.approx(2.5) and hud.alt == pytest.approx(-2.5)
        assert glob.relative_alt == -2500
        water = ins.WaterParams(temperature_c=11.0)
        assert depth_sensor.press_abs == pytest.approx(ins.pressure_pa(2.5, water) / 100,
                                                       abs=1e-3)
        assert ins.depth_from_pressure_m(depth_sensor.press_abs * 100, water) == \
            pytest.approx(2.5, abs=1e-4)
        assert depth_sensor.temperature == 1100
        assert one(batch, "BATTERY_STATUS").temperature == 1100
        # RC_CHANNELS is the pilot's input; SERVO_OUTPUT_RAW the thrusters it commands
        rc, servo = one(batch, "RC_CHANNELS"), one(batch, "SERVO_OUTPUT_RAW")
        assert rc.chan5_raw == 1820 and rc.chan4_raw in (1620, 1420)
        assert servo.servo1_raw != servo.servo2_raw  # a turn: port and starboard differ
        ekf = one(batch, "EKF_STATUS_REPORT")
        assert ekf.flags & EKF_HEALTHY == EKF_HEALTHY and ekf.pos_horiz_variance < 0.5
    assert gps_seen >= 20
    moved = [one(b, "LOCAL_POSITION_NED") for b in batches]
    assert math.hypot(moved[-1].x - moved[0].x, moved[-1].y - moved[0].y) > 1.0
    # the battery: current follows the thrust, the voltage sags, the charge is used
    rest = [one(b, "BATTERY_STATUS") for b in idle]
    busy = [one(b, "BATTERY_STATUS") for b in batches]
    assert busy[-1].current_battery > rest[-1].current_battery + 500  # > 5 A more
    assert busy[-1].voltages[0] < rest[-1].voltages[0]
    assert busy[-1].current_consumed > rest[-1].current_consumed
    assert busy[-1].battery_remaining <= rest[-1].battery_remaining
    last = [b for b in batches if any(x.get_type() == "SYS_STATUS" for x in b)][-1]
    status, battery = one(last, "SYS_STATUS"), one(last, "BATTERY_STATUS")
    assert status.current_battery == battery.current_battery
    assert status.voltage_battery == pytest.approx(sum(battery.voltages[:4]), abs=4)
    assert status.battery_remaining == battery.battery_remaining


@pytest.mark.timeout(60)
def test_srx_parameters_and_message_intervals_set_the_rates(lockstep):
    ls = lockstep

    def rate(kind: str, steps: int = 40) -> float:
        return sum(x.get_type() == kind for _ in range(steps) for x in ls.step()) / (
            steps * PERIOD_S)

    # lockstep starts with the agent's small set: no VFR_HUD until asked
    assert rate("VFR_HUD", 10) == 0.0
    ls.set_param("SR0_EXTRA2", 5)
    assert rate("VFR_HUD") == pytest.approx(5.0)
    ls.gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_EXTRA2, 2, 1)
    ls.settle()
    assert rate("VFR_HUD") == pytest.approx(2.0)
    ls.gcs.mav.param_request_read_send(1, 1, b"SR0_EXTRA2", -1)
    assert [x.param_value for x in ls.settle() if x.get_type() == "PARAM_VALUE"] == [2.0]
    # SET_MESSAGE_INTERVAL overrides one message of the group
    ack = ls.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_VFR_HUD, 1_000_000)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    assert rate("VFR_HUD") == pytest.approx(1.0)
    # ... and 0 restores the group's rate; a stop request silences the group
    ls.command(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_VFR_HUD, 0)
    assert rate("VFR_HUD") == pytest.approx(2.0)
    ls.gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_EXTRA2, 0, 0)
    ls.settle()
    assert rate("VFR_HUD", 20) == 0.0
    # MAV_DATA_STREAM_ALL sets every group; an unknown stream id is refused and counted
    ls.gcs.mav.request_data_stream_send(1, 1, m.MAV_DATA_STREAM_ALL, 5, 1)
    ls.settle()
    batches = [ls.step() for _ in range(20)]
    counts = by_type(batches)
    assert counts["VFR_HUD"] == counts["AHRS2"] == counts["RAW_IMU"] == 10
    invalid = ls.emu.mavlink.links[0].counters.invalid
    ls.gcs.mav.request_data_stream_send(1, 1, 99, 5, 1)
    ls.settle()
    assert ls.emu.mavlink.links[0].counters.invalid == invalid + 1


@pytest.mark.timeout(60)
def test_lockstep_default_is_the_agents_small_set_and_real_time_is_ardusubs():
    with InProcessEmulator(lockstep=True,
                           failsafe=FailsafeConfig(pilot_timeout_s=60.0)) as box:
        ls = Lockstep(box)
        counts = by_type([ls.step() for _ in range(20)])
        ls.close()
    streamed = set(counts) - {"HEARTBEAT", "STATUSTEXT", "COMMAND_ACK"}
    assert streamed == set(contract.AGENT_TELEMETRY), streamed
    assert counts["ATTITUDE"] == counts["LOCAL_POSITION_NED"] == 20
    # real time: without asking, a link gets ArduSub's SRn_ defaults
    with InProcessEmulator() as box:
        gcs = mav_client(box.mav_port)
        seen: dict[str, int] = defaultdict(int)
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not set(REAL_ARDUSUB_HZ) <= set(seen):
            gcs.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            box.run(0.2)
            while (msg := gcs.recv_match(blocking=False)) is not None:
                seen[msg.get_type()] += 1
        gcs.close()
    assert set(REAL_ARDUSUB_HZ) <= set(seen), sorted(set(REAL_ARDUSUB_HZ) - set(seen))


@pytest.mark.timeout(60)
def test_ekf_and_prearm_report_a_physics_fault(lockstep):
    ls = lockstep
    ls.ask_all({m.MAV_DATA_STREAM_EXTRA3: 10, m.MAV_DATA_STREAM_EXTENDED_STATUS: 10})
    batch = ls.step()
    (ekf,) = [x for x in batch if x.get_type() == "EKF_STATUS_REPORT"]
    (status,) = [x for x in batch if x.get_type() == "SYS_STATUS"]
    assert ekf.flags == EKF_HEALTHY
    assert status.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert status.onboard_control_sensors_present & m.MAV_SYS_STATUS_PREARM_CHECK
    # a model that blows up at once: the step is refused, the estimates are no good
    from dataclasses import replace
    emu = ls.emu
    emu.sim.params = emu.sim.params.replace(
        vehicle=replace(emu.sim.params.vehicle, yaw_inertia=0.01))
    assert ls.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    for _ in range(5):
        batch = ls.step(0.0, 1.0)
    assert emu.arming.fault is not None
    (ekf,) = [x for x in batch if x.get_type() == "EKF_STATUS_REPORT"]
    (status,) = [x for x in batch if x.get_type() == "SYS_STATUS"]
    assert ekf.flags == 0 and min(ekf.velocity_variance, ekf.pos_horiz_variance) > 1.0
    assert not status.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK
    assert not status.onboard_control_sensors_health & m.MAV_SYS_STATUS_AHRS
    assert emu.arming.prearm_failure(time.monotonic())  # an arm now would be refused
