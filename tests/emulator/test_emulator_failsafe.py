"""Both failsafes fire on time, fed only by real messages from the ground station."""

from __future__ import annotations

import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    connect_client,
    from_vehicle,
    gcs_heartbeat,
    mav_client,
)
from pymavlink import mavutil

m = mavutil.mavlink
ARMED = m.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture()
def emulator():
    emu = EmulatorProcess()
    yield emu
    assert emu.stop() == 0


class Driver:
    """Sends GCS heartbeats (1 Hz) and MANUAL_CONTROL (10 Hz) when enabled, and records what
    the vehicle says with the time it arrived."""

    def __init__(self, conn, other):
        self.conn, self.other = conn, other
        self.heartbeats = self.control = True
        self._next_hb = self._next_mc = 0.0
        self.last_control_s = self.last_heartbeat_s = None

    def pump(self, seconds: float, until=None):
        end = time.monotonic() + seconds
        while (now := time.monotonic()) < end:
            if now >= self._next_hb:
                self.other.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER,
                                              m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if self.heartbeats:
                    gcs_heartbeat(self.conn)
                    self.last_heartbeat_s = now
                self._next_hb = now + 1.0
            if now >= self._next_mc:
                if self.control:
                    self.conn.mav.manual_control_send(1, 600, 0, 500, 0, 0)
                    self.last_control_s = now
                self._next_mc = now + 0.1
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and from_vehicle(msg) and until and until(msg):
                return time.monotonic(), msg
        return None, None


@pytest.mark.timeout(40)
def test_pilot_input_and_gcs_failsafes_fire_on_time(emulator):
    gcs = connect_client(emulator.mav_port)
    # another system on the link (sysid 42): its heartbeats must not feed anything
    other = mav_client(emulator.mav_port, source_system=42, source_component=191)
    drive = Driver(gcs, other)
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    drive.pump(1.0)
    servo = drive.pump(1.0, until=lambda x: x.get_type() == "SERVO_OUTPUT_RAW")[1]
    assert servo.servo1_raw == 1740  # 1500 + 400 * 0.6

    # 1. pilot input stops, heartbeats go on: "Lost manual control" after FS_PILOT_TIMEOUT
    # (3 s, ArduSub's default)
    drive.control = False
    drive.pump(0.15)
    stopped = drive.last_control_s
    t, text = drive.pump(5.0, until=lambda x: x.get_type() == "STATUSTEXT"
                         and "Lost manual control" in x.text)
    assert text is not None, "pilot-input failsafe did not fire"
    assert 2.9 <= t - stopped <= 3.35, t - stopped
    _, hb = drive.pump(1.5, until=lambda x: x.get_type() == "HEARTBEAT")
    assert hb.base_mode & ARMED and hb.system_status == m.MAV_STATE_CRITICAL
    _, servo = drive.pump(0.5, until=lambda x: x.get_type() == "SERVO_OUTPUT_RAW")
    _, servo = drive.pump(0.5, until=lambda x: x.get_type() == "SERVO_OUTPUT_RAW")
    assert (servo.servo1_raw, servo.servo2_raw) == (1500, 1500)  # thrusters neutral

    # pilot input returns: failsafe clears
    drive.control = True
    _, text = drive.pump(2.0, until=lambda x: x.get_type() == "STATUSTEXT"
                         and "regained" in x.text)
    assert text is not None
    _, hb = drive.pump(1.5, until=lambda x: x.get_type() == "HEARTBEAT"
                       and x.system_status == m.MAV_STATE_ACTIVE)
    assert hb is not None

    # 2. GCS heartbeats stop while MANUAL_CONTROL and the other system's heartbeats go on:
    # disarm after FS_GCS_TIMEOUT (5 s)
    drive.heartbeats = False
    drive.pump(0.05)
    last_hb = drive.last_heartbeat_s
    t, hb = drive.pump(8.0, until=lambda x: x.get_type() == "HEARTBEAT"
                       and not x.base_mode & ARMED)
    assert hb is not None, "GCS failsafe did not disarm"
    assert 4.9 <= t - last_hb <= 5.4, t - last_hb
    assert hb.system_status == m.MAV_STATE_CRITICAL
    # arming is refused until the GCS is back
    drive.control = False
    ack = arm(gcs)
    assert ack.result == m.MAV_RESULT_DENIED
    drive.heartbeats = True
    drive.pump(0.5)
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    gcs.close()
    other.close()
