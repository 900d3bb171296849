"""The details a ground station (QGroundControl, MAVSDK, MAVProxy) reads off a real ArduSub,
against the emulator as a subprocess with a pymavlink GCS on UDP loopback: HEARTBEAT
base_mode 81/209, AUTOPILOT_VERSION, the camera component, the parameters a GCS reads, the
one-time word about MANUAL_CONTROL from a system that is not SYSID_MYGCS, and ArduSub's 3 s
pilot-input timeout."""

from __future__ import annotations

import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    command,
    connect_client,
    gcs_heartbeat,
    mav_client,
    wait_msg,
)
from pymavlink import mavutil

from firmware_emulator.telemetry import FLIGHT_SW_VERSION

m = mavutil.mavlink
CAMERA = m.MAV_COMP_ID_CAMERA


@pytest.fixture
def emulator():
    emu = EmulatorProcess()
    yield emu
    emu.stop()


@pytest.fixture
def gcs(emulator):
    conn = connect_client(emulator.mav_port)
    yield conn
    conn.close()


def read_param(conn, name: str):
    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    return wait_msg(conn, "PARAM_VALUE", 2.0, cond=lambda p: p.param_id == name)


@pytest.mark.timeout(30)
def test_heartbeat_base_mode_is_ardusubs_81_and_209(gcs):
    hb = wait_msg(gcs, "HEARTBEAT", 3.0)
    assert hb.base_mode == 81 and hb.type == m.MAV_TYPE_SUBMARINE
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    hb = wait_msg(gcs, "HEARTBEAT", 3.0, cond=lambda h: h.base_mode != 81,
                  keepalive=lambda: gcs_heartbeat(gcs))
    assert hb.base_mode == 209


@pytest.mark.timeout(30)
def test_autopilot_version_has_real_fields(gcs):
    ack = command(gcs, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    v = wait_msg(gcs, "AUTOPILOT_VERSION", 2.0)
    assert v.flight_sw_version == FLIGHT_SW_VERSION
    assert (v.flight_sw_version >> 24, v.flight_sw_version >> 16 & 0xFF) == (4, 1)
    assert v.flight_sw_version & 0xFF == m.FIRMWARE_VERSION_TYPE_OFFICIAL
    assert v.vendor_id and v.product_id and v.uid
    assert v.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert bytes(v.flight_custom_version) != bytes(8)  # the code's commit


@pytest.mark.timeout(30)
def test_the_camera_component_has_its_heartbeat_and_points_at_the_video(gcs):
    hb = wait_msg(gcs, "HEARTBEAT", 3.0, component=CAMERA)
    assert hb.type == m.MAV_TYPE_CAMERA and hb.autopilot == m.MAV_AUTOPILOT_INVALID
    gcs.mav.command_long_send(1, CAMERA, m.MAV_CMD_REQUEST_MESSAGE, 0,
                              m.MAVLINK_MSG_ID_CAMERA_INFORMATION, 0, 0, 0, 0, 0, 0)
    ack = wait_msg(gcs, "COMMAND_ACK", 2.0, cond=lambda a: a.get_srcComponent() == CAMERA)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    info = wait_msg(gcs, "CAMERA_INFORMATION", 2.0)
    assert info.get_srcComponent() == CAMERA
    assert info.flags & m.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
    # every stream (id 0): the RTP H.264 one for QGroundControl, the Zenoh JPEG one
    gcs.mav.command_long_send(1, CAMERA, m.MAV_CMD_REQUEST_MESSAGE, 0,
                              m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, 0, 0, 0, 0, 0, 0)
    streams = {}
    deadline = time.monotonic() + 3.0
    while len(streams) < 2 and time.monotonic() < deadline:
        s = wait_msg(gcs, "VIDEO_STREAM_INFORMATION", 1.0)
        if s is not None:
            assert s.get_srcComponent() == CAMERA and s.count == 2
            streams[s.stream_id] = s
    assert streams[1].uri == "udp://127.0.0.1:5600"
    assert streams[1].type == m.VIDEO_STREAM_TYPE_RTPUDP
    assert streams[1].encoding == m.VIDEO_STREAM_ENCODING_H264
    assert streams[2].uri == "zenoh:garbi/garbi/camera/image"
    # one stream by id (legacy command); anything else is not the camera's
    gcs.mav.command_long_send(1, CAMERA, m.MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION, 0,
                              2, 0, 0, 0, 0, 0, 0)
    s = wait_msg(gcs, "VIDEO_STREAM_INFORMATION", 2.0)
    assert s.stream_id == 2
    gcs.mav.command_long_send(1, CAMERA, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                              0)
    ack = wait_msg(gcs, "COMMAND_ACK", 2.0, cond=lambda a: a.command == 400)
    assert ack.result == m.MAV_RESULT_UNSUPPORTED and ack.get_srcComponent() == CAMERA
    hb = wait_msg(gcs, "HEARTBEAT", 2.0)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED  # the camera did not arm it


@pytest.mark.timeout(30)
def test_the_parameters_a_gcs_reads_exist_with_ardusubs_meaning(gcs):
    assert read_param(gcs, "SYSID_THISMAV").param_value == 1
    assert read_param(gcs, "FRAME_CONFIG").param_value == 7
    assert read_param(gcs, "SYSID_MYGCS").param_value == 255
    assert read_param(gcs, "FS_PILOT_TIMEOUT").param_value == 3.0
    # real time: ArduSub's SRn_ defaults on every link
    expected = {"RAW_SENS": 2, "EXT_STAT": 2, "RC_CHAN": 2, "RAW_CTRL": 0, "POSITION": 3,
                "EXTRA1": 10, "EXTRA2": 10, "EXTRA3": 3, "PARAMS": 0, "ADSB": 0}
    for group, hz in expected.items():
        p = read_param(gcs, f"SR0_{group}")
        assert p.param_value == hz and p.param_type == m.MAV_PARAM_TYPE_INT32, group
    gcs.mav.param_set_send(1, 1, b"SYSID_THISMAV", 7, m.MAV_PARAM_TYPE_INT32)
    assert wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "read-only" in t.text)
    assert read_param(gcs, "SYSID_THISMAV").param_value == 1


@pytest.mark.timeout(30)
def test_manual_control_from_another_system_is_dropped_but_said_once(emulator, gcs):
    mavsdk_like = mav_client(emulator.mav_port, source_system=245)
    try:
        for _ in range(5):
            mavsdk_like.mav.manual_control_send(1, 500, 0, 500, 0, 0)
            time.sleep(0.05)
        text = wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "245" in t.text)
        assert text is not None and "SYSID_MYGCS" in text.text
        for _ in range(5):
            mavsdk_like.mav.manual_control_send(1, 500, 0, 500, 0, 0)
            time.sleep(0.05)
        assert wait_msg(gcs, "STATUSTEXT", 1.0, cond=lambda t: "245" in t.text) is None
    finally:
        mavsdk_like.close()


@pytest.mark.timeout(30)
def test_pilot_input_times_out_after_ardusubs_three_seconds(gcs):
    """An interactive arm (typed in MAVProxy, no joystick yet) is not cut after 1 s."""
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
    armed_at = time.monotonic()
    early = wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "Lost manual control" in t.text,
                     keepalive=lambda: gcs_heartbeat(gcs))
    assert early is None
    late = wait_msg(gcs, "STATUSTEXT", 6.0, cond=lambda t: "Lost manual control" in t.text,
                    keepalive=lambda: gcs_heartbeat(gcs))
    assert late is not None and time.monotonic() - armed_at >= 2.5
