"""``garbi-emulator --blueos``: MAVLink on BlueOS mavlink-server's Zenoh keys, met by peers
this project did not write (pymavlink's own parser; JSON in the Rust crate's form, built
here by hand), and hostile samples that are counted while the vehicle keeps serving."""

from __future__ import annotations

import json
import time

import pytest
import zenoh
from _emulator_harness import EmulatorProcess, zenoh_session
from blueos_json import GCS_HEARTBEAT, Inbox, arm_json, put_json
from pymavlink import mavutil

from garbi_hil.contract import zenoh_keys as zk

mavlink = mavutil.mavlink


@pytest.fixture
def blueos():
    emu = EmulatorProcess("--blueos", "--stats-json", "/dev/null")
    yield emu
    assert emu.stop() == 0


@pytest.mark.timeout(40)
def test_pymavlink_parses_mavlink_raw_out(blueos):
    with zenoh_session(blueos.zenoh_endpoint) as s:
        inbox = Inbox(s, zk.BLUEOS_RAW_OUT)
        parser = mavlink.MAVLink(None)  # pymavlink's own parser, MAVLink 2
        kinds: dict[str, object] = {}

        def parse(_key, data):
            for msg in parser.parse_buffer(data) or []:
                kinds.setdefault(msg.get_type(), msg)
            return {"HEARTBEAT", "SYS_STATUS"} <= set(kinds)

        assert inbox.wait(parse, 10.0), kinds
        hb = kinds["HEARTBEAT"]
        assert hb.type == mavlink.MAV_TYPE_SUBMARINE
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert "BAD_DATA" not in kinds
        inbox.sub.undeclare()


@pytest.mark.timeout(40)
def test_json_gcs_arms_over_mavlink_in_and_reads_heartbeat_json(blueos):
    with zenoh_session(blueos.zenoh_endpoint) as s:
        beats = Inbox(s, "mavlink/1/1/HEARTBEAT")
        acks = Inbox(s, "mavlink/1/1/COMMAND_ACK")
        out = Inbox(s, zk.BLUEOS_JSON_OUT)
        first = beats.wait(lambda k, d: json.loads(d), 10.0,
                           keepalive=lambda: put_json(s, GCS_HEARTBEAT))
        assert first is not None, "no HEARTBEAT JSON on mavlink/1/1/HEARTBEAT"
        assert first["header"]["system_id"] == 1 and first["header"]["component_id"] == 1
        body = first["message"]
        assert body["type"] == "HEARTBEAT"
        assert body["mavtype"] == {"type": "MAV_TYPE_SUBMARINE"}
        assert "MAV_MODE_FLAG_SAFETY_ARMED" not in body["base_mode"]

        put_json(s, arm_json(1.0))  # "sequence" given here, missing in the heartbeat
        ack = acks.wait(lambda k, d: json.loads(d), 5.0)
        assert ack is not None, "no COMMAND_ACK JSON"
        assert ack["message"]["command"] == {"type": "MAV_CMD_COMPONENT_ARM_DISARM"}
        assert ack["message"]["result"] == {"type": "MAV_RESULT_ACCEPTED"}
        armed = beats.wait(
            lambda k, d: "MAV_MODE_FLAG_SAFETY_ARMED" in json.loads(d)["message"]["base_mode"],
            5.0, keepalive=lambda: put_json(s, GCS_HEARTBEAT))
        assert armed, "HEARTBEAT JSON never said armed"
        # mavlink/out carries every message, each in the same form
        seen = set()
        assert out.wait(lambda k, d: seen.add(json.loads(d)["message"]["type"]) or
                        {"HEARTBEAT", "ATTITUDE", "SYS_STATUS"} <= seen, 5.0), seen
        for inbox in (beats, acks, out):
            inbox.sub.undeclare()


@pytest.mark.timeout(60)
def test_hostile_samples_are_counted_drops_and_the_vehicle_keeps_serving(tmp_path):
    stats = tmp_path / "stats.json"
    emu = EmulatorProcess("--blueos", "--stats-json", str(stats))
    try:
        with zenoh_session(emu.zenoh_endpoint) as s:
            beats = Inbox(s, "mavlink/1/1/HEARTBEAT")
            assert beats.wait(lambda k, d: True, 10.0)
            hostile = [
                (zk.BLUEOS_JSON_IN, b"{not json"),
                (zk.BLUEOS_JSON_IN, b"\xff\xfe\x00"),
                (zk.BLUEOS_JSON_IN, b'{"hello": "world"}'),
                (zk.BLUEOS_JSON_IN, b'{"header": {"system_id": 255, "component_id": 190}, '
                                    b'"message": {"type": "NOT_A_MESSAGE"}}'),
                (zk.BLUEOS_JSON_IN, json.dumps({**arm_json(1.0), "message": {
                    **arm_json(1.0)["message"], "param1": "arm!"}}).encode()),
                (zk.BLUEOS_JSON_IN, b" " * (70 * 1024)),
                (zk.BLUEOS_RAW_IN, b"\xfd\x09junk that is not a frame"),
                (zk.BLUEOS_RAW_IN, bytes(range(256)) * 300),
            ]
            block = zenoh.CongestionControl.BLOCK  # DROP may lose a put behind a large one
            pubs = {key: s.declare_publisher(key, congestion_control=block)
                    for key in (zk.BLUEOS_JSON_IN, zk.BLUEOS_RAW_IN)}
            for key, payload in hostile:
                pubs[key].put(payload)
            # still serving, and still obeying a good command afterwards
            acks = Inbox(s, "mavlink/1/1/COMMAND_ACK")
            ack = acks.wait(lambda k, d: json.loads(d), 10.0,
                            keepalive=lambda: (put_json(s, GCS_HEARTBEAT),
                                               put_json(s, arm_json(1.0))))
            assert ack and ack["message"]["result"] == {"type": "MAV_RESULT_ACCEPTED"}
            beats.sub.undeclare()
            acks.sub.undeclare()
    finally:
        assert emu.stop() == 0
    link = json.loads(stats.read_text())["links"][-1]
    refused = link["refused"]
    assert refused.get("not_json") == 2, refused
    assert refused.get("not_mavlink") == 1 and refused.get("unknown_type") == 1
    assert refused.get("bad_field") == 1
    assert refused.get("oversize") == 2
    assert link["malformed"] >= sum(refused.values()) + 1  # + the junk raw frame
    assert link["json_in"] >= 2 and link["handled"] >= 2
    assert "dropped" in emu.stderr_text() and "Traceback" not in emu.stderr_text()


@pytest.mark.timeout(40)
def test_with_signing_json_is_refused_as_unsigned_and_signed_raw_frames_work(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("blueos passphrase")
    stats = tmp_path / "stats.json"
    emu = EmulatorProcess("--blueos", "--signing-key", str(key_file), "--stats-json",
                          str(stats))
    try:
        with zenoh_session(emu.zenoh_endpoint) as s:
            raw = Inbox(s, zk.BLUEOS_RAW_OUT)
            from garbi_hil.link.signing import load_signing_key
            gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            gcs.signing.secret_key = load_signing_key(str(key_file))
            gcs.signing.sign_outgoing = True
            gcs.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            parser = mavlink.MAVLink(None)

            def signed_ack(_key, data):
                return any(m.get_type() == "COMMAND_ACK" and m.result == 0
                           for m in parser.parse_buffer(data) or [])

            put_json(s, arm_json(1.0))
            time.sleep(0.5)

            def keepalive():
                s.put(zk.BLUEOS_RAW_IN, gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs))
                s.put(zk.BLUEOS_RAW_IN, gcs.command_long_encode(
                    1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                    .pack(gcs))
            assert raw.wait(signed_ack, 10.0, keepalive=keepalive), emu.stderr_text()
            raw.sub.undeclare()
    finally:
        assert emu.stop() == 0
    link = json.loads(stats.read_text())["links"][-1]
    assert link["json_in"] == 1 and link["unsigned"] >= 1 and link["handled"] >= 1
