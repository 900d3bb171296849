"""Issue 8, emulator side: each defect with real peers (pymavlink sockets, a second Zenoh
session, raw TCP and UDP sockets), against the emulator as a process."""

from __future__ import annotations

import hashlib
import json
import math
import socket
import struct
import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    command,
    connect_client,
    count_messages,
    drain,
    free_port,
    gcs_heartbeat,
    latest,
    mav_client,
    wait_msg,
    zenoh_get_json,
    zenoh_session,
)
from pymavlink import mavutil

from garbi_hil.contract.zenoh_keys import VehicleKeys

m = mavutil.mavlink
K = VehicleKeys()
ARMED = m.MAV_MODE_FLAG_SAFETY_ARMED
PASSPHRASE = "replay across links"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()


def read_param(conn, name: str, timeout: float = 2.0):
    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
    return wait_msg(conn, "PARAM_VALUE", timeout, cond=lambda p: p.param_id == name)


def set_param(conn, name: str, value: float):
    """PARAM_SET; returns (the PARAM_VALUE echo, STATUSTEXTs seen meanwhile)."""
    drain(conn)
    conn.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
    texts = []

    def seen(msg):
        if msg.get_type() == "STATUSTEXT":
            texts.append(msg.text)
            return False
        return msg.param_id == name

    echo = wait_msg(conn, ["PARAM_VALUE", "STATUSTEXT"], 2.0, cond=seen)
    return echo, texts


def packed_heartbeat(sysid: int = 255, compid: int = 190) -> bytes:
    mav = mavutil.mavlink.MAVLink(None, sysid, compid)
    return mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)


# ------------------------------------------------------------------ 8.1 tcpin clients
@pytest.mark.timeout(60)
def test_tcpin_link_survives_ground_stations_that_leave():
    """A GCS connects, sends a HEARTBEAT and goes: with an orderly close, and with a reset
    (SO_LINGER 0). Each time the link listens again and serves the next GCS."""
    port = free_port()
    emu = EmulatorProcess(mavlink=[f"tcpin:127.0.0.1:{port}"])
    try:
        for how in ("reset", "close", "reset", "reset-after-reading", "close"):
            raw = socket.create_connection(("127.0.0.1", port), timeout=3.0)
            raw.sendall(packed_heartbeat())
            if how == "reset-after-reading":
                raw.recv(1024)  # the vehicle is mid-stream to us
            if how.startswith("reset"):
                raw.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            else:
                raw.shutdown(socket.SHUT_RDWR)
            raw.close()
            time.sleep(0.3)
            assert emu.alive(), f"emulator died after a client {how}: {emu.stderr_text()}"
            gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                             source_component=190)
            try:
                gcs_heartbeat(gcs)
                assert wait_msg(gcs, "HEARTBEAT", 5.0) is not None, how
                gcs.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
                assert wait_msg(gcs, "PARAM_VALUE", 3.0) is not None, how
            finally:
                gcs.close()
            time.sleep(0.2)
        assert emu.alive()
        assert "client left" in emu.stderr_text()
    finally:
        assert emu.stop() == 0


@pytest.mark.timeout(60)
def test_a_silent_or_unsigned_tcp_client_cannot_hold_the_only_slot(tmp_path):
    """With signing on, a peer connects to tcpin: and sends nothing acceptable (unsigned
    heartbeats): once it has been silent for TCP_IDLE_S, a waiting signed GCS gets in."""
    key_file = tmp_path / "key"
    key_file.write_text(PASSPHRASE)
    port = free_port()
    emu = EmulatorProcess("--signing-key", str(key_file), mavlink=[f"tcpin:127.0.0.1:{port}"])
    squatter = gcs = None
    try:
        squatter = socket.create_connection(("127.0.0.1", port), timeout=3.0)
        squatter.sendall(packed_heartbeat())  # unsigned: refused, so it does not count
        time.sleep(0.5)
        gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                         source_component=190)
        gcs.setup_signing(KEY, sign_outgoing=True)
        t0 = time.monotonic()
        hb = wait_msg(gcs, "HEARTBEAT", 12.0, keepalive=lambda: gcs_heartbeat(gcs))
        assert hb is not None and hb.get_signed(), emu.stderr_text()
        assert time.monotonic() - t0 < 8.0
        assert "a newcomer waits" in emu.stderr_text()
        gcs.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
        assert wait_msg(gcs, "PARAM_VALUE", 3.0) is not None
        # the served GCS keeps its place: it keeps being heard
        time.sleep(6.0)
        assert wait_msg(gcs, "HEARTBEAT", 3.0, keepalive=lambda: gcs_heartbeat(gcs))
    finally:
        for c in (squatter, gcs):
            if c is not None:
                c.close()
        assert emu.stop() == 0


# ------------------------------------------------------------------ 8.2 replay across links
@pytest.mark.timeout(60)
def test_a_signed_packet_captured_on_one_link_is_refused_on_another(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text(PASSPHRASE)
    a_port, b_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    emu = EmulatorProcess("--signing-key", str(key_file),
                          mavlink=[f"udpin:127.0.0.1:{a_port}", f"udpin:127.0.0.1:{b_port}"])
    a = b = None
    try:
        a = connect_client(a_port, key=KEY)
        b = connect_client(b_port, source_component=191, key=KEY)  # another stream
        packet = a.mav.command_long_encode(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                           m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                           0, 0, 0, 0, 0, 0).pack(a.mav)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            raw.sendto(packet, ("127.0.0.1", a_port))  # genuine, on link A
            assert wait_msg(a, "AUTOPILOT_VERSION", 2.0) is not None
            before = latest(b, "SYS_STATUS", 1.2, keepalive=lambda: gcs_heartbeat(b))
            drain(b)
            raw.sendto(packet, ("127.0.0.1", b_port))  # captured, replayed on link B
            assert wait_msg(b, "AUTOPILOT_VERSION", 1.5) is None, "replay accepted"
        finally:
            raw.close()
        after = latest(b, "SYS_STATUS", 1.2, keepalive=lambda: gcs_heartbeat(b))
        assert after.errors_count3 - before.errors_count3 >= 1
    finally:
        for c in (a, b):
            if c is not None:
                c.close()
        assert emu.stop() == 0


# ------------------------------------------------------------------ 8.3 non-finite physics
@pytest.mark.timeout(60)
def test_an_unstable_model_parameter_is_refused_and_the_vehicle_stays_up():
    emu = EmulatorProcess()
    try:
        gcs = connect_client(emu.mav_port)
        echo, texts = set_param(gcs, "SIM_YAW_INERTIA", 0.1)
        assert echo is not None and echo.param_value == 50.0, echo  # unchanged
        assert any("SIM_YAW_INERTIA" in t for t in texts), texts
        assert read_param(gcs, "SIM_YAW_INERTIA").param_value == 50.0
        assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            gcs.mav.manual_control_send(1, 0, 0, 500, 1000, 0)
            time.sleep(0.05)
        att = latest(gcs, "ATTITUDE", 0.3)
        assert emu.alive(), emu.stderr_text()
        assert att is not None and math.isfinite(att.yawspeed) and att.yawspeed > 0.1
        arm(gcs, 0.0)
        gcs.close()
    finally:
        assert emu.stop() == 0


WILD_RESETS = [{"robot": {"yaw_rate_rps": 1000}, "seed": 1},
               {"robot": {"surge_mps": 1e308}, "seed": 1},
               {"robot": {"x_m": 1e308}, "seed": 1},
               {"robot": {"surge_mps": -50.0}},
               {"target": {"x_m": 1e300, "y_m": 0.0}}]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("lockstep", [False, True])
def test_resets_beyond_the_model_are_refused_and_telemetry_goes_on(lockstep):
    emu = EmulatorProcess(*(["--lockstep"] if lockstep else []))
    try:
        gcs = connect_client(emu.mav_port)
        assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
        with zenoh_session(emu.zenoh_endpoint) as session:
            for request in WILD_RESETS:
                ok, reply = zenoh_get_json(session, K.reset, request)
                assert not ok and "error" in reply, (request, reply)
            ok, state = zenoh_get_json(session, K.reset, {"seed": 1, "robot": {
                "yaw_rate_rps": 0.5, "surge_mps": 0.5}})
            assert ok, state
        for _ in range(15):
            gcs.mav.manual_control_send(1, 500, 0, 500, 200, 0)
            time.sleep(0.1)
        pos = latest(gcs, "LOCAL_POSITION_NED", 0.3)
        assert emu.alive(), emu.stderr_text()
        assert pos is not None and all(math.isfinite(v) for v in (pos.x, pos.y, pos.vx))
        assert pos.x > 0.1
        gcs.close()
    finally:
        assert emu.stop() == 0


# ------------------------------------------------------------------ 8.4 PARAM_SET flood
@pytest.mark.timeout(60)
def test_a_flood_of_rendering_parameter_sets_does_not_stall_the_vehicle():
    """Forty PARAM_SETs a second of the four rendering parameters, from a system that is not
    the GCS, for 6 s: heartbeats and simulated time keep pace with the wall clock."""
    emu = EmulatorProcess()
    try:
        gcs = connect_client(emu.mav_port)
        flood = mav_client(emu.mav_port, source_system=77, source_component=1)
        names = [b"CAM_NOISE", b"CAM_LIGHT", b"CAM_BLUR", b"CAM_TURBIDITY"]
        values = [(2.0, 9.0), (0.8, 1.2), (0.0, 0.5), (0.0, 0.2)]
        drain(gcs)
        heartbeats, boot_ms = [], []
        t0 = time.monotonic()
        k = 0
        next_set = next_hb = t0
        while (now := time.monotonic()) - t0 < 6.0:
            if now >= next_set:
                i = k % 4
                flood.mav.param_set_send(1, 1, names[i], values[i][(k // 4) % 2],
                                         m.MAV_PARAM_TYPE_REAL32)
                k += 1
                next_set += 0.025
            if now >= next_hb:
                gcs_heartbeat(gcs)
                next_hb += 1.0
            msg = gcs.recv_match(type=["HEARTBEAT", "ATTITUDE"], blocking=True, timeout=0.01)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            if msg.get_type() == "HEARTBEAT":
                heartbeats.append(time.monotonic())
            else:
                boot_ms.append((time.monotonic(), msg.time_boot_ms))
        assert k >= 200
        assert len(heartbeats) >= 5, f"{len(heartbeats)} heartbeats in 6 s"
        (w0, s0), (w1, s1) = boot_ms[0], boot_ms[-1]
        rate = (s1 - s0) / 1e3 / (w1 - w0)
        assert 0.9 <= rate <= 1.1, f"simulated time ran at {rate:.2f} x real time"
        gaps = [b[0] - a[0] for a, b in zip(boot_ms, boot_ms[1:], strict=False)]
        assert max(gaps) < 0.4, f"telemetry stalled for {max(gaps):.2f} s"
        assert read_param(gcs, "CAM_NOISE").param_value in (2.0, 9.0)
        gcs.close()
        flood.close()
    finally:
        assert emu.stop() == 0


# ------------------------------------------------------------------ 8.5 message intervals
@pytest.mark.timeout(60)
def test_message_intervals_out_of_range_are_rounded_up_or_refused():
    emu = EmulatorProcess()
    try:
        gcs = connect_client(emu.mav_port)
        attitude = m.MAVLINK_MSG_ID_ATTITUDE
        # 0.4 us: raised to one control period, and the ACK says what was applied
        ack = command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0.4)
        assert ack.result == m.MAV_RESULT_ACCEPTED and ack.result_param2 == 100_000
        drain(gcs)
        assert 8 <= count_messages(gcs, "ATTITUDE", 1.0) <= 12
        # 1e12 us does not fit MESSAGE_INTERVAL's int32: refused, and GET still answers
        ack = command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 1e12)
        assert ack.result == m.MAV_RESULT_DENIED
        gcs.mav.command_long_send(1, 1, m.MAV_CMD_GET_MESSAGE_INTERVAL, 0, attitude,
                                  0, 0, 0, 0, 0, 0)
        reply = wait_msg(gcs, "MESSAGE_INTERVAL", 2.0)
        assert reply is not None and reply.message_id == attitude
        assert reply.interval_us == 100_000
        # an invalid message id is refused, not answered as message 0
        for bad in (-5.0, 3.5, 1e9):
            drain(gcs)
            gcs.mav.command_long_send(1, 1, m.MAV_CMD_GET_MESSAGE_INTERVAL, 0, bad,
                                      0, 0, 0, 0, 0, 0)
            ack = wait_msg(gcs, "COMMAND_ACK", 2.0,
                           cond=lambda a: a.command == m.MAV_CMD_GET_MESSAGE_INTERVAL)
            assert ack.result == m.MAV_RESULT_DENIED, bad
            assert wait_msg(gcs, "MESSAGE_INTERVAL", 0.3) is None, bad
        # -1 stops a stream, other negative intervals are refused
        assert command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -7).result == \
            m.MAV_RESULT_DENIED
        assert command(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0).result == \
            m.MAV_RESULT_ACCEPTED
        gcs.close()
        assert emu.alive()
    finally:
        assert emu.stop() == 0


# ------------------------------------------------------------------ 8.6 who may command
@pytest.mark.timeout(60)
def test_only_the_ground_station_takes_the_gcs_role_or_enforces_it():
    emu = EmulatorProcess()
    try:
        gcs = connect_client(emu.mav_port)
        other = connect_client(emu.mav_port, source_system=42, source_component=1)
        # another system cannot make itself the GCS
        echo, texts = set_param(other, "SYSID_MYGCS", 42)
        assert echo.param_value == 255 and any("SYSID_MYGCS" in t for t in texts)
        echo, _ = set_param(other, "SYSID_ENFORCE", 1)
        assert echo.param_value == 0
        # ... and cannot drive
        assert arm(gcs).result == m.MAV_RESULT_ACCEPTED
        for _ in range(8):
            other.mav.manual_control_send(1, 1000, 0, 500, 0, 0)
            gcs.mav.manual_control_send(1, 0, 0, 500, 0, 0)
            time.sleep(0.1)
        assert latest(gcs, "LOCAL_POSITION_NED", 0.3).vx == 0.0
        # with SYSID_ENFORCE = 1 (set by the GCS) others may only read and disarm
        echo, _ = set_param(gcs, "SYSID_ENFORCE", 1)
        assert echo.param_value == 1
        echo, texts = set_param(other, "FS_GCS_TIMEOUT", 9.0)
        assert echo.param_value == 5.0 and texts
        assert command(other, m.MAV_CMD_DO_SET_MODE, 1, 0).result == m.MAV_RESULT_DENIED
        assert read_param(other, "FS_GCS_TIMEOUT").param_value == 5.0
        assert arm(other, 0.0).result == m.MAV_RESULT_ACCEPTED  # anyone may disarm
        assert arm(other, 1.0).result == m.MAV_RESULT_DENIED
        echo, _ = set_param(gcs, "SYSID_ENFORCE", 0)
        assert echo.param_value == 0
        # the GCS may hand its role over
        echo, _ = set_param(gcs, "SYSID_MYGCS", 42)
        assert echo.param_value == 42
        echo, _ = set_param(other, "SYSID_MYGCS", 255)
        assert echo.param_value == 255
        for c in (gcs, other):
            c.close()
    finally:
        assert emu.stop() == 0


SIGNED_PHRASE = "only signed senders"
SIGNED_KEY = hashlib.sha256(SIGNED_PHRASE.encode()).digest()


@pytest.mark.timeout(60)
def test_with_signing_no_unsigned_packet_changes_anything(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text(SIGNED_PHRASE)
    emu = EmulatorProcess("--signing-key", str(key_file))
    try:
        good = connect_client(emu.mav_port, key=SIGNED_KEY)
        plain = mav_client(emu.mav_port)  # the GCS's own ids, unsigned
        before = {n: read_param(good, n).param_value for n in
                  ("FS_GCS_TIMEOUT", "SYSID_MYGCS", "CAM_NOISE", "SIM_SURGE_MASS")}
        pm = plain.mav
        for _ in range(3):
            gcs_heartbeat(plain)
            pm.param_set_send(1, 1, b"FS_GCS_TIMEOUT", 9.0, m.MAV_PARAM_TYPE_REAL32)
            pm.param_set_send(1, 1, b"SYSID_MYGCS", 7, m.MAV_PARAM_TYPE_REAL32)
            pm.param_set_send(1, 1, b"CAM_NOISE", 50.0, m.MAV_PARAM_TYPE_REAL32)
            pm.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 2989, 0, 0, 0, 0, 0)
            pm.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)
            pm.set_mode_send(1, 1, 9)
            pm.command_long_send(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                 m.MAVLINK_MSG_ID_ATTITUDE, -1, 0, 0, 0, 0, 0)
            pm.rc_channels_override_send(1, 1, 0, 0, 0, 1900, 1900, 0, 0, 0)
            pm.manual_control_send(1, 1000, 0, 500, 0, 0)
            time.sleep(0.1)
        # not even a reply: an unsigned sender is not a peer of the link
        assert wait_msg(plain, ["HEARTBEAT", "ATTITUDE", "COMMAND_ACK", "PARAM_VALUE"],
                        1.0) is None
        after = {n: read_param(good, n).param_value for n in before}
        assert after == before
        hb = latest(good, "HEARTBEAT", 1.2, keepalive=lambda: gcs_heartbeat(good))
        assert not hb.base_mode & ARMED and hb.custom_mode == 19  # MANUAL
        drain(good)
        assert count_messages(good, "ATTITUDE", 1.0) >= 8  # the stream was not stopped
        status = latest(good, "SYS_STATUS", 1.2, keepalive=lambda: gcs_heartbeat(good))
        assert status.errors_count2 >= 30  # every unsigned message counted
        for c in (good, plain):
            c.close()
    finally:
        assert emu.stop() == 0


# ------------------------------------------------------------------ duplicated datagrams
@pytest.mark.timeout(60)
def test_a_duplicated_manual_control_advances_lockstep_once():
    """A link that duplicates datagrams (measured with the impairment proxy) used to advance
    lockstep physics twice for one command. The same datagram twice is one command; a new
    message with the same values is a new command."""
    emu = EmulatorProcess("--lockstep")
    try:
        gcs = connect_client(emu.mav_port)
        with zenoh_session(emu.zenoh_endpoint) as session:
            markers = session.declare_subscriber(K.step)
            time.sleep(0.3)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            encoder = mavutil.mavlink.MAVLink(None, 255, 190)

            def steps_after(datagrams: list[bytes]) -> list[int]:
                for data in datagrams:
                    sock.sendto(data, ("127.0.0.1", emu.mav_port))
                    time.sleep(0.05)
                time.sleep(0.3)
                got = []
                while (sample := markers.try_recv()) is not None:
                    got.append(json.loads(sample.payload.to_bytes())["step"])
                return got

            steps_after([])  # drop the start-up marker
            once = encoder.manual_control_encode(1, 0, 0, 500, 0, 0).pack(encoder)
            assert len(steps_after([once, once, once])) == 1
            again = []
            for seq in (1, 2, 3):  # new sequence numbers: three commands
                encoder.seq = seq
                again.append(encoder.manual_control_encode(1, 0, 0, 500, 0, 0).pack(encoder))
            assert len(steps_after(again)) == 3
            sock.close()
        gcs.close()
    finally:
        assert emu.stop() == 0
