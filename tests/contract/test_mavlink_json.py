"""MAVLink as BlueOS's JSON (the Rust mavlink crate's serde form): every message of the
dialect round trips through it, both bit-mask forms and the old char-array form are read,
and input that is not MAVLink is refused with a reason."""

from __future__ import annotations

import json
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from garbi_hil.link import mavlink_json as mj
from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2
FLOAT32_SAFE = 1e6


def _value(rng: random.Random, wire: str, enum: str | None):
    if wire in ("float", "double"):
        return rng.choice([0.0, -1.5, 3.25, rng.uniform(-FLOAT32_SAFE, FLOAT32_SAFE)])
    if wire == "char":
        return rng.randrange(32, 127)
    low, high = mj._INT_RANGES[wire]
    if enum is not None and rng.random() < 0.7:
        by_value, _ = mj._enum_names(enum)
        values = [v for v in by_value if low <= v <= high]
        if values:
            return rng.choice(values)
    return rng.randint(low, high)


def random_message(cls, rng: random.Random):
    args = []
    for f in mj._fields(cls):
        if f.wire == "char" and f.length:
            text = "".join(chr(rng.randrange(33, 127)) for _ in range(rng.randrange(f.length + 1)))
            args.append(text.encode())
        elif f.length:
            args.append([_value(rng, f.wire, f.enum) for _ in range(f.length)])
        else:
            args.append(_value(rng, f.wire, f.enum))
    return cls(*args)


def packed_and_parsed(msg, sysid=1, compid=1, seq=0):
    raw = adapter.pack_as(msg, sysid, compid, seq)
    parser = adapter.new_parser(None, 255, 190)
    out = parser.parse_buffer(raw)
    assert out and len(out) == 1 and out[0].get_type() == msg.get_type(), out
    return out[0]


def same_fields(a, b) -> bool:
    for name in a.get_fieldnames():
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y:
            return False
    return True


def test_every_dialect_message_round_trips_through_json():
    rng = random.Random(17)
    classes = sorted(m.mavlink_map.values(), key=lambda c: c.id)
    assert len(classes) > 250
    for cls in classes:
        for _ in range(3):
            before = packed_and_parsed(random_message(cls, rng), rng.randrange(256),
                                       rng.randrange(256), rng.randrange(256))
            text = mj.dumps(before)
            header, rebuilt = mj.parse(text)
            assert (header.system_id, header.component_id, header.sequence) == (
                before.get_srcSystem(), before.get_srcComponent(), before.get_seq())
            after = packed_and_parsed(rebuilt, header.system_id, header.component_id,
                                      header.sequence)
            assert same_fields(before, after), (cls.msgname, text)
            assert after.get_seq() == before.get_seq()


def test_heartbeat_has_the_crate_form():
    mav = adapter.new_parser(None, 1, 1)
    hb = packed_and_parsed(mav.heartbeat_encode(
        m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 209, 19, m.MAV_STATE_ACTIVE, 3),
        seq=7)
    obj = mj.to_json(hb)
    assert obj["header"] == {"system_id": 1, "component_id": 1, "sequence": 7, "message_id": 0}
    msg = obj["message"]
    assert msg["type"] == "HEARTBEAT" and "type" in msg and msg["custom_mode"] == 19
    assert msg["mavtype"] == {"type": "MAV_TYPE_SUBMARINE"}
    assert msg["autopilot"] == {"type": "MAV_AUTOPILOT_ARDUPILOTMEGA"}
    assert msg["system_status"] == {"type": "MAV_STATE_ACTIVE"}
    assert msg["base_mode"] == ("MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_"
                                "ENABLED | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | "
                                "MAV_MODE_FLAG_SAFETY_ARMED")


def heartbeat_json(base_mode, header=None) -> dict:
    return {"header": header or {"system_id": 255, "component_id": 190, "sequence": 3},
            "message": {"type": "HEARTBEAT", "custom_mode": 0,
                        "mavtype": {"type": "MAV_TYPE_GCS"},
                        "autopilot": {"type": "MAV_AUTOPILOT_INVALID"},
                        "base_mode": base_mode,
                        "system_status": {"type": "MAV_STATE_ACTIVE"}, "mavlink_version": 3}}


@pytest.mark.parametrize("form", [
    {"bits": 81},
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED | "
    "MAV_MODE_FLAG_MANUAL_INPUT_ENABLED",
    "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED|0x50",
    81,
])
def test_both_bit_mask_forms_are_read(form):
    _, msg = mj.parse(json.dumps(heartbeat_json(form)))
    assert msg.base_mode == 81


def test_empty_and_unnamed_bits_round_trip():
    mav = adapter.new_parser(None, 1, 1)
    for value in (0, 0x100, m.MAV_SYS_STATUS_SENSOR_3D_GYRO | 0x40000000 << 1):
        sys_status = packed_and_parsed(mav.sys_status_encode(
            value, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        text = mj.to_json(sys_status)["message"]["onboard_control_sensors_present"]
        assert isinstance(text, str)
        assert mj.parse(mj.dumps(sys_status))[1].onboard_control_sensors_present == value


def test_missing_sequence_and_extension_fields_default():
    obj = heartbeat_json(81, {"system_id": 255, "component_id": 190})
    header, _ = mj.parse(obj)
    assert header.sequence == 0
    control = {"header": {"system_id": 255, "component_id": 190},
               "message": {"type": "MANUAL_CONTROL", "target": 1, "x": 300, "y": 0,
                           "z": 500, "r": -200, "buttons": 0}}
    _, msg = mj.parse(json.dumps(control))
    assert (msg.x, msg.r, msg.buttons2, msg.aux1) == (300, -200, 0, 0.0)


def test_old_char_array_form_and_enums_as_names():
    obj = {"header": {"system_id": 255, "component_id": 190, "sequence": 1},
           "message": {"type": "PARAM_REQUEST_READ", "target_system": 1,
                       "target_component": 1, "param_index": -1,
                       "param_id": list("SYSID_MYGCS")}}
    _, msg = mj.parse(obj)
    assert packed_and_parsed(msg).param_id == "SYSID_MYGCS"
    arm = {"header": {"system_id": 255, "component_id": 190},
           "message": {"type": "COMMAND_LONG", "target_system": 1, "target_component": 1,
                       "command": {"type": "MAV_CMD_COMPONENT_ARM_DISARM"},
                       "confirmation": 0, "param1": 1.0, "param2": 0, "param3": 0,
                       "param4": 0, "param5": 0, "param6": 0, "param7": None}}
    _, msg = mj.parse(arm)
    assert msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM and math.isnan(msg.param7)


GOOD = heartbeat_json(81)


def _with(path: list, value) -> dict:
    obj = json.loads(json.dumps(GOOD))
    target = obj
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return obj


@pytest.mark.parametrize("data, reason", [
    (b"x" * (mj.MAX_JSON_BYTES + 1), "too_large"),
    (b"\xff\xfe", "not_json"),
    (b'{"header": ', "not_json"),
    (b"[" * 60_000, "not_json"),
    (b"[1, 2]", "not_mavlink"),
    (b'{"type": "HEARTBEAT"}', "not_mavlink"),
    (_with(["header", "system_id"], 256), "not_mavlink"),
    (_with(["header", "system_id"], True), "not_mavlink"),
    (_with(["header", "component_id"], KeyError), "not_mavlink"),
    (_with(["header", "message_id"], 5), "not_mavlink"),
    (_with(["extra"], 1), "not_mavlink"),
    (_with(["message", "type"], 7), "not_mavlink"),
    (_with(["message", "type"], "NOT_A_MESSAGE"), "unknown_type"),
    (_with(["message", "surprise"], 1), "bad_field"),
    (_with(["message", "type_"], 1), "bad_field"),
    (_with(["message", "custom_mode"], KeyError), "bad_field"),
    (_with(["message", "custom_mode"], -1), "bad_field"),
    (_with(["message", "custom_mode"], 2**32), "bad_field"),
    (_with(["message", "custom_mode"], 1.5), "bad_field"),
    (_with(["message", "custom_mode"], "19"), "bad_field"),
    (_with(["message", "mavtype"], {"type": "MAV_TYPE_NOPE"}), "bad_field"),
    (_with(["message", "mavtype"], {"type": "MAV_TYPE_GCS", "x": 1}), "bad_field"),
    (_with(["message", "base_mode"], "MAV_MODE_FLAG_NOPE"), "bad_field"),
    (_with(["message", "base_mode"], "A || B"), "bad_field"),
    (_with(["message", "base_mode"], {"bits": 300}), "bad_field"),
    (_with(["message", "base_mode"], [81]), "bad_field"),
    (_with(["message", "base_mode"], "0x" + "f" * 20_000), "bad_field"),
])
def test_input_that_is_not_mavlink_is_refused_with_a_reason(data, reason):
    if isinstance(data, dict):
        data = json.dumps(data).encode()
    with pytest.raises(mj.MavlinkJsonError) as err:
        mj.parse(data)
    assert err.value.reason == reason and err.value.reason in mj.REASONS
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("message, reason", [
    ({"type": "STATUSTEXT", "severity": {"type": "MAV_SEVERITY_INFO"}, "text": "x" * 51},
     "bad_field"),
    ({"type": "ATTITUDE", "time_boot_ms": 0, "roll": 1e39, "pitch": 0, "yaw": 0,
      "rollspeed": 0, "pitchspeed": 0, "yawspeed": 0}, "bad_field"),
    ({"type": "SERVO_OUTPUT_RAW", "time_usec": 0, "port": 0, "servo1_raw": [1500]},
     "bad_field"),
    ({"type": "FILE_TRANSFER_PROTOCOL", "target_network": 0, "target_system": 1,
      "target_component": 1, "payload": [0] * 250}, "bad_field"),
])
def test_field_values_are_checked(message, reason):
    with pytest.raises(mj.MavlinkJsonError) as err:
        mj.parse({"header": {"system_id": 255, "component_id": 190}, "message": message})
    assert err.value.reason == reason


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=12), inner,
                                                               max_size=6),
    max_leaves=30)
names = st.sampled_from(["HEARTBEAT", "MANUAL_CONTROL", "COMMAND_LONG", "STATUSTEXT",
                         "PARAM_SET", "FILE_TRANSFER_PROTOCOL", "SYS_STATUS"])


@settings(max_examples=300, deadline=None)
@given(name=names, fields=st.dictionaries(st.text(max_size=30), json_values, max_size=12),
       header=json_values)
def test_hostile_json_never_raises_anything_else(name, fields, header):
    for obj in ({"header": header, "message": {"type": name, **fields}},
                {"header": {"system_id": 1, "component_id": 1},
                 "message": {**fields, "type": name}}):
        try:
            h, msg = mj.parse(obj)
        except mj.MavlinkJsonError as exc:
            assert exc.reason in mj.REASONS
            continue
        mj.pack(h, msg)  # whatever parses also packs
