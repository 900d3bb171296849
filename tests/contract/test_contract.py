"""The HIL contract: strict parsers, round trips, model-derived limits, and signing."""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import replace

import cv2
import numpy as np
import pytest

from garbi_hil.contract import ContractError
from garbi_hil.contract import episodes as ep
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.messages import (
    MAX_ATTACHMENT_BYTES,
    FrameAttachment,
    ResetLimits,
    ResetReply,
    ResetRequest,
    StepMarker,
    check_jpeg,
    decode_json_object,
    jpeg_size,
)
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core import vehicle as model
from garbi_hil.core.params import GarbiParams, VehicleParams
from garbi_hil.link import signing

GOOD_ATTACHMENT = {"seq": 3, "sim_time_s": 0.24, "wall_time_ns": 1_700_000_000_000_000_000,
                   "reset_count": 1, "width": 320, "height": 240}


def jpeg(width: int, height: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
    assert ok
    return data.tobytes()


def test_keys_live_under_the_vehicle_prefix_and_refuse_bad_ids():
    keys = VehicleKeys("auv-2")
    assert keys.image == "garbi/auv-2/camera/image"
    assert keys.reset == "garbi/auv-2/sim/reset" and keys.alive == "garbi/auv-2/alive"
    for bad in ("", "a/b", "*", "x$", " lead", "a#b", "q?"):
        with pytest.raises(ContractError):
            VehicleKeys(bad)


def test_frame_attachment_round_trip_and_every_field_checked():
    a = FrameAttachment(**GOOD_ATTACHMENT)
    assert FrameAttachment.parse(a.to_bytes()) == a
    bad_values = {"seq": [True, -1, 1.5, "3", 2**60, None], "sim_time_s": [1e300, -1e12,
                  "0", None, math.inf], "wall_time_ns": [1e30, -5, 2**64, "1"],
                  "reset_count": ["0", -1, False], "width": [1, 8000, 320.0],
                  "height": [0, 500.5]}
    for name, values in bad_values.items():
        for value in values:
            obj = dict(GOOD_ATTACHMENT, **{name: value})
            with pytest.raises(ContractError) as info:
                FrameAttachment.parse(json.dumps(obj).encode())
            assert name in str(info.value)
    for raw in (b"", b"[]", b"5", b"null", b"\xff\xfe", b"[" * 3000 + b"]" * 3000,
                b'{"a":' * 1500 + b"1" + b"}" * 1500, b" " * (MAX_ATTACHMENT_BYTES + 1)):
        with pytest.raises(ContractError):
            FrameAttachment.parse(raw)
    missing = dict(GOOD_ATTACHMENT)
    del missing["reset_count"]
    with pytest.raises(ContractError, match="reset_count is missing"):
        FrameAttachment.parse(json.dumps(missing).encode())


def test_jpeg_header_is_read_without_decoding_and_must_match_the_attachment():
    assert jpeg_size(jpeg(320, 240)) == (320, 240)
    assert jpeg_size(jpeg(500, 1)) == (500, 1)
    assert jpeg_size(b"") is None and jpeg_size(b"\xff\xd8\xff\xd9") is None
    assert jpeg_size(b"PNG not a jpeg") is None
    cut = jpeg(64, 48)[:20]
    assert jpeg_size(cut) is None
    attachment = FrameAttachment(**GOOD_ATTACHMENT)
    check_jpeg(jpeg(320, 240), attachment)
    for payload in (b"", jpeg(1, 1), jpeg(500, 1), jpeg(640, 480), b"\xff\xd8junk"):
        with pytest.raises(ContractError):
            check_jpeg(payload, attachment)
    # an 8000 x 8000 header is refused before anything would decode it: forge the SOF
    small = bytearray(jpeg(16, 16))
    sof = small.index(b"\xff\xc0")
    struct.pack_into(">HH", small, sof + 5, 8000, 8000)
    assert jpeg_size(bytes(small)) == (8000, 8000)
    with pytest.raises(ContractError, match="8000x8000"):
        check_jpeg(bytes(small), attachment)


def test_step_marker_orders_by_reset_then_step():
    m = StepMarker(step=7, sim_time_s=0.7, reset_count=2, frame_seq=9)
    assert StepMarker.parse(m.to_bytes()) == m
    assert StepMarker(1, 0.1, 3, 0).order > m.order > StepMarker(8, 0.8, 1, 0).order
    for bad in ({"step": "7", "sim_time_s": 0.7, "reset_count": 2, "frame_seq": 9},
                {"step": 7, "sim_time_s": 0.7, "reset_count": 2, "frame_seq": -2},
                {"step": 7, "sim_time_s": None, "reset_count": 2, "frame_seq": 1}):
        with pytest.raises(ContractError):
            StepMarker.parse(json.dumps(bad).encode())


def test_reset_request_bounds_come_from_the_model():
    params = GarbiParams()
    limits = ResetLimits.for_model(params)
    surge, yaw = model.speed_limits(params.vehicle)
    assert limits.max_surge_mps == surge == pytest.approx(1.5 * model.top_speed_mps(
        params.vehicle))
    assert limits.max_yaw_rate_rps == yaw
    assert ResetRequest.parse(b"", limits) == ResetRequest()
    assert ResetRequest.parse(b'{"seed": 4}', limits).seed == 4
    polar = ResetRequest.parse({"target": {"bearing_deg": 10, "distance_m": 2}}, limits)
    assert polar.target_polar == (math.radians(10), 2.0)
    xy = ResetRequest.parse({"target": {"x_m": 2, "y_m": -0.5}, "robot": {"heading_deg": 90}},
                            limits)
    assert xy.target_xy == (2.0, -0.5) and xy.robot.heading_rad == pytest.approx(math.pi / 2)
    for req in ResetRequest(seed=9), xy, polar:
        assert ResetRequest.parse(req.to_json(), limits) == req
    refused = [{"robot": {"yaw_rate_rps": 1000}, "seed": 1}, {"robot": {"surge_mps": 1e308}},
               {"robot": {"x_m": 1e308}}, {"seed": 1, "target": {"x_m": 1, "y_m": 0}},
               {"seed": True}, {"seed": -1}, {"seed": 2**32}, {"target": {"distance_m": 2}},
               {"target": {"bearing_deg": 0, "distance_m": 0}}, {"target": [1, 2]},
               {"robot": {"heading_rad": 1, "heading_deg": 2}}, {"colour": "red"},
               {"robot": {"x_m": math.nan}}, [1, 2], "seed"]
    for req in refused:
        with pytest.raises(ContractError):
            ResetRequest.parse(json.dumps(req).encode(), limits)
    # the bound follows the model: a faster vehicle may start faster
    quick = replace(params.vehicle, thruster_max_force_n=4 * params.vehicle.thruster_max_force_n)
    fast = ResetLimits.for_model(params.replace(vehicle=quick))
    assert fast.max_surge_mps > 1.9 * limits.max_surge_mps


def test_reset_reply_needs_integer_reset_count_and_step():
    reply = ResetReply.parse(b'{"reset_count": 3, "step": 40, "robot": {}}')
    assert (reply.reset_count, reply.step) == (3, 40) and reply.state["robot"] == {}
    for bad in (b"[]", b"7", b'"s"', b'{"reset_count": "3", "step": 1}',
                b'{"reset_count": 3, "step": null}', b'{"step": 3}'):
        with pytest.raises(ContractError):
            ResetReply.parse(bad)


def test_integration_problems_come_from_time_constants_against_the_sub_step():
    nominal = VehicleParams()
    assert model.integration_problems(nominal) == []
    # the emulator once died on SIM_YAW_INERTIA = 0.1: now it is refused for a reason
    problems = model.integration_problems(replace(nominal, yaw_inertia=0.1))
    assert len(problems) == 1 and problems[0].startswith("yaw time constant")
    # and the boundary sits where the time constant is twice the sub-step
    _, r_max = model.speed_limits(nominal)
    tau_needed = 2 * nominal.substep_s
    boundary = tau_needed * (nominal.yaw_linear_drag + 2 * nominal.yaw_quadratic_drag * r_max)
    assert model.integration_problems(replace(nominal, yaw_inertia=boundary * 1.01)) == []
    assert model.integration_problems(replace(nominal, yaw_inertia=boundary * 0.99))
    # below the boundary the integration really does go wrong: full yaw from the speed limit
    state = model.VehicleState(yaw_rate_rps=r_max)
    unstable = replace(nominal, yaw_inertia=0.1)
    blew_up = False
    for _ in range(3):
        try:
            state = model.step(state, 0.0, 1.0, 0.1, unstable)
        except (OverflowError, ValueError):  # what killed the emulator
            blew_up = True
            break
    assert blew_up or not model.is_physical(state, unstable, 1000.0)
    ok = model.step(model.VehicleState(yaw_rate_rps=r_max), 0.0, 1.0, 0.1, nominal)
    assert model.is_physical(ok, nominal, 1000.0)


def test_decode_json_object_names_what_was_refused():
    with pytest.raises(ContractError) as info:
        decode_json_object(b"[1]", "sim/state")
    assert info.value.what == "sim/state" and "list" in info.value.why
    assert decode_json_object(b'{"a": 1}', "x") == {"a": 1}


class _Message:
    def __init__(self, data, log_time_ns):
        self.data, self.log_time_ns = data, log_time_ns


class _Log:
    def __init__(self, records):
        self.records = [_Message(r, i * 10) for i, r in enumerate(records)]

    def on(self, topic):
        assert topic == topics.EPISODE
        return self.records


def record(event, episode, **kw):
    base = topics.episode_record(event, episode=episode, reset_seed=kw.pop("seed", 5),
                                 reset=True, step=kw.pop("step", 0), wall_time_ns=1,
                                 episode_return=kw.pop("ret", 0.0),
                                 steps=kw.pop("steps", 0), success=kw.pop("success", False),
                                 reason=kw.pop("reason", ""))
    return base


def test_episodes_pairs_records_and_skips_foreign_ones():
    log = _Log([record("start", 0), record("end", 0, ret=-12.0, steps=13, success=True,
                                           reason="success"),
                record("start", 1), {"event": "no_reset_queryable"},
                record("aborted", 1, ret=-3.0, steps=3, reason="vehicle lost"),
                [1, 2, 3], "text", {"event": "end", "return": "bad", "steps": 2},
                record("start", 2), record("end", 2, ret=-500.0, steps=500,
                                           reason="timeout"),
                record("start", 3)])
    problems: list[str] = []
    eps = ep.episodes(log, problems)
    assert [e.outcome for e in eps] == ["success", "aborted", "timeout", "timeout",
                                        "unfinished"]
    assert [e.ended for e in eps] == [True, False, True, True, False]
    assert (eps[2].episode_return, eps[2].steps) == (None, 2)  # the end with a text return
    assert eps[0].episode_return == -12.0 and eps[0].steps == 13 and eps[0].success
    assert eps[0].reset_seed == 5 and eps[0].start_ns == 0 and eps[0].end_ns == 10
    assert eps[0].to_dict()["return"] == -12.0
    assert len(problems) == 3  # the list, the string and the end with a text return


def test_episode_records_carry_their_reset_on_both_ends():
    start = record("start", 4, seed=9)
    end = record("end", 4, seed=9, ret=-1.0, steps=2)
    assert (start["reset_seed"], start["reset"]) == (end["reset_seed"], end["reset"]) == (9, True)
    unseeded = topics.episode_record("start", episode=0, reset_seed=None, reset=False, step=0,
                                     wall_time_ns=0, episode_return=0.0, steps=0,
                                     success=False, reason="")
    assert unseeded["reset_seed"] == -1


# ----------------------------------------------------------------------------- signing
def test_signing_key_file_raw_or_passphrase(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "text").write_text("  correct horse \n")
    (tmp_path / "empty").write_text("   \n")
    (tmp_path / "binary").write_bytes(b"\xff\xfe\x00\x81" * 3)
    assert signing.load_signing_key(tmp_path / "raw") == raw
    assert signing.load_signing_key(tmp_path / "text") == hashlib.sha256(
        b"correct horse").digest()
    for name in ("empty", "binary", "missing"):
        with pytest.raises(signing.SigningKeyError):
            signing.load_signing_key(tmp_path / name)


def signed_packet(key: bytes, timestamp: int, link_id: int = 0, src=(1, 1),
                  good: bool = True) -> bytes:
    """A minimal MAVLink 2 signed frame: header, an empty payload, CRC, link id, time
    stamp and signature (the verifier reads only the last 13 bytes and the prefix)."""
    body = bytes([0xFD, 0, 0x01, 0, 7, src[0], src[1], 0, 0, 0]) + b"\x00\x00"
    signed = body + bytes([link_id]) + struct.pack("<IH", timestamp & 0xFFFFFFFF,
                                                  timestamp >> 32)
    sig = hashlib.sha256(key + signed).digest()[:6] if good else b"\x00" * 6
    return signed + sig


def test_a_forged_packet_cannot_lock_out_the_real_stream():
    key = bytes(range(32))
    v = signing.Verifier(key)
    now = signing.timestamp_now()
    assert v.check(signed_packet(key, now), 1, 1) == signing.OK
    forged = signed_packet(key, 2**48 - 1, good=False)
    assert v.check(forged, 1, 1) == signing.BAD_SIGNATURE
    assert v.check(signed_packet(key, now + 10), 1, 1) == signing.OK  # not locked out
    assert v.check(signed_packet(key, now + 10), 1, 1) == signing.REPLAYED
    assert (v.counts.good, v.counts.bad_signature, v.counts.replayed) == (2, 1, 1)


def test_replay_state_is_shared_by_every_verifier_of_a_vehicle():
    key = bytes(range(32))
    guard = signing.ReplayGuard()
    link_a, link_b = signing.Verifier(key, guard), signing.Verifier(key, guard)
    packet = signed_packet(key, signing.timestamp_now())
    assert link_a.check(packet, 255, 190) == signing.OK
    assert link_b.check(packet, 255, 190) == signing.REPLAYED  # captured on a, replayed on b
    stale = signed_packet(key, signing.timestamp_now() - 7_000_000, link_id=3)
    assert link_b.check(stale, 255, 190) == signing.REPLAYED  # a new stream 70 s old
