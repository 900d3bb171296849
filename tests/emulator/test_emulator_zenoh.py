"""The emulator's Zenoh side with a real Zenoh peer: frames, camera info, reset, liveliness,
and lockstep determinism."""

from __future__ import annotations

import hashlib
import json
import math
import time

import cv2
import numpy as np
import pytest
import zenoh
from _emulator_harness import (
    EmulatorProcess,
    arm,
    connect_client,
    gcs_heartbeat,
    zenoh_get_json,
    zenoh_session,
)

from firmware_emulator.renderer import segment_red_sphere
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core.camera import view_from_image, view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState

P = GarbiParams()
K = VehicleKeys()


@pytest.fixture(scope="module")
def emulator():
    emu = EmulatorProcess("--seed", "5")
    yield emu
    assert emu.stop() == 0


@pytest.fixture(scope="module")
def session(emulator):
    with zenoh_session(emulator.zenoh_endpoint) as s:
        yield s


def decode(sample):
    image = cv2.imdecode(np.frombuffer(sample.payload.to_bytes(), np.uint8), cv2.IMREAD_COLOR)
    return image, json.loads(sample.attachment.to_bytes())


@pytest.mark.timeout(30)
def test_frames_arrive_at_12_5_hz_with_their_metadata(session):
    sub = session.declare_subscriber(K.image, zenoh.handlers.FifoChannel(256))
    try:
        first = sub.recv()
        t0 = time.monotonic()
        samples = [first]
        while time.monotonic() - t0 < 2.0:
            samples.append(sub.recv())
        elapsed = time.monotonic() - t0
    finally:
        sub.undeclare()
    metas = [decode(s)[1] for s in samples]
    rate = (len(samples) - 1) / elapsed
    assert 11.5 <= rate <= 13.5, rate
    seqs = [x["seq"] for x in metas]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing dropped or reordered
    dts = np.diff([x["sim_time_s"] for x in metas])
    assert np.allclose(dts, 0.08, atol=1e-6)
    walls = np.diff([x["wall_time_ns"] for x in metas]) / 1e9
    assert abs(walls.mean() - 0.08) < 0.004
    image, meta = decode(samples[-1])
    assert image.shape == (240, 320, 3)
    assert (meta["width"], meta["height"]) == (320, 240) and "reset_count" in meta


@pytest.mark.timeout(20)
def test_camera_info_and_liveliness(session):
    ok, info = zenoh_get_json(session, K.info)
    assert ok
    assert (info["width"], info["height"], info["format"]) == (320, 240, "jpeg")
    assert info["fx"] == pytest.approx(P.camera.focal_length_px)
    assert (info["cx"], info["cy"]) == (160.0, 120.0)
    assert info["hfov_deg"] == 57.0 and info["rate_hz"] == 12.5
    replies = list(session.liveliness().get(K.alive, timeout=5.0))
    assert any(r.ok is not None and str(r.ok.key_expr) == K.alive for r in replies)


@pytest.mark.timeout(30)
def test_sim_reset_places_the_target_as_asked(session):
    frames = session.declare_subscriber(K.image, zenoh.handlers.FifoChannel(256))
    try:
        ok, state = zenoh_get_json(session, K.reset,
                                   {"target": {"bearing_deg": 12.0, "distance_m": 2.0}})
        assert ok
        b = math.radians(12.0)
        assert state["target"]["x_m"] == pytest.approx(2.0 * math.cos(b), abs=1e-12)
        assert state["target"]["y_m"] == pytest.approx(2.0 * math.sin(b), abs=1e-12)
        assert state["robot"] == {"x_m": 0.0, "y_m": 0.0, "heading_rad": 0.0, "surge_mps": 0.0,
                                  "yaw_rate_rps": 0.0}
        view = view_target(VehicleState(), (state["target"]["x_m"], state["target"]["y_m"]),
                           P.camera, P.task)
        assert (state["fx"], state["fy"]) == pytest.approx((view.fx, view.fy))
        assert state["episode_step"] == 0 and state["visible"]
        # the frame captured at the new episode's t = 0 was published before the reply
        deadline = time.monotonic() + 3.0
        frame = None
        while time.monotonic() < deadline:
            sample = frames.try_recv()
            if sample is None:
                time.sleep(0.005)
                continue
            image, meta = decode(sample)
            if meta["reset_count"] == state["reset_count"]:
                frame = (image, meta)
                break
        assert frame is not None and frame[1]["sim_time_s"] == pytest.approx(state["sim_time_s"])
        u, r = segment_red_sphere(frame[0])
        fx, fy = view_from_image(u, r, P.camera, P.task)
        assert abs(fy - view.fy) < 0.01 and abs(fx - view.fx) < 0.03
    finally:
        frames.undeclare()
    # a given position, with a robot pose
    ok, state = zenoh_get_json(session, K.reset,
                               {"target": {"x_m": 3.0, "y_m": -1.0},
                                "robot": {"x_m": 1.0, "heading_deg": -20.0}})
    assert ok and state["target"] == {"x_m": 3.0, "y_m": -1.0}
    assert state["robot"]["x_m"] == 1.0
    assert state["robot"]["heading_rad"] == pytest.approx(math.radians(-20.0))
    # random from a seed: reproducible, and inside the reset distribution
    ok1, s1 = zenoh_get_json(session, K.reset, {"seed": 11})
    ok2, s2 = zenoh_get_json(session, K.reset, {"seed": 11})
    assert ok1 and ok2 and s1["target"] == s2["target"]
    assert s2["reset_count"] == s1["reset_count"] + 1
    assert P.task.reset_distance_min_m <= s1["distance_m"] <= P.task.reset_distance_max_m
    assert abs(s1["fy"]) <= 1.0
    # bad requests are refused and change nothing
    for bad in ({"target": {"bearing_deg": 5}}, {"seed": -1}, {"teleport": 1},
                {"target": {"x_m": float("inf"), "y_m": 0}}):
        ok, reply = zenoh_get_json(session, K.reset, bad)
        assert not ok and "error" in reply
    ok, info = zenoh_get_json(session, K.info)
    assert ok


def run_lockstep(seed: int, n_steps: int = 40) -> dict:
    """Drive a lockstep emulator for ``n_steps`` with a fixed command pattern; returns the
    frame hashes by sequence number and the states by step."""
    emu = EmulatorProcess("--lockstep", "--seed", str(seed))
    try:
        with zenoh_session(emu.zenoh_endpoint) as s:
            frames = s.declare_subscriber(K.image, zenoh.handlers.FifoChannel(1024))
            states = s.declare_subscriber(K.state, zenoh.handlers.FifoChannel(1024))
            steps = s.declare_subscriber(K.step, zenoh.handlers.FifoChannel(1024))
            gcs = connect_client(emu.mav_port)
            assert arm(gcs).result == 0
            # a reset makes the start independent of when we subscribed
            ok, start = zenoh_get_json(s, K.reset, {"seed": 99})
            assert ok
            hashes, by_step, frame_times = {}, {}, []

            def collect_until(step: int):
                deadline = time.monotonic() + 5.0
                while time.monotonic() < deadline:
                    got = False
                    for sub, kind in ((frames, "f"), (states, "s")):
                        sample = sub.try_recv()
                        while sample is not None:
                            got = True
                            if kind == "f":
                                image = sample.payload.to_bytes()
                                meta = json.loads(sample.attachment.to_bytes())
                                if meta["reset_count"] == start["reset_count"]:
                                    hashes[meta["seq"]] = hashlib.sha256(image).hexdigest()
                                    frame_times.append(meta["sim_time_s"])
                            else:
                                st = json.loads(sample.payload.to_bytes())
                                if st["reset_count"] == start["reset_count"]:
                                    st.pop("wall_time_ns")
                                    by_step[st["step"]] = st
                            sample = sub.try_recv()
                    marker = steps.try_recv()
                    while marker is not None:
                        body = json.loads(marker.payload.to_bytes())
                        if body["step"] == step and body["reset_count"] == start["reset_count"]:
                            # everything of that period arrived before its marker
                            collect_tail()
                            return body
                        marker = steps.try_recv()
                    if not got:
                        time.sleep(0.0005)
                raise AssertionError(f"no sim/step {step}")

            def collect_tail():
                for sub in (frames, states):
                    sample = sub.try_recv()
                    while sample is not None:
                        if sub is frames:
                            meta = json.loads(sample.attachment.to_bytes())
                            if meta["reset_count"] == start["reset_count"]:
                                hashes[meta["seq"]] = hashlib.sha256(
                                    sample.payload.to_bytes()).hexdigest()
                                frame_times.append(meta["sim_time_s"])
                        else:
                            st = json.loads(sample.payload.to_bytes())
                            if st["reset_count"] == start["reset_count"]:
                                st.pop("wall_time_ns")
                                by_step[st["step"]] = st
                        sample = sub.try_recv()

            collect_until(start["step"])
            for k in range(n_steps):
                x, r = (500, 300) if (k // 7) % 2 == 0 else (500, -300)
                if k % 10 == 0:
                    gcs_heartbeat(gcs)
                gcs.mav.manual_control_send(1, x, 0, 500, r, 0)
                marker = collect_until(start["step"] + k + 1)
                assert max(frame_times) <= marker["sim_time_s"] + 1e-9
                assert marker["step"] in by_step  # its sim/state came first
            gcs.close()
            for sub in (frames, states, steps):
                sub.undeclare()
            return {"hashes": hashes, "states": by_step, "start": start,
                    "frame_times": frame_times}
    finally:
        assert emu.stop() == 0


@pytest.mark.timeout(60)
def test_lockstep_is_deterministic_for_a_seed():
    a = run_lockstep(seed=21)
    b = run_lockstep(seed=21)
    n = 40
    # one frame at t = 0, then 12.5 Hz of simulated time: 40 periods of 0.1 s -> 50 frames
    assert len(a["hashes"]) == 1 + n * 0.1 * 12.5
    assert np.allclose(np.diff(sorted(a["frame_times"])), 0.08)
    assert a["hashes"] == b["hashes"]
    assert a["states"] == b["states"]
    assert len(a["states"]) == n + 1
    last = a["states"][a["start"]["step"] + n]
    assert last["episode_step"] == n and last["robot"]["x_m"] > 0.1  # it moved
    c = run_lockstep(seed=22, n_steps=3)  # another seed renders other noise
    common = sorted(set(a["hashes"]) & set(c["hashes"]))
    assert common and any(a["hashes"][k] != c["hashes"][k] for k in common)


@pytest.mark.timeout(40)
def test_speed_mismatch_and_connect_to_a_listening_peer():
    """--speed 4 runs simulated time at 4x the wall clock; --mismatch adds camera latency
    and frame drops; --zenoh-connect joins a peer that listens (here: the test)."""
    from _emulator_harness import free_port

    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as s:
        frames = s.declare_subscriber(K.image, zenoh.handlers.FifoChannel(1024))
        states = s.declare_subscriber(K.state, zenoh.handlers.FifoChannel(1024))
        thrusters = s.declare_subscriber(K.thrusters, zenoh.handlers.FifoChannel(1024))
        emu = EmulatorProcess("--speed", "4", "--mismatch", "latency-100ms,frame-drops",
                              "--zenoh-connect", f"tcp/127.0.0.1:{port}")
        try:
            assert f"connecting to tcp/127.0.0.1:{port}" in emu.startup_line
            first = json.loads(states.recv().payload.to_bytes())
            t0 = time.monotonic()
            metas, delays = [], []
            while time.monotonic() - t0 < 2.0:
                sample = frames.recv()
                meta = json.loads(sample.attachment.to_bytes())
                metas.append(meta)
                delays.append(time.time_ns() - meta["wall_time_ns"])
            elapsed = time.monotonic() - t0
            last = None
            while (sample := states.try_recv()) is not None:
                last = json.loads(sample.payload.to_bytes())
            thrust = json.loads(thrusters.recv().payload.to_bytes())
        finally:
            assert emu.stop() == 0
    sim_rate = (last["sim_time_s"] - first["sim_time_s"]) / elapsed
    assert 3.4 <= sim_rate <= 4.6, sim_rate
    # 12.5 Hz of simulated time = 50 Hz of wall time, less ~10 % dropped
    seqs = [m["seq"] for m in metas]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
    dropped = (seqs[-1] - seqs[0] + 1) - len(seqs)
    assert 0 < dropped < 0.3 * len(seqs)
    assert 35 <= len(metas) / elapsed <= 55
    # 100 ms of simulated latency = 25 ms of wall time between capture and publication
    assert 0.018 <= float(np.median(delays)) / 1e9 <= 0.045
    assert set(thrust) >= {"sim_time_s", "surge_cmd", "yaw_cmd", "port_n", "stbd_n", "armed"}
