"""MAVLink 2 signing: accepted with the key, rejected (and counted) without it."""

from __future__ import annotations

import hashlib
import socket
import struct
import time

import pytest
from _emulator_harness import EmulatorProcess, arm, gcs_heartbeat, latest, mav_client, wait_msg
from pymavlink import mavutil

from garbi_hil.link.signing import SIGNING_EPOCH_S, load_signing_key

m = mavutil.mavlink
PASSPHRASE = "garbi under the sea"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()


def test_key_file_is_raw_bytes_or_a_passphrase(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "phrase").write_text(PASSPHRASE + "\n")
    (tmp_path / "empty").write_text("\n")
    assert load_signing_key(str(tmp_path / "raw")) == raw
    assert load_signing_key(str(tmp_path / "phrase")) == KEY
    for bad in ("empty", "missing"):
        with pytest.raises(ValueError):
            load_signing_key(str(tmp_path / bad))


@pytest.fixture(scope="module")
def emulator(tmp_path_factory):
    path = tmp_path_factory.mktemp("key") / "signing.key"
    path.write_text(PASSPHRASE + "\n")
    emu = EmulatorProcess("--signing-key", str(path))
    yield emu
    assert emu.stop() == 0


def signed_client(port, key=KEY, **kw):
    conn = mav_client(port, key=key, **kw)
    hb = wait_msg(conn, "HEARTBEAT", 5.0, keepalive=lambda: gcs_heartbeat(conn))
    return conn, hb


def signing_timestamp(msg) -> int:
    buf = bytes(msg.get_msgbuf())
    low, high = struct.unpack("<IH", buf[-12:-6])
    return low | (high << 32)


@pytest.mark.timeout(30)
def test_signed_client_is_served_and_the_vehicle_signs_with_wall_clock_time(emulator):
    conn, hb = signed_client(emulator.mav_port)
    assert hb is not None
    assert hb.get_signed()  # the client checked it with the same key
    wall = (time.time() - SIGNING_EPOCH_S) * 1e5
    assert abs(signing_timestamp(hb) - wall) < 10 * 1e5  # within 10 s of the wall clock
    assert arm(conn).result == m.MAV_RESULT_ACCEPTED
    assert arm(conn, 0.0).result == m.MAV_RESULT_ACCEPTED
    conn.close()


@pytest.mark.timeout(30)
def test_unsigned_wrong_key_and_replayed_messages_are_rejected(emulator):
    good, _ = signed_client(emulator.mav_port)
    before = latest(good, "SYS_STATUS", 1.2)
    # unsigned: the emulator still talks (signed) to it, but ignores what it says
    plain = mav_client(emulator.mav_port, source_component=191)
    gcs_heartbeat(plain)
    plain.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_msg(plain, "COMMAND_ACK", 1.0) is None
    # wrongly signed
    forger = mav_client(emulator.mav_port, source_component=192, key=bytes(32))
    gcs_heartbeat(forger)
    forger.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert wait_msg(forger, "COMMAND_ACK", 1.0) is None
    hb = latest(good, "HEARTBEAT", 1.1, keepalive=lambda: gcs_heartbeat(good))
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    # replayed: the same signed bytes twice; only the first counts
    packet = good.mav.command_long_encode(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                          m.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                          0, 0, 0, 0, 0, 0).pack(good.mav)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.sendto(packet, ("127.0.0.1", emulator.mav_port))
        time.sleep(0.2)
        sock.sendto(packet, ("127.0.0.1", emulator.mav_port))
    finally:
        sock.close()
    acks = 0
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        if wait_msg(good, "AUTOPILOT_VERSION", 0.2) is not None:
            acks += 1
    assert acks == 1
    after = latest(good, "SYS_STATUS", 1.2, keepalive=lambda: gcs_heartbeat(good))
    assert after.errors_count2 - before.errors_count2 >= 2  # heartbeat + command, unsigned
    assert after.errors_count3 - before.errors_count3 >= 3  # forged x2, replay x1
    assert after.errors_comm - before.errors_comm >= 5
    for c in (good, plain, forger):
        c.close()
