"""Property-based fuzzing of the agent's input handling, in process (hypothesis).

Random and mutated frame attachments and payloads, and random JSON on the other keys, go
through the same rooms a dive uses (``Frames``, ``Lockstep``, the pump's ground-truth
checks). Whatever comes in must be either used or counted and dropped; nothing may raise.
A few seconds in ``make test``; ``GARBI_FUZZ_LONG=1`` runs many more examples.
"""

from __future__ import annotations

import json
import os

import pytest
from agent_fakes import FakeClock, FakeWake, FakeZenoh, Sample
from agent_peers import GOOD_JPEG, attachment, jpeg, with_size
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from garbi_hil.agent import perception
from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.lockstep import Lockstep
from garbi_hil.agent.pump import LinkState, Pump
from garbi_hil.agent.records import DeferringLog, Records, Tally
from garbi_hil.contract.messages import MAX_FRAME_SEQ_GAP
from garbi_hil.core.params import GarbiParams

LONG = os.environ.get("GARBI_FUZZ_LONG") == "1"
FUZZ = settings(max_examples=3000 if LONG else 120, deadline=None, derandomize=not LONG,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


class Rooms:
    """Frames, lockstep and the pump around an in-memory writer (no file system)."""

    def __init__(self, tmp_path):
        self.clock = FakeClock()
        self.tally = Tally()
        self.writer = DiveLogWriter(tmp_path / "fuzz.mcap", time_ns=self.clock.time_ns,
                                    monotonic=self.clock.monotonic)
        self.log = DeferringLog(self.writer)
        self.records = Records(self.log, self.tally, self.clock)
        self.frames = Frames(GarbiParams(), self.records, self.tally, self.clock)
        self.lockstep = Lockstep("auto", self.records, self.log, self.frames)
        wake = FakeWake()
        self.zenoh = FakeZenoh(self.clock, wake)
        self.pump = Pump(None, None, self.zenoh, wake, self.clock, self.records, self.log,
                         self.frames, self.lockstep, LinkState())
        self.used = 0
        vehicle_json = self.records.vehicle_json

        def counted(*args, **kwargs):
            self.used += 1
            vehicle_json(*args, **kwargs)

        self.records.vehicle_json = counted

    def handled(self) -> int:
        return self.tally.frames_received + sum(self.tally.bad_input.values())


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    r = Rooms(tmp_path_factory.mktemp("fuzz"))
    yield r
    r.log.finish()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner,
                                                                max_size=6),
    max_leaves=20)
FIELDS = ["seq", "sim_time_s", "wall_time_ns", "reset_count", "width", "height"]
attachments = st.one_of(
    st.none(),
    st.binary(max_size=200),
    json_values.map(lambda v: json.dumps(v).encode()),
    st.dictionaries(st.sampled_from(FIELDS), json_values, max_size=6).map(
        lambda d: attachment(**d)),
    st.fixed_dictionaries({}, optional={f: st.integers(-2**70, 2**70) | st.floats()
                                        for f in FIELDS}).map(
        lambda d: json.dumps(d).encode()))


@st.composite
def payloads(draw):
    kind = draw(st.sampled_from(["random", "cut", "flip", "resize", "tiny"]))
    if kind == "random":
        return draw(st.binary(max_size=400))
    if kind == "cut":
        return GOOD_JPEG[:draw(st.integers(0, len(GOOD_JPEG)))]
    if kind == "flip":
        data = bytearray(GOOD_JPEG)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        return bytes(data)
    if kind == "resize":
        return with_size(GOOD_JPEG, draw(st.integers(0, 65535)), draw(st.integers(0, 65535)))
    return jpeg(draw(st.integers(1, 40)), draw(st.integers(1, 40)))


@FUZZ
@given(payload=payloads(), meta=attachments)
def test_any_frame_is_used_or_counted(rooms, payload, meta):
    before = rooms.handled()
    rooms.frames.on_sample(rooms.clock.time_ns(), Sample(payload, meta))
    assert rooms.handled() == before + 1
    assert rooms.writer.bad_times == 0 and rooms.writer.failed is None


@FUZZ
@given(data=st.one_of(st.binary(max_size=300), json_values.map(lambda v: json.dumps(v).encode()),
                      st.dictionaries(st.sampled_from(
                          ["step", "sim_time_s", "reset_count", "frame_seq", "robot",
                           "surge_cmd", "yaw_cmd", "port_n", "stbd_n", "armed", "width",
                           "height", "fx", "fy", "cx", "cy"]), json_values).map(
                          lambda d: json.dumps(d).encode())),
       ring=st.sampled_from(["steps", "states", "thrusters", "info"]))
def test_any_other_sample_is_used_or_counted(rooms, data, ring):
    used = rooms.used
    bad = sum(rooms.tally.bad_input.values())
    getattr(rooms.zenoh, ring)(Sample(data))
    rooms.pump.on_zenoh()
    assert (rooms.used - used) + (sum(rooms.tally.bad_input.values()) - bad) == 1
    assert rooms.writer.bad_times == 0 and rooms.writer.failed is None


def test_a_huge_frame_is_refused_from_its_header(rooms, monkeypatch):
    decoded = []
    monkeypatch.setattr(perception, "decode_jpeg", lambda data: decoded.append(1))
    for size in ((8000, 8000), (65535, 2), (1, 1), (1, 500)):
        rooms.frames.on_sample(0, Sample(with_size(GOOD_JPEG, *size),
                                         attachment(width=size[0], height=size[1])))
    assert decoded == []


def test_one_forged_seq_adds_no_drops(tmp_path):
    r = Rooms(tmp_path)
    for seq in (0, 1, 2, 10**9, 3, 5):
        r.frames.on_sample(0, Sample(GOOD_JPEG, attachment(seq=seq, reset_count=1,
                                                           sim_time_s=0.08 * (seq % 100))))
    assert r.tally.frames_received == 6
    assert r.tally.frames_dropped == 1  # seq 4, a real gap
    assert r.tally.seq_discontinuities == 2  # to 1e9 and back
    assert MAX_FRAME_SEQ_GAP < 10**9
    r.log.finish()
