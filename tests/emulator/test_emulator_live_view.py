"""The emulator's ``--foxglove``: a real WebSocket client watches the ground truth of a
lockstep run driven by a real pymavlink ground station (MANUAL_CONTROL over UDP)."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import struct
import subprocess
import threading
import time

import pytest
from _emulator_harness import (
    EmulatorProcess,
    arm,
    connect_client,
    emulator_command,
    gcs_heartbeat,
)
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from garbi_hil.contract import log_topics as topics

websockets = pytest.importorskip("websockets")

WANTED = (topics.TRUTH_IMAGE, topics.TRUTH_CALIBRATION, topics.TRUTH_POSE,
          topics.TRUTH_TARGET, topics.TRUTH_SCENE, topics.TRUTH_TRANSFORMS, topics.TRUTH_STATE)


async def watch(port: int, timeout: float = 15.0):
    """Advertised channels, then the first message of each wanted topic."""
    from websockets.asyncio.client import connect
    # the server keeps streaming after a close frame: do not wait the default 10 s for it
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                       close_timeout=0.5) as ws:
        channels: dict[str, dict] = {}
        while not all(t in channels for t in WANTED):
            m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
            if m["op"] == "advertise":
                channels.update({c["topic"]: c for c in m["channels"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(WANTED)]}))
        got: dict[str, bytes] = {}
        while len(got) < len(WANTED):
            frame = await asyncio.wait_for(ws.recv(), timeout)
            if isinstance(frame, bytes) and frame[0] == 0x01:
                sub = struct.unpack_from("<I", frame, 1)[0]
                got.setdefault(WANTED[sub], frame[13:])
        return channels, got


@pytest.mark.timeout(60)
def test_a_viewer_watches_the_ground_truth_of_a_lockstep_run(tmp_path):
    emu = EmulatorProcess("--lockstep", "--seed", "3", "--foxglove", "127.0.0.1:0",
                          "--stats-json", str(tmp_path / "stats.json"))
    stop = threading.Event()
    try:
        url = re.search(r"ground truth on Foxglove ws://127\.0\.0\.1:(\d+)", emu.startup_line)
        assert url, emu.startup_line
        gcs = connect_client(emu.mav_port)
        assert arm(gcs).result == 0

        def drive():  # the ground station's lockstep: each MANUAL_CONTROL is one step
            k = 0
            while not stop.is_set():
                if k % 10 == 0:
                    gcs_heartbeat(gcs)
                gcs.mav.manual_control_send(1, 600, 0, 500, 300, 0)
                k += 1
                time.sleep(0.01)

        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        channels, got = asyncio.run(watch(int(url.group(1))))
        stop.set()
        driver.join(2)
        assert emu.alive()
    finally:
        stop.set()
        assert emu.stop() == 0
    assert channels[topics.TRUTH_IMAGE]["schemaName"] == "foxglove.CompressedImage"
    assert channels[topics.TRUTH_STATE]["encoding"] == "json"
    image = CompressedImage.FromString(got[topics.TRUTH_IMAGE])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8" and image.frame_id == "camera"
    calibration = CameraCalibration.FromString(got[topics.TRUTH_CALIBRATION])
    assert (calibration.frame_id, calibration.width, calibration.height) == ("camera", 320, 240)
    pose = PoseInFrame.FromString(got[topics.TRUTH_POSE])
    target = PoseInFrame.FromString(got[topics.TRUTH_TARGET])
    assert pose.frame_id == target.frame_id == "ned"
    state = json.loads(got[topics.TRUTH_STATE])
    assert state["target"]["x_m"] == pytest.approx(target.pose.position.x)
    sphere = SceneUpdate.FromString(got[topics.TRUTH_SCENE]).entities[0].spheres[0]
    assert sphere.size.x == pytest.approx(0.30) and sphere.pose.position.y == pytest.approx(
        target.pose.position.y)
    tf = FrameTransforms.FromString(got[topics.TRUTH_TRANSFORMS])
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [
        ("ned", "base_link"), ("base_link", "camera")]
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["steps"] > 0 and stats["foxglove"]["sent"] >= len(WANTED)
    assert stats["foxglove"]["errors"] == 0


def run_emulator(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(emulator_command("--mavlink", "udpin:127.0.0.1:0", "--zenoh-listen",
                                           "tcp/127.0.0.1:0", *args),
                          capture_output=True, text=True, timeout=30)


@pytest.mark.timeout(60)
def test_bad_foxglove_addresses_are_one_line_errors():
    bad = run_emulator("--foxglove", "host:port")
    assert bad.returncode == 2 and "--foxglove" in bad.stderr and "Traceback" not in bad.stderr
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        taken = run_emulator("--foxglove", f"127.0.0.1:{busy.getsockname()[1]}")
    finally:
        busy.close()
    assert taken.returncode == 2, taken.stderr
    assert "cannot serve Foxglove" in taken.stderr and "Traceback" not in taken.stderr
    assert len(taken.stderr.strip().splitlines()) == 1


def truth_state(i: int) -> dict:
    return {"step": i, "wall_time_ns": 1_000 + i, "robot": {"x_m": 0.1 * i, "y_m": 0.0,
            "heading_rad": 0.0}, "target": {"x_m": 5.0, "y_m": 1.0}, "fx": 0.0}


def test_an_unwatched_view_builds_nothing_and_a_slow_one_never_blocks_the_loop():
    from firmware_emulator.live_view import TruthView
    from garbi_hil.core.params import CameraParams
    from garbi_hil.view.live_view import LiveView

    view = TruthView(LiveView(port=0), CameraParams())
    try:
        view.frame(b"\xff\xd8jpeg", json.dumps({"wall_time_ns": 5}).encode())
        for i in range(50):
            view.state(truth_state(i))
        deadline = time.monotonic() + 5
        while view.watched and time.monotonic() < deadline:
            time.sleep(0.01)
        # the first record of each channel advertises it; nobody subscribed to the rest
        assert view.live.sent == 7 and view.dropped == 0 and view.errors == 0
        assert not view.watched  # so the loop no longer even queues
        view.state(truth_state(51))
        assert not view._queue  # noqa: SLF001
    finally:
        view.close()
    slow = TruthView(LiveView(port=0), CameraParams(), backlog=4)
    slow._show_state = lambda state: time.sleep(0.05)  # a view thread that lags far behind
    try:
        t0 = time.perf_counter()
        for i in range(200):
            slow.state(truth_state(i))
        assert time.perf_counter() - t0 < 0.5  # queued only: 200 shown would take 10 s
        assert slow.dropped >= 190  # the oldest went
    finally:
        slow.close()
