"""The emulator as a MAVLink vehicle, driven by a real pymavlink client over loopback UDP."""

from __future__ import annotations

import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    command,
    connect_client,
    count_messages,
    drain,
    gcs_heartbeat,
    latest,
    wait_msg,
    zenoh_get_json,
    zenoh_session,
)
from pymavlink import mavutil

from garbi_hil.contract.zenoh_keys import VehicleKeys

m = mavutil.mavlink
K = VehicleKeys()


@pytest.fixture(scope="module")
def emulator():
    emu = EmulatorProcess("--seed", "3")
    yield emu
    assert emu.stop() == 0


@pytest.fixture()
def gcs(emulator):
    conn = connect_client(emulator.mav_port)
    yield conn
    arm(conn, 0.0)  # leave the vehicle disarmed for the next test
    conn.close()


def send_for(conn, seconds: float, x: int = 0, r: int = 0, rate_hz: float = 10.0) -> None:
    """MANUAL_CONTROL (and a GCS heartbeat each second) for ``seconds`` at ``rate_hz``."""
    end = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < end:
        if time.monotonic() >= next_hb:
            gcs_heartbeat(conn)
            next_hb = time.monotonic() + 1.0
        conn.mav.manual_control_send(1, x, 0, 500, r, 0)
        time.sleep(1.0 / rate_hz)


@pytest.mark.timeout(20)
def test_heartbeat_is_an_ardusub_submarine(gcs):
    hb = wait_msg(gcs, "HEARTBEAT", 3.0)
    assert hb.type == m.MAV_TYPE_SUBMARINE
    assert hb.autopilot == m.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == m.MAV_STATE_STANDBY
    assert hb.get_header().srcComponent == 1
    # 1 Hz
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 2.6:
        if wait_msg(gcs, "HEARTBEAT", 1.5) is not None:
            n += 1
    assert 2 <= n <= 4


@pytest.mark.timeout(20)
def test_manual_control_is_ignored_while_disarmed(gcs):
    send_for(gcs, 1.0, x=1000, r=300)
    drain(gcs)
    pos = latest(gcs, "LOCAL_POSITION_NED", 0.5)
    assert pos is not None
    assert pos.x == 0.0 and pos.y == 0.0 and pos.vx == 0.0
    servo = latest(gcs, "SERVO_OUTPUT_RAW", 0.3)
    assert (servo.servo1_raw, servo.servo2_raw) == (1500, 1500)


@pytest.mark.timeout(20)
def test_arm_ack_and_manual_control_moves_the_vehicle(gcs):
    ack = arm(gcs)
    assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
    hb = wait_msg(gcs, "HEARTBEAT", 2.0, cond=lambda h: h.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == m.MAV_STATE_ACTIVE
    start = latest(gcs, "LOCAL_POSITION_NED", 0.3)
    send_for(gcs, 1.5, x=1000)
    pos = latest(gcs, "LOCAL_POSITION_NED", 0.15)
    assert pos.x - start.x > 0.4, (start, pos)  # ~1.5 m/s top speed, 0.15 s lag
    assert pos.vx > 0.5 and abs(pos.y - start.y) < 1e-6
    servo = latest(gcs, "SERVO_OUTPUT_RAW", 0.25)
    assert (servo.servo1_raw, servo.servo2_raw) == (1900, 1900)
    assert (servo.servo3_raw, servo.servo4_raw, servo.servo5_raw) == (1500, 1500, 1500)
    # out-of-range values are clamped: x=5000 acts as 1000, r=-3000 as -1000
    send_for(gcs, 0.6, x=5000, r=-3000)
    servo = latest(gcs, "SERVO_OUTPUT_RAW", 0.25)
    assert (servo.servo1_raw, servo.servo2_raw) == (1500, 1900)  # port 0, stbd +1
    att = latest(gcs, "ATTITUDE", 0.2)
    assert att.yawspeed < -0.05  # r < 0 turns the nose to port
    ack = arm(gcs, 0.0)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    assert wait_msg(gcs, "HEARTBEAT", 2.0,
                    cond=lambda h: not h.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED) is not None


@pytest.mark.timeout(20)
def test_arm_with_a_bad_param1_is_denied_with_a_reason(gcs):
    ack = arm(gcs, float("nan"))
    assert ack.result == m.MAV_RESULT_DENIED
    text = wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t: "Arm" in t.text)
    assert text is not None
    ack = command(gcs, 31999)  # not a command the vehicle knows
    assert ack.result == m.MAV_RESULT_UNSUPPORTED


def read_param(conn, name: str):
    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    return wait_msg(conn, "PARAM_VALUE", 2.0, cond=lambda p: p.param_id == name)


@pytest.mark.timeout(20)
def test_parameter_get_and_set(gcs):
    assert read_param(gcs, "FS_PILOT_TIMEOUT").param_value == pytest.approx(3.0)  # ArduSub
    assert read_param(gcs, "FS_GCS_TIMEOUT").param_value == pytest.approx(5.0)
    assert read_param(gcs, "CAM_HFOV_DEG").param_value == pytest.approx(57.0)
    gcs.mav.param_set_send(1, 1, b"FS_GCS_TIMEOUT", 7.5, m.MAV_PARAM_TYPE_REAL32)
    echo = wait_msg(gcs, "PARAM_VALUE", 2.0, cond=lambda p: p.param_id == "FS_GCS_TIMEOUT")
    assert echo.param_value == 7.5
    assert read_param(gcs, "FS_GCS_TIMEOUT").param_value == 7.5
    # out of range, NaN, read-only: refused, the value does not change
    for name, value in (("FS_GCS_TIMEOUT", -3.0), ("FS_GCS_TIMEOUT", float("nan")),
                        ("CAM_HFOV_DEG", 60.0)):
        gcs.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
        assert wait_msg(gcs, "STATUSTEXT", 2.0, cond=lambda t, n=name: n in t.text) is not None
    assert read_param(gcs, "FS_GCS_TIMEOUT").param_value == 7.5
    assert read_param(gcs, "CAM_HFOV_DEG").param_value == pytest.approx(57.0)
    gcs.mav.param_set_send(1, 1, b"FS_GCS_TIMEOUT", 5.0, m.MAV_PARAM_TYPE_REAL32)
    assert wait_msg(gcs, "PARAM_VALUE", 2.0, cond=lambda p: p.param_id == "FS_GCS_TIMEOUT"
                    and p.param_value == 5.0) is not None
    # the whole list, indexed
    drain(gcs)
    gcs.mav.param_request_list_send(1, 1)
    seen = {}
    first = wait_msg(gcs, "PARAM_VALUE", 2.0)
    seen[first.param_index] = first.param_id
    while len(seen) < first.param_count:
        p = wait_msg(gcs, "PARAM_VALUE", 1.0)
        assert p is not None, f"only {len(seen)} of {first.param_count} parameters"
        seen[p.param_index] = p.param_id
    assert {"FS_PILOT_TIMEOUT", "FS_GCS_TIMEOUT", "FS_PILOT_INPUT", "FS_GCS_ENABLE",
            "SIM_SURGE_MASS", "SIM_THR_MAX_N", "CAM_HFOV_DEG", "CAM_RATE_HZ"} <= set(
        seen.values())


@pytest.mark.timeout(30)
def test_message_interval_request_message_and_timesync(gcs):
    attitude = m.MAVLINK_MSG_ID_ATTITUDE
    drain(gcs)
    assert 8 <= count_messages(gcs, "ATTITUDE", 1.0) <= 12  # default 10 Hz
    ack = command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 500_000)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    drain(gcs)
    assert 3 <= count_messages(gcs, "ATTITUDE", 2.0) <= 5  # 2 Hz
    command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1)
    drain(gcs)
    assert count_messages(gcs, "ATTITUDE", 0.6) == 0
    gcs.mav.command_long_send(1, 1, m.MAV_CMD_GET_MESSAGE_INTERVAL, 0, attitude, 0, 0, 0, 0, 0, 0)
    assert wait_msg(gcs, "MESSAGE_INTERVAL", 2.0).interval_us == -1
    command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0)
    drain(gcs)
    assert count_messages(gcs, "ATTITUDE", 1.0) >= 8
    # REQUEST_MESSAGE: camera and video stream name the Zenoh keys
    ack = command(gcs, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_CAMERA_INFORMATION)
    assert ack.result == m.MAV_RESULT_ACCEPTED
    info = wait_msg(gcs, "CAMERA_INFORMATION", 2.0)
    assert (info.resolution_h, info.resolution_v) == (320, 240)
    assert info.flags & m.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM
    assert info.cam_definition_uri == f"zenoh:{K.info}"
    # stream 2 is the Zenoh JPEG source (stream 1 the RTP H.264 one)
    command(gcs, m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_VIDEO_STREAM_INFORMATION, 2)
    video = wait_msg(gcs, "VIDEO_STREAM_INFORMATION", 2.0)
    assert video.uri == f"zenoh:{K.image}"
    assert video.framerate == pytest.approx(12.5)
    assert command(gcs, m.MAV_CMD_REQUEST_MESSAGE, 9999).result == m.MAV_RESULT_UNSUPPORTED
    # TIMESYNC: a request (tc1 = 0) gets ts1 echoed and the vehicle's clock in tc1
    gcs.mav.timesync_send(0, 123456789)
    reply = wait_msg(gcs, "TIMESYNC", 2.0, cond=lambda t: t.ts1 == 123456789)
    assert reply is not None and reply.tc1 > 0
    # SYSTEM_TIME carries the wall clock and the simulated boot time
    st = wait_msg(gcs, "SYSTEM_TIME", 2.0)
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 5.0 and st.time_boot_ms > 0


@pytest.mark.timeout(30)
def test_fuzzed_datagrams_are_counted_and_change_nothing(gcs, emulator):
    """A few thousand random, truncated and corrupted datagrams, and well-formed messages
    with garbage content; the vehicle still answers and its state is as before."""
    import random
    import socket

    rng = random.Random(1234)
    with zenoh_session(emulator.zenoh_endpoint) as session:  # robot at rest at the origin
        ok, state = zenoh_get_json(session, K.reset, {"seed": 1})
    assert ok and state["robot"]["surge_mps"] == 0.0
    time.sleep(0.3)
    drain(gcs)
    before_status = latest(gcs, "SYS_STATUS", 1.2)
    before_pos = latest(gcs, "LOCAL_POSITION_NED", 0.3)
    before_params = {n: read_param(gcs, n).param_value for n in
                     ("FS_PILOT_TIMEOUT", "FS_GCS_TIMEOUT", "SIM_SURGE_MASS", "SYSID_MYGCS")}
    valid = []
    mav = gcs.mav
    for _ in range(50):
        valid.append(mav.manual_control_encode(1, 1000, 0, 500, 0, 0).pack(mav))
        valid.append(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))
        valid.append(mav.param_set_encode(1, 1, b"FS_GCS_TIMEOUT", 0.6, 9).pack(mav))
    bad = []
    for _ in range(2000):  # random bytes, some starting with a MAVLink magic
        n = rng.randint(1, 300)
        data = bytearray(rng.getrandbits(8) for _ in range(n))
        if rng.random() < 0.5:
            data[0] = rng.choice((0xFD, 0xFE))
        bad.append(bytes(data))
    for _ in range(1000):  # valid packets cut short
        pkt = rng.choice(valid)
        bad.append(pkt[: rng.randint(1, len(pkt) - 1)])
    for _ in range(500):  # valid packets with one byte flipped (CRC no longer matches)
        pkt = bytearray(rng.choice(valid))
        i = rng.randrange(3, len(pkt))
        pkt[i] ^= 1 + rng.randrange(255)
        bad.append(bytes(pkt))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i, data in enumerate(bad):
            sock.sendto(data, ("127.0.0.1", emulator.mav_port))
            if i % 25 == 0:
                time.sleep(0.002)  # stay well under the receiver's socket buffer
        # well-formed messages with invalid content (counted in errors_count4)
        garbage = [mav.manual_control_encode(1, 32767, 0, 500, 32767, 0),  # "invalid" axes
                   mav.param_set_encode(1, 1, b"\xff\xfeNOT_A_PARAM", 1.0, 9),
                   mav.command_long_encode(1, 1, 400, 0, float("nan"), 0, 0, 0, 0, 0, 0),
                   mav.command_long_encode(1, 1, 400, 0, 7.0, 0, 0, 0, 0, 0, 0)]
        for msg in garbage:
            sock.sendto(msg.pack(mav), ("127.0.0.1", emulator.mav_port))
    finally:
        sock.close()
    time.sleep(0.5)
    drain(gcs)
    # still answers, and nothing moved or changed
    assert read_param(gcs, "FS_PILOT_TIMEOUT") is not None
    gcs.mav.timesync_send(0, 42)
    assert wait_msg(gcs, "TIMESYNC", 2.0, cond=lambda t: t.ts1 == 42) is not None
    hb = wait_msg(gcs, "HEARTBEAT", 2.0)
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    pos = latest(gcs, "LOCAL_POSITION_NED", 0.3)
    assert (pos.x, pos.y, pos.vx) == (before_pos.x, before_pos.y, before_pos.vx) == (0, 0, 0)
    after_params = {n: read_param(gcs, n).param_value for n in before_params}
    assert after_params == before_params
    status = latest(gcs, "SYS_STATUS", 1.2)
    counted = status.errors_count1 - before_status.errors_count1
    assert 0.99 * len(bad) <= counted <= len(bad)
    assert status.errors_count4 - before_status.errors_count4 >= 3
    assert status.errors_comm - before_status.errors_comm >= counted + 3
    # and it still arms on a real command, from a GCS that is alive (a real one beats at
    # 1 Hz; this test sent no heartbeat while fuzzing, which on a slow machine outlasts
    # FS_GCS_TIMEOUT and rightly fails the pre-arm check)
    gcs_heartbeat(gcs)
    assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
