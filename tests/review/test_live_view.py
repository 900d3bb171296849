"""The live Foxglove view: a real WebSocket client sees the dive log's channels, as written.

The client speaks Foxglove's WebSocket protocol with the ``websockets`` package: it reads
``serverInfo`` and ``advertise``, subscribes, and decodes the binary message frames
(opcode 0x01, subscription id, log time, payload).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import shutil
import struct

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from mcap.reader import make_reader

from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.contract import log_protos
from garbi_hil.contract import log_topics as topics
from garbi_hil.core.params import CameraParams
from garbi_hil.view.live_view import LiveView, LiveViewError, Tee, parse_address

websockets = pytest.importorskip("websockets")
needs_prlimit = pytest.mark.skipif(shutil.which("prlimit") is None,
                                   reason="needs util-linux prlimit to limit a child's fds")


async def watch(port: int, wanted: int, then=None, timeout: float = 5.0,
                subprotocol: str = "foxglove.sdk.v1"):
    """Connect, collect the advertised channels until ``wanted`` are known, subscribe to
    all, call ``then()``, and return (channels by topic, [(topic, log_time, payload)])."""
    from websockets.asyncio.client import connect
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol]) as ws:
        assert ws.subprotocol == subprotocol
        info = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        assert info["op"] == "serverInfo"
        channels: dict[str, dict] = {}
        while len(channels) < wanted:
            m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
            if m["op"] == "advertise":
                channels.update({c["topic"]: c for c in m["channels"]})
        by_sub = dict(enumerate(channels))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in by_sub.items()]}))
        await asyncio.sleep(0.3)  # the server applies the subscription on its own thread
        if then is not None:
            then()
        got = []
        while len(got) < wanted:
            frame = await asyncio.wait_for(ws.recv(), timeout)
            assert isinstance(frame, bytes) and frame[0] == 0x01
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            got.append((by_sub[sub], log_time, frame[13:]))
        return channels, got


def records(sink, stamp: int) -> None:
    cam = CameraParams()
    sink.write_proto(topics.CAMERA_IMAGE, log_protos.compressed_image(b"\xff\xd8x", stamp),
                     stamp)
    sink.write_proto(topics.CAMERA_CALIBRATION, log_protos.calibration_of(cam, stamp),
                     stamp)
    sink.write_proto(topics.TRANSFORMS, log_protos.frame_transforms(stamp, 1.0, 2.0, 0.5, cam),
                     stamp)
    sink.write_json(topics.REWARD, {"step": stamp, "reward": -1.0}, stamp)


# foxglove.sdk.v1: Foxglove (the SDK's name); foxglove.websocket.v1: Lichtblick, older Studio
@pytest.mark.parametrize("subprotocol", ["foxglove.sdk.v1", "foxglove.websocket.v1"])
def test_live_channels_are_the_dive_logs_channels(tmp_path, subprotocol):
    path = tmp_path / "dive.mcap"
    live = LiveView(port=0)
    try:
        tee = Tee(DiveLogWriter(path), live)
        records(tee, 1_000)  # channels exist once their first record is written
        channels, got = asyncio.run(watch(live.port, 4, then=lambda: records(tee, 2_000),
                                          subprotocol=subprotocol))
        tee.finish()
    finally:
        live.close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        logged = {c.topic: (c.message_encoding, summary.schemas[c.schema_id])
                  for c in summary.channels.values()}
        payloads = {}
        for _schema, channel, message in reader.iter_messages():
            payloads.setdefault(channel.topic, []).append(message.data)
    assert set(channels) == set(logged)
    for topic, c in channels.items():
        encoding, schema = logged[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (
            encoding, schema.name, schema.encoding)
        live_schema = (base64.b64decode(c["schema"]) if c["schemaEncoding"] == "protobuf"
                       else c["schema"].encode())
        assert live_schema == schema.data, topic
    # what the viewer received is byte for byte the log's second record of each topic
    for topic, log_time, payload in got:
        assert log_time == 2_000
        assert payload == payloads[topic][1], topic


def test_camera_calibration_and_transforms_follow_the_camera_model():
    cam = CameraParams()
    cal = log_protos.calibration_of(cam, 5)
    f = cam.focal_length_px
    assert cal.frame_id == log_protos.CAMERA_FRAME == "camera"
    assert (cal.width, cal.height) == (320, 240)
    assert list(cal.K) == pytest.approx([f, 0, 160, 0, f, 120, 0, 0, 1])
    assert f == pytest.approx(160 / math.tan(math.radians(57 / 2)))
    tf = log_protos.frame_transforms(5, 1.0, 2.0, math.pi / 2, cam)
    chain = [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms]
    assert chain == [("ned", "base_link"), ("base_link", "camera")]
    body = tf.transforms[0]
    q = (body.rotation.x, body.rotation.y, body.rotation.z, body.rotation.w)
    assert q == pytest.approx((0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)))
    # the camera's optical axis (z) points along the vehicle's x (forward)
    x, y, z, w = (tf.transforms[1].rotation.x, tf.transforms[1].rotation.y,
                  tf.transforms[1].rotation.z, tf.transforms[1].rotation.w)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert rot @ [0, 0, 1] == pytest.approx([1, 0, 0])
    assert rot @ [0, 1, 0] == pytest.approx([0, 0, 1])  # image down is vehicle down
    assert isinstance(FrameTransforms.FromString(tf.SerializeToString()), FrameTransforms)
    assert CompressedImage.FromString(
        log_protos.compressed_image(b"j", 3).SerializeToString()).frame_id == "camera"


def test_bad_addresses_and_busy_ports_are_clear_errors():
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address(":9001") == ("127.0.0.1", 9001)
    assert parse_address("localhost") == ("localhost", 8765)
    with pytest.raises(LiveViewError):
        parse_address("host:port")
    first = LiveView(port=0)
    try:
        with pytest.raises(LiveViewError, match="cannot serve Foxglove"):
            LiveView(port=first.port)
    finally:
        first.close()
    first.write_json(topics.REWARD, {"a": 1})  # after close: ignored, never raises


@pytest.mark.timeout(120)
def test_a_viewer_watches_a_lockstep_dive(tmp_path):
    """The agent's --foxglove during a real dive: the viewer sees the log's channels,
    subscribes, and receives a camera frame and a pose while the dive runs."""
    from agent_harness import Link, Processes

    from garbi_hil.rig.loopback import free_port
    port = free_port()
    link = Link()
    wanted = (topics.CAMERA_IMAGE, topics.VEHICLE_POSE, topics.CAMERA_CALIBRATION,
              topics.TRANSFORMS)

    async def view():
        from websockets.asyncio.client import connect
        deadline = asyncio.get_running_loop().time() + 40
        while True:  # the agent starts its server once the log is open
            try:
                ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
                break
            except OSError:
                if asyncio.get_running_loop().time() > deadline:
                    raise
                await asyncio.sleep(0.1)
        async with ws:
            channels: dict[str, dict] = {}
            while not all(t in channels for t in wanted):
                m = json.loads(await asyncio.wait_for(ws.recv(), 20))
                if m["op"] == "advertise":
                    channels.update({c["topic"]: c for c in m["channels"]})
            def subscribe(topics_: tuple[str, ...]) -> str:
                return json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": wanted.index(t), "channelId": channels[t]["id"]} for t in topics_]})
            # The SDK can send a channel's advertise before it knows the channel for this
            # client; a subscribe in that window is answered "Unknown channel ID" (seen under
            # load for /camera/calibration, advertised last). A viewer subscribes again.
            await asyncio.sleep(0.3)
            await ws.send(subscribe(wanted))
            got: dict[str, bytes] = {}
            seen: dict[str, int] = {}
            while len(got) < len(wanted):
                try:
                    frame = await asyncio.wait_for(ws.recv(), 20)
                except Exception as exc:
                    raise AssertionError(f"the viewer got only {seen}: {exc}") from exc
                if isinstance(frame, bytes) and frame[0] == 0x01:
                    topic = wanted[struct.unpack_from("<I", frame, 1)[0]]
                    got.setdefault(topic, frame[13:])
                    seen[topic] = seen.get(topic, 0) + 1
                elif isinstance(frame, str) and "Unknown channel" in frame:
                    seen[frame] = seen.get(frame, 0) + 1
                    unknown = int(frame.rsplit(":", 1)[1].strip(' "}'))
                    await asyncio.sleep(0.2)
                    await ws.send(subscribe(tuple(t for t in wanted
                                                  if channels[t]["id"] == unknown)))
            return channels, got

    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "4", log=tmp_path / "emu.log")
        # a dive long enough to outlast the viewer (lockstep runs hundreds of steps a second)
        agent = procs.agent(link, "--duration", "90", "--seed", "4", "--foxglove",
                            f"127.0.0.1:{port}", "--log", str(tmp_path / "dive.mcap"),
                            log=tmp_path / "agent.log")
        channels, got = asyncio.run(view())
        assert agent.poll() is None, "the dive should still be running while it is watched"
    assert channels[topics.CAMERA_IMAGE]["schemaName"] == "foxglove.CompressedImage"
    image = CompressedImage.FromString(got[topics.CAMERA_IMAGE])
    assert image.format == "jpeg" and image.data[:2] == b"\xff\xd8" and image.frame_id == "camera"
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    pose = PoseInFrame.FromString(got[topics.VEHICLE_POSE])
    assert pose.frame_id == "ned"
    calibration = CameraCalibration.FromString(got[topics.CAMERA_CALIBRATION])
    assert (calibration.width, calibration.height) == (320, 240)
    tf = FrameTransforms.FromString(got[topics.TRANSFORMS])
    assert [t.child_frame_id for t in tf.transforms] == ["base_link", "camera"]


@pytest.mark.timeout(120)
def test_a_flood_of_unknown_channel_ids_is_refused_quietly(capfd):
    """Issue 16 (4): one subscribe listing 200,000 unknown channel ids (8 MB) made the SDK
    log a line per id and kept a fresh viewer waiting for 18 s. Now the message is refused
    for its size, a smaller one reaches the SDK without its unknown ids, stderr stays quiet
    and a fresh viewer gets its data at once."""
    from websockets.asyncio.client import connect

    live = LiveView(port=0)

    async def flood():
        url = f"ws://127.0.0.1:{live.port}"
        for ids in (200_000, 300):  # 8 MB, and 11 kB (within the size limit)
            ws = await connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
            await asyncio.wait_for(ws.recv(), 5)  # serverInfo
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": 1_000_000 + i} for i in range(ids)]}))
            if ids > 1_000:
                # The front closes the connection on the oversized message. The client is
                # not closed again: websockets' close() on a connection the peer tore down
                # mid-send can fail in the library itself (a transport without its loop).
                await asyncio.wait_for(ws.wait_closed(), 30)
            else:
                await asyncio.sleep(0.5)
                await ws.close()
        # a fresh viewer: what it is sent arrives within the usual few seconds
        return await watch(live.port, 4, then=lambda: records(live, 2_000), timeout=5.0)

    try:
        records(live, 1_000)
        channels, got = asyncio.run(flood())
    finally:
        live.close()
    err = capfd.readouterr().err
    assert len(err.splitlines()) <= 2, err[:500]
    assert len(got) == 4 and {t for t, _, _ in got} == set(channels)
    assert live.front.refused["oversized messages"] == 1
    assert live.front.refused["unknown channel ids"] == 300
    assert "live view refused" in err and "300 unknown channel ids" in err


async def descriptors_of_viewers(port: int, n: int) -> tuple[int, int]:
    """Connect ``n`` viewers; (how many got in, descriptors this process gained less the
    viewers' own sockets)."""
    import os

    from websockets.asyncio.client import connect

    def open_fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    before, viewers = open_fds(), []
    try:
        for _ in range(n):
            try:
                viewers.append(await connect(f"ws://127.0.0.1:{port}",
                                             subprotocols=["foxglove.websocket.v1"]))
            except (OSError, websockets.exceptions.WebSocketException):
                pass  # turned away
        for ws in viewers:  # each relay is up once the SDK's serverInfo came through
            assert json.loads(await asyncio.wait_for(ws.recv(), 5))["op"] == "serverInfo"
        return len(viewers), open_fds() - before - len(viewers)
    finally:
        for ws in viewers:
            await ws.close()


@pytest.mark.timeout(60)
def test_viewer_connections_are_bounded_and_a_later_viewer_gets_in():
    """More connections than MAX_VIEWERS: the extra ones are closed on accept, whether or
    not they ever handshake; a connection that never handshakes gives its place up, and
    then a new viewer is served."""
    import socket

    from garbi_hil.view.live_view import HANDSHAKE_S, MAX_VIEWERS

    live = LiveView(port=0)
    crowd: list[socket.socket] = []
    try:
        records(live, 1_000)
        for _ in range(3 * MAX_VIEWERS):  # raw TCP, never a handshake
            crowd.append(socket.create_connection(("127.0.0.1", live.port), timeout=5))
        from agent_harness import wait_for
        assert wait_for(lambda: live.front.refused["connections over the limit"]
                        == 2 * MAX_VIEWERS, 5), live.front.refused
        assert live.front.viewers == MAX_VIEWERS
        for s in crowd[MAX_VIEWERS:]:  # the server closed the extra ones: EOF (or a reset)
            s.settimeout(5)
            with contextlib.suppress(ConnectionResetError):
                assert s.recv(1) == b""
        # the first ones never handshake: they give their places up after HANDSHAKE_S
        assert wait_for(lambda: live.front.viewers == 0, HANDSHAKE_S + 5)
        channels, got = asyncio.run(watch(live.port, 4, then=lambda: records(live, 2_000)))
        assert len(got) == 4
        # full viewers: each holds three of the process's descriptors, never more viewers
        assert wait_for(lambda: live.front.viewers == 0, 5)
        admitted, descriptors = asyncio.run(descriptors_of_viewers(live.port, MAX_VIEWERS + 4))
        assert admitted == MAX_VIEWERS and descriptors <= 3 * MAX_VIEWERS, descriptors
    finally:
        for s in crowd:
            s.close()
        live.close()


@needs_prlimit
@pytest.mark.timeout(180)
def test_a_crowd_of_viewers_cannot_take_the_descriptors_the_dive_needs(tmp_path):
    """Issue 16 (5): about 1,000 viewer connections under ``ulimit -n 1024`` took the
    agent's descriptors; after an emulator restart the agent said "vehicle back" but got
    no camera frame until the viewers left. Here the agent runs under a hard limit of
    ``FD_LIMIT`` descriptors (soft and hard: raising the soft one cannot help), more
    viewers than that connect and stay, the emulator restarts, and the dive carries on:
    camera frames and commands while the crowd is still there."""
    import signal

    from agent_harness import Link, Processes, wait_for
    from websockets.asyncio.client import connect

    from garbi_hil.review.reader import read_dive_log
    from garbi_hil.rig.loopback import free_port
    fd_limit, crowd_size = 256, 300
    port = free_port()
    link = Link()
    out, log_path = tmp_path / "agent.log", tmp_path / "dive.mcap"

    async def crowd(release: asyncio.Event):
        async def one():
            async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                               open_timeout=20, ping_interval=None):
                await release.wait()
        return await asyncio.gather(*(one() for _ in range(crowd_size)),
                                    return_exceptions=True)

    with Processes() as procs:
        emulator = procs.emulator(link, "--lockstep", "--seed", "7", log=tmp_path / "emu1.log")
        agent = procs.start(["-m", "garbi_hil.agent.cli", *link.agent_args(), "--seed", "7",
                             "--foxglove", f"127.0.0.1:{port}", "--log", str(log_path)],
                            out, name="agent", prefix=["prlimit", f"--nofile={fd_limit}", "--"])
        assert wait_for(lambda: "logging to" in out.read_text(), 40), agent.tail()

        async def scenario():
            release = asyncio.Event()
            viewers = asyncio.create_task(crowd(release))
            await asyncio.sleep(3.0)  # the crowd connects (or is turned away)
            emulator.send_signal(signal.SIGKILL)
            emulator.wait(timeout=10)
            assert await asyncio.to_thread(wait_for, lambda: "vehicle lost" in out.read_text(),
                                           20), agent.tail()
            procs.emulator(link, "--lockstep", "--seed", "8", log=tmp_path / "emu2.log")
            assert await asyncio.to_thread(wait_for, lambda: "vehicle back" in out.read_text(),
                                           40), agent.tail()
            await asyncio.sleep(6.0)  # the dive goes on, the crowd still connected
            release.set()
            return await viewers

        results = asyncio.run(scenario())
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=30) is not None
    connected = sum(r is None for r in results)
    log = read_dive_log(log_path)
    back_at = next(e["wall_time_ns"] for e in log.data(topics.LINK)
                   if e["event"] == "reconnected")
    window = (back_at, back_at + 5_000_000_000)  # while the crowd was still connected
    frames = [m for m in log.on(topics.CAMERA_IMAGE) if window[0] < m.log_time_ns < window[1]]
    commands = [m for m in log.on(topics.mavlink_out("MANUAL_CONTROL"))
                if window[0] < m.log_time_ns < window[1]]
    assert len(frames) > 20 and len(commands) > 20, (connected, len(frames), len(commands))
    from garbi_hil.view.live_view import MAX_VIEWERS
    assert connected <= MAX_VIEWERS, "the viewers were not bounded"


@pytest.mark.timeout(60)
def test_the_emulators_view_serves_the_older_protocol_name_and_refuses_a_flood(tmp_path):
    """The emulator's ground truth behind the same front: a viewer offering only
    ``foxglove.websocket.v1`` gets ``/truth/state``; a subscribe of unknown ids prints
    nothing and is counted in --stats-json."""
    import re

    from _emulator_harness import EmulatorProcess
    from websockets.asyncio.client import connect

    async def view(port: int):
        url = f"ws://127.0.0.1:{port}"
        async with connect(url, subprotocols=["foxglove.websocket.v1"],
                           close_timeout=0.5) as ws:
            assert ws.subprotocol == "foxglove.websocket.v1"
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": 1_000_000 + i} for i in range(300)]}))
            channel = None
            while channel is None:
                m = json.loads(await asyncio.wait_for(ws.recv(), 15))
                if m["op"] == "advertise":
                    channel = next((c["id"] for c in m["channels"]
                                    if c["topic"] == topics.TRUTH_STATE), None)
            await asyncio.sleep(0.3)  # the SDK's advertise-then-subscribe race (see above)
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": channel}]}))
            while True:
                frame = await asyncio.wait_for(ws.recv(), 15)
                if isinstance(frame, bytes) and frame[0] == 0x01:
                    assert struct.unpack_from("<I", frame, 1)[0] == 7
                    return json.loads(frame[13:])

    emu = EmulatorProcess("--seed", "3", "--foxglove", "127.0.0.1:0",
                          "--stats-json", str(tmp_path / "stats.json"))
    try:
        url = re.search(r"ground truth on Foxglove ws://127\.0\.0\.1:(\d+)", emu.startup_line)
        assert url, emu.startup_line
        state = asyncio.run(view(int(url.group(1))))
        assert "robot" in state and "target" in state
    finally:
        assert emu.stop() == 0
    err = emu.stderr_text()
    assert "attempted to subscribe" not in err  # the SDK's line per unknown id
    assert "garbi-emulator: live view refused 300 unknown channel ids" in err
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["foxglove"]["viewers_refused"] == {"unknown channel ids": 300}


@pytest.mark.timeout(60)
def test_a_viewer_can_only_subscribe_and_unsubscribe():
    """Client publishing, parameters, binary frames and junk are dropped and counted (the
    servers advertise no capability); the viewer stays served."""
    from websockets.asyncio.client import connect

    live = LiveView(port=0)

    async def meddle():
        async with connect(f"ws://127.0.0.1:{live.port}",
                           subprotocols=["foxglove.websocket.v1"]) as ws:
            info = json.loads(await asyncio.wait_for(ws.recv(), 5))
            assert info["op"] == "serverInfo" and info["capabilities"] == []
            await ws.send(json.dumps({"op": "advertise", "channels": [
                {"id": 1, "topic": "/cmd", "encoding": "json", "schemaName": "x"}]}))
            await ws.send(b"\x01\x01\x00\x00\x00{}")  # a client message on that channel
            await ws.send(json.dumps({"op": "setParameters", "parameters": []}))
            await ws.send("not json {")
            await ws.send("[" * 10_000)  # too deep for the json module
        return await watch(live.port, 4, then=lambda: records(live, 2_000))

    try:
        records(live, 1_000)
        _, got = asyncio.run(meddle())
    finally:
        live.close()
    assert len(got) == 4
    assert live.front.refusals() == {"other messages": 5}


@needs_prlimit
def test_a_view_raises_the_soft_descriptor_limit_to_the_hard_one():
    """``ulimit -n`` is often 1024 of a far higher hard limit: a process serving a view
    takes all it may have, so a crowd of viewers is never what it runs short of."""
    import subprocess
    import sys

    from garbi_hil.rig.loopback import environment
    code = ("import resource; from garbi_hil.view.live_view import LiveView; v = LiveView(port=0); "
            "print(*resource.getrlimit(resource.RLIMIT_NOFILE)); v.close()")
    done = subprocess.run(["prlimit", "--nofile=256:512", "--", sys.executable, "-c", code],
                          env=environment(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["512", "512"]
