"""What real ground stations (MAVProxy, QGC) expect of an ArduSub-like vehicle, checked with
a pymavlink client: modes, RC overrides, FTP, home position, fence health bits,
ARMING_CHECK. tests/emulator/test_mavproxy.py runs MAVProxy itself."""

from __future__ import annotations

import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    command,
    connect_client,
    drain,
    gcs_heartbeat,
    latest,
    mav_client,
    wait_msg,
)
from pymavlink import mavutil

m = mavutil.mavlink
ARMED = m.MAV_MODE_FLAG_SAFETY_ARMED
CUSTOM = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
IGNORE = 65535


@pytest.fixture(scope="module")
def emulator():
    emu = EmulatorProcess("--seed", "4")
    yield emu
    assert emu.stop() == 0


@pytest.fixture()
def gcs(emulator):
    conn = connect_client(emulator.mav_port)
    yield conn
    command(conn, m.MAV_CMD_DO_SET_MODE, CUSTOM, 19)
    arm(conn, 0.0)
    conn.close()


def heartbeat(conn, cond=None, timeout: float = 2.5):
    return wait_msg(conn, "HEARTBEAT", timeout, cond=cond,
                    keepalive=lambda: gcs_heartbeat(conn))


@pytest.mark.timeout(30)
def test_ardusub_modes_by_command_and_by_set_mode(gcs):
    assert heartbeat(gcs).custom_mode == 19  # MANUAL
    names = mavutil.mode_mapping_bynumber(m.MAV_TYPE_SUBMARINE)
    for number in (0, 2, 16, 1, 21, 9, 19):  # STABILIZE ALT_HOLD POSHOLD ACRO SURFTRAK ...
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, CUSTOM, number)
        assert ack.result == m.MAV_RESULT_ACCEPTED, names.get(number, number)
        assert heartbeat(gcs, cond=lambda h, n=number: h.custom_mode == n) is not None
    gcs.mav.set_mode_send(1, CUSTOM, 2)  # the SET_MODE message, as older ground stations
    assert heartbeat(gcs, cond=lambda h: h.custom_mode == 2) is not None
    # modes the emulator cannot fly are refused with a reason; the mode stays
    for number in (3, 4, 7, 20):
        ack = command(gcs, m.MAV_CMD_DO_SET_MODE, CUSTOM, number)
        assert ack.result == m.MAV_RESULT_FAILED
        text = wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "Mode" in t.text)
        assert text is not None
    assert command(gcs, m.MAV_CMD_DO_SET_MODE, CUSTOM, 42).result == m.MAV_RESULT_FAILED
    assert command(gcs, m.MAV_CMD_DO_SET_MODE, 0, 19).result == m.MAV_RESULT_UNSUPPORTED
    assert heartbeat(gcs).custom_mode == 2


def servos(conn, duration: float = 0.35):
    servo = latest(conn, "SERVO_OUTPUT_RAW", duration)
    return servo.servo1_raw, servo.servo2_raw


def rc(conn, ch4: int, ch5: int, seconds: float, rate_hz: float = 10.0) -> None:
    end = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            gcs_heartbeat(conn)
            next_hb = time.monotonic() + 1.0
        conn.mav.rc_channels_override_send(1, 1, 0, 0, 0, ch4, ch5, 0, 0, 0)
        time.sleep(1.0 / rate_hz)


@pytest.mark.timeout(40)
def test_rc_overrides_drive_with_ardusub_channels_and_feed_the_failsafe(gcs, emulator):
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    rc(gcs, 0, 1700, 1.5)  # forward on channel 5, yaw released
    assert servos(gcs) == (1700, 1700)
    # no "Lost manual control": the overrides fed the pilot-input failsafe all along
    hb = wait_msg(gcs, "HEARTBEAT", 2.5, keepalive=lambda: gcs.mav.rc_channels_override_send(
        1, 1, 0, 0, 0, 0, 1700, 0, 0, 0))
    assert hb.base_mode & ARMED and hb.system_status == m.MAV_STATE_ACTIVE
    assert latest(gcs, "LOCAL_POSITION_NED", 0.2).vx > 0.1
    rc(gcs, 1300, IGNORE, 0.6)  # yaw to port on channel 4, forward unchanged
    assert servos(gcs) == (1500, 1900)  # port 0.5 - 0.5, starboard 0.5 + 0.5
    rc(gcs, 1000, 2500, 0.6)  # beyond 1100-1900: clamped
    assert servos(gcs) == (1500, 1900)
    rc(gcs, 0, 0, 0.6)  # both released: neutral
    assert servos(gcs) == (1500, 1500)
    # from another system: ignored (it does not drive, it does not feed the failsafe)
    other = mav_client(emulator.mav_port, source_system=42, source_component=1)
    end = time.monotonic() + 1.6
    while time.monotonic() < end:
        gcs_heartbeat(gcs)
        other.mav.rc_channels_override_send(1, 1, 0, 0, 0, 1500, 1900, 0, 0, 0)
        time.sleep(0.1)
    assert wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "Lost manual control" in t.text)
    assert servos(gcs) == (1500, 1500)
    # in SURFACE the thrusters stay neutral whatever the pilot sends
    rc(gcs, 0, 1900, 0.5)
    assert command(gcs, m.MAV_CMD_DO_SET_MODE, CUSTOM, 9).result == m.MAV_RESULT_ACCEPTED
    rc(gcs, 0, 1900, 0.6)
    assert servos(gcs) == (1500, 1500)
    assert command(gcs, m.MAV_CMD_DO_SET_MODE, CUSTOM, 19).result == m.MAV_RESULT_ACCEPTED
    rc(gcs, 0, 1900, 0.6)
    assert servos(gcs) == (1900, 1900)
    other.close()


@pytest.mark.timeout(20)
def test_ftp_is_refused_at_once_so_parameters_come_by_the_parameter_protocol(gcs):
    # OpenFileRO "@PARAM/param.pck", as MAVProxy and QGC ask first
    name = b"@PARAM/param.pck"
    payload = bytearray(251)
    payload[0:2] = (7).to_bytes(2, "little")
    payload[2], payload[3], payload[4] = 0, 4, len(name)
    payload[12:12 + len(name)] = name
    t0 = time.monotonic()
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(payload))
    reply = wait_msg(gcs, "FILE_TRANSFER_PROTOCOL", 2.0)
    assert reply is not None and time.monotonic() - t0 < 1.0
    p = bytes(reply.payload)
    assert (reply.target_system, reply.target_component) == (255, 190)
    assert int.from_bytes(p[0:2], "little") == 8  # request seq + 1
    assert (p[3], p[4], p[5], p[12]) == (129, 1, 4, 10)  # NAK, 1 byte, OpenFileRO, not found
    payload[3] = 1  # TerminateSession: ACK
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(payload))
    assert bytes(wait_msg(gcs, "FILE_TRANSFER_PROTOCOL", 2.0).payload)[3] == 128


@pytest.mark.timeout(20)
def test_home_position_fence_health_and_arming_checks(gcs):
    ack = command(gcs, m.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    home = wait_msg(gcs, "HOME_POSITION", 2.0)
    assert home is not None and (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    command(gcs, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_HOME_POSITION)
    assert wait_msg(gcs, "HOME_POSITION", 2.0) is not None
    status = latest(gcs, "SYS_STATUS", 1.2, keepalive=lambda: gcs_heartbeat(gcs))
    fence = m.MAV_SYS_STATUS_GEOFENCE
    for field in ("present", "enabled", "health"):
        assert getattr(status, f"onboard_control_sensors_{field}") & fence, field
    gcs.mav.param_request_read_send(1, 1, b"ARMING_CHECK", -1)
    assert wait_msg(gcs, "PARAM_VALUE", 2.0,
                    cond=lambda p: p.param_id == "ARMING_CHECK").param_value == 1


def set_param(conn, name: str, value: float) -> None:
    conn.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
    echo = wait_msg(conn, "PARAM_VALUE", 2.0, cond=lambda p: p.param_id == name)
    assert echo is not None and echo.param_value == value, (name, echo)


@pytest.mark.timeout(40)
def test_forced_arm_and_arming_check_skip_the_gcs_heartbeat_pre_arm_check(emulator):
    """The GCS was seen, then fell silent for longer than FS_GCS_TIMEOUT (shortened here,
    with the GCS failsafe set to warn so that a forced arm is not disarmed at once)."""
    gcs = connect_client(emulator.mav_port)
    set_param(gcs, "FS_GCS_ENABLE", 1)
    set_param(gcs, "FS_GCS_TIMEOUT", 0.5)
    time.sleep(0.8)
    drain(gcs)
    ack = arm(gcs)
    assert ack.result == m.MAV_RESULT_DENIED
    assert wait_msg(gcs, "STATUSTEXT", 1.0, cond=lambda t: "GCS heartbeat" in t.text)
    assert command(gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989).result == \
        m.MAV_RESULT_ACCEPTED  # forced
    assert wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "GCS failsafe" in t.text)
    assert arm(gcs, 0.0).result == m.MAV_RESULT_ACCEPTED
    gcs_heartbeat(gcs)  # clears the failsafe; then silent again
    set_param(gcs, "ARMING_CHECK", 0)
    time.sleep(0.8)
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    assert arm(gcs, 0.0).result == m.MAV_RESULT_ACCEPTED
    gcs_heartbeat(gcs)
    for name, value in (("ARMING_CHECK", 1), ("FS_GCS_TIMEOUT", 5.0), ("FS_GCS_ENABLE", 2)):
        set_param(gcs, name, value)
    gcs.close()
