"""Property-based fuzzing (hypothesis), in process and time-bounded: a few seconds in
``make test``, much longer with ``GARBI_FUZZ_LONG=1``.

* MAVLink dispatch: random bytes, mutated packets and well-formed messages with arbitrary
  field values (NaN, infinities, every integer range, any parameter name, any command),
  from the GCS and from other systems, signed and unsigned, go into the link parser and the
  dispatcher of an in-process emulator. No exception escapes, nothing is an internal
  error, and the counters add up.
* ``sim/reset`` requests: ``contract.messages.ResetRequest.parse`` on arbitrary bytes and
  JSON-like values raises nothing but ContractError, and what it accepts lies within the
  model-derived limits and places a physical state that stays physical under any command.
"""

from __future__ import annotations

import json
import math
import os
import socket

import pytest
from _emulator_harness import InProcessEmulator
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_emulator import modes
from firmware_emulator.commands import CHANGES_STATE, REQUESTS
from firmware_emulator.failsafe import ArmingState, FailsafeConfig
from firmware_emulator.parameters import ROWS
from firmware_emulator.vehicle_sim import VehicleSim
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import MAX_POSITION_M, ResetLimits, ResetRequest
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import is_physical
from garbi_hil.link import pymavlink_adapter as adapter
from garbi_hil.link import signing

m = adapter.mavlink2
LONG = os.environ.get("GARBI_FUZZ_LONG") == "1"
FUZZ = settings(max_examples=5000 if LONG else 50, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
KEY = bytes(range(32))

HANDLED_TYPES = ["HEARTBEAT", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "COMMAND_LONG",
                 "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
                 "PARAM_SET", "TIMESYNC", "FILE_TRANSFER_PROTOCOL"]
OTHER_TYPES = ["REQUEST_DATA_STREAM", "STATUSTEXT", "MISSION_COUNT", "PING",
               "SET_POSITION_TARGET_LOCAL_NED", "SYSTEM_TIME", "SETUP_SIGNING"]
COMMANDS = sorted({m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE,
                   m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAV_CMD_GET_MESSAGE_INTERVAL,
                   m.MAV_CMD_REQUEST_MESSAGE, *REQUESTS, *CHANGES_STATE})
NAMES = [r.name.encode() for r in ROWS]

INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1),
              "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
              "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
              "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
EDGE_INTS = {0, 1, -1, 1500, 1100, 1900, 65535, 32767, -32768, 2989, 19, 9, 3}


def scalar(ftype: str):
    if ftype == "float":
        return st.one_of(st.floats(width=32), st.sampled_from([0.0, 1.0, -1.0, 0.4, 1e12,
                                                               2989.0, float("nan")]))
    if ftype == "double":
        return st.floats()
    lo, hi = INT_RANGES[ftype]
    edges = sorted(v for v in EDGE_INTS if lo <= v <= hi) + [lo, hi]
    return st.one_of(st.integers(lo, hi), st.sampled_from(edges))


def field(name: str, ftype: str, length: int):
    if name in ("target_system", "target"):
        return st.one_of(st.just(1), st.sampled_from([0, 2, 255]))
    if name == "tc1":
        return st.one_of(st.just(0), st.integers(-2**63, 2**63 - 1))
    if name == "target_component":
        return st.one_of(st.just(1), st.sampled_from([0, 190, 7]))
    if name == "command":
        return st.one_of(st.sampled_from(COMMANDS), st.integers(0, 65535))
    if name == "param_id":
        return st.one_of(st.sampled_from(NAMES), st.binary(max_size=16))
    if ftype == "char":
        return st.binary(max_size=length)
    if length and ftype == "uint8_t":
        return st.binary(min_size=length, max_size=length).map(list)
    if length:
        return st.lists(scalar(ftype), min_size=length, max_size=length)
    return scalar(ftype)


@st.composite
def message(draw):
    name = draw(st.sampled_from(HANDLED_TYPES * 6 + OTHER_TYPES))
    cls = getattr(m, f"MAVLink_{name.lower()}_message")
    values = []
    for fname, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = cls.array_lengths[cls.ordered_fieldnames.index(fname)]
        values.append(draw(field(fname, ftype, length)))
    return cls(*values)


@st.composite
def datagram(draw, senders):
    kind = draw(st.sampled_from(["message", "message", "mutated", "joined", "random"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    sender = draw(st.sampled_from(senders))
    packet = draw(message()).pack(sender)
    if kind == "message":
        return packet
    if kind == "joined":
        return packet + draw(message()).pack(sender)
    data = bytearray(packet)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "cut", "insert"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[i] ^= draw(st.integers(1, 255))
        elif op == "cut":
            del data[i:]
        else:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


def packers(signed: bool):
    out = []
    for sysid, compid in ((255, 190), (255, 1), (42, 1), (1, 1)):
        mav = adapter.new_parser(None, sysid, compid)
        if signed:
            mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
            mav.signing.timestamp = signing.timestamp_now()
        out.append(mav)
    out.append(adapter.new_parser(None, 255, 190))  # unsigned, whatever the link wants
    return out


@pytest.fixture(scope="module", params=[False, True], ids=["unsigned", "signed"])
def rig(request):
    signed = request.param
    with InProcessEmulator(lockstep=True, signing_key=KEY if signed else None) as box:
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        sink.setblocking(False)
        defaults = {r.name: box.emu.params.value(i) for i, r in enumerate(ROWS)}
        yield box, sink, packers(signed), defaults
        sink.close()


def restore(emu, defaults) -> None:
    """A fresh session on the same emulator: disarmed, MANUAL, parameters as at start."""
    for i, row in enumerate(ROWS):
        if row.writable and emu.params.value(i) != defaults[row.name]:
            emu.params.store.put(row, defaults[row.name])
    emu.arming = ArmingState(FailsafeConfig())
    emu.mode = modes.MODES[modes.MANUAL]
    emu.pilot_cmd = (0.0, 0.0)
    for schedule in emu.mavlink.telemetry.streams.schedules:
        schedule.intervals_us.clear()
        schedule.intervals_us.update(type(schedule)().intervals_us)


def test_dispatch_survives_anything_and_the_counters_add_up(rig):
    box, sink, senders, defaults = rig
    emu = box.emu
    link = emu.mavlink.links[0]
    c = link.counters
    addr = sink.getsockname()

    @FUZZ
    @given(st.lists(datagram(senders), min_size=1, max_size=20))
    def run(datagrams):
        restore(emu, defaults)
        for k, data in enumerate(datagrams):
            before = (c.malformed, c.messages + c.unsigned + c.bad_signature + c.replayed)
            msgs = link.ingest_datagram(data, addr, float(k))
            malformed = c.malformed - before[0]
            packets = c.messages + c.unsigned + c.bad_signature + c.replayed - before[1]
            assert malformed in (0, 1) and (malformed == 1 or packets >= 1), data
            for msg in msgs:
                emu.mavlink.handle(link, msg, float(k))
        assert emu.health.internal_errors == 0, emu.health.by_kind
        assert c.messages == c.handled + c.ignored + c.invalid + c.internal
        assert c.datagrams >= c.malformed
        assert is_physical(emu.sim.vehicle, emu.sim.params.vehicle, MAX_POSITION_M)
        for i, row in enumerate(ROWS):
            if row.writable:
                assert row.minimum <= emu.params.value(i) <= row.maximum, row.name
        try:
            while sink.recv(65535):
                pass
        except BlockingIOError:
            pass

    run()
    assert c.datagrams > 0 and c.handled > 0 and c.malformed > 0


# ------------------------------------------------------------------ sim/reset requests
LIMITS = ResetLimits.for_model(GarbiParams())
KEYS = ["seed", "target", "robot", "x_m", "y_m", "bearing_deg", "bearing_rad", "distance_m",
        "heading_rad", "heading_deg", "surge_mps", "yaw_rate_rps"]
numbers = st.one_of(st.integers(), st.integers(-2**70, 2**70), st.floats(),
                    st.sampled_from([1e308, -1e308, 1000.0, 1e-300, 2**32, 2**32 - 1]))
leaves = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8))
json_like = st.recursive(
    leaves, lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(st.one_of(st.sampled_from(KEYS), st.text(max_size=6)), children,
                        max_size=5)), max_leaves=12)
requests = st.dictionaries(st.sampled_from(KEYS[:3]), json_like, max_size=3)


def check_accepted(request: ResetRequest) -> None:
    r = request.robot
    pos = LIMITS.max_position_m
    assert abs(r.x_m) <= pos and abs(r.y_m) <= pos
    assert abs(r.surge_mps) <= LIMITS.max_surge_mps
    assert abs(r.yaw_rate_rps) <= LIMITS.max_yaw_rate_rps
    assert math.isfinite(r.heading_rad)
    sim = VehicleSim(GarbiParams(), seed=1)
    sim.reset(request)
    assert is_physical(sim.vehicle, sim.params.vehicle, MAX_POSITION_M)
    assert all(math.isfinite(v) for v in sim.target_xy)
    for command in ((1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        sim.latch(*command)
        for _ in range(5):
            assert sim.step(), sim.fault


def parse(data):
    try:
        return ResetRequest.parse(data, LIMITS)
    except ContractError:
        return None


@FUZZ
@given(st.one_of(requests, json_like))
def test_reset_requests_from_json_values(value):
    for data in (value, json.dumps(value).encode()):
        if not isinstance(data, (dict, bytes)):
            continue
        request = parse(data)
        if request is not None:
            check_accepted(request)


@FUZZ
@given(st.binary(max_size=200))
def test_reset_requests_from_any_bytes(data):
    request = parse(data)
    if request is not None:
        check_accepted(request)
