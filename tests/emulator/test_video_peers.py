"""The emulator's H.264 camera against peers this project did not write: FFmpeg (through
PyAV) opening the emulator's SDP, and rosbags' CDR decoder reading the Zenoh samples, whose
data PyAV then decodes. Real sockets and a real Zenoh session on 127.0.0.1."""

from __future__ import annotations

import socket
import threading
import time

import av
import numpy as np
import pytest
import zenoh
from _emulator_harness import InProcessEmulator, free_port, zenoh_session
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from firmware_emulator.video import VideoConfig
from garbi_hil.contract import compressed_video as cv

PERIOD_PTS = 90_000 / 12.5


def wait_bound(port: int, timeout: float) -> bool:
    """True once something has bound UDP ``port`` on 127.0.0.1 (our own bind fails)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return True
        time.sleep(0.05)
    return False


class SdpReader(threading.Thread):
    """FFmpeg reading and decoding the stream an SDP file describes, until told to stop
    (or a read times out)."""

    def __init__(self, path: str):
        super().__init__(daemon=True)
        self.path = path
        self.frames: list[tuple[int | None, int, int, bool]] = []
        self.error: str | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        try:
            container = av.open(self.path, format="sdp",
                                options={"protocol_whitelist": "file,udp,rtp"},
                                timeout=(15.0, 2.0))
        except av.error.FFmpegError as exc:
            self.error = str(exc)
            return
        try:
            for packet in container.demux(container.streams.video[0]):
                for frame in packet.decode():
                    self.frames.append((frame.pts, frame.width, frame.height,
                                        frame.key_frame))
                if self.stop.is_set():
                    break
        except av.error.FFmpegError as exc:  # the read time-out after the sender stops
            self.error = str(exc)
        finally:
            container.close()


def test_ffmpeg_opens_the_emulators_sdp_and_decodes_the_frames_sent(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    sdp = tmp_path / "camera.sdp"
    video = VideoConfig(rtp_url=f"udp://127.0.0.1:{port}", sdp_path=str(sdp))
    with InProcessEmulator(video=video) as emu:
        text = sdp.read_text()
        assert f"m=video {port} RTP/AVP 96" in text and "H264/90000" in text
        reader = SdpReader(str(sdp))
        reader.start()
        try:
            assert wait_bound(port, 15.0), "FFmpeg never bound the SDP's port"
            emu.run(6.0)
            sent = emu.emu.video.rtp_sent
            end = time.monotonic() + 10.0
            while len(reader.frames) < sent and time.monotonic() < end and reader.is_alive():
                time.sleep(0.1)
        finally:
            reader.stop.set()
            reader.join(10.0)
    assert sent >= 50  # 12.5 Hz for 6 s, on a loaded machine
    decoded = reader.frames
    assert len(decoded) >= 0.95 * sent, (len(decoded), sent, reader.error)
    assert all((w, h) == (320, 240) for _, w, h, _ in decoded)
    assert decoded[0][3], "the first frame sent is a key frame"
    # each frame's RTP time is its index on the 90 kHz clock: no frame skipped
    pts = [p for p, *_ in decoded if p is not None]
    steps = {round((b - a) / PERIOD_PTS) for a, b in zip(pts, pts[1:], strict=False)}
    assert steps <= {1, 2}, steps


def test_rosbags_decodes_the_zenoh_samples_and_ffmpeg_their_data():
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    typestore.register(get_types_from_msg(cv.ROS2_MSG, cv.ROS2_TYPE))
    with InProcessEmulator(video=VideoConfig(zenoh_name="garbi")) as emu:
        samples = []
        with zenoh_session(emu.zenoh_endpoint) as session:
            sub = session.declare_subscriber("video/*/stream", samples.append)
            emu.run(1.0)  # the sessions meet; the frames so far may be missed
            samples.clear()
            first_sent = emu.emu.video.zenoh_sent
            emu.run(3.0)
            sent = emu.emu.video.zenoh_sent - first_sent
            end = time.monotonic() + 5.0
            while len(samples) < sent and time.monotonic() < end:
                time.sleep(0.05)
            sub.undeclare()
    assert sent >= 25 and len(samples) >= sent
    decoder = av.CodecContext.create("h264", "r")
    decoded = waited = 0
    stamps = []
    for s in samples:
        assert str(s.key_expr) == "video/garbi/stream"
        assert str(s.encoding) == "application/cdr;foxglove.CompressedVideo"
        assert s.priority == zenoh.Priority.REAL_TIME
        msg = typestore.deserialize_cdr(s.payload.to_bytes(), cv.ROS2_TYPE)
        assert msg.format == "h264" and msg.frame_id == "camera"
        stamps.append(msg.timestamp.sec * 10**9 + msg.timestamp.nanosec)
        try:
            frames = decoder.decode(av.Packet(bytes(msg.data)))
        except av.error.InvalidDataError:  # joined mid-stream: until the next key frame
            assert decoded == 0
            waited += 1
            continue
        for frame in frames:
            assert (frame.width, frame.height) == (320, 240)
            decoded += 1
    assert waited < 12 and decoded == len(samples) - waited
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time_ns()) < 60e9


@pytest.mark.parametrize("args, message", [
    (dict(rtp_url="tcp://127.0.0.1:5600"), "udp://HOST:PORT"),
    (dict(rtp_url="udp://127.0.0.1:70000"), "port out of range"),
    (dict(sdp_path="x.sdp"), "needs --video-rtp"),
    (dict(zenoh_name="a/b"), "single Zenoh key chunk"),
])
def test_bad_video_options_are_one_line_errors(args, message):
    with pytest.raises(ValueError, match=message):
        VideoConfig(**args)


@pytest.mark.parametrize("args, message", [
    (["--video-rtp", "udp://127.0.0.1"], "udp://HOST:PORT"),
    (["--video-sdp", "x.sdp"], "--video-sdp needs --video-rtp"),
    (["--video-rtp", "--video-sdp", "/no/such/dir/camera.sdp"], "cannot write SDP"),
    (["--video-zenoh", "a/b"], "single Zenoh key chunk"),
])
def test_the_emulator_refuses_bad_video_flags_in_one_line(args, message):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "firmware_emulator", "--mavlink",
                           f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", "--zenoh-listen",
                           f"tcp/127.0.0.1:{free_port()}", *args],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], done.stderr


def test_a_sender_whose_clock_is_not_wall_time_gets_ages_from_arrival():
    """A camera whose CompressedVideo time stamps count from 0 (not every sender stamps wall
    time): the agent's source measures frame ages from arrival instead, and says so."""
    import json

    from firmware_emulator.video import H264Encoder
    from garbi_hil.agent.camera_source import ZenohVideoSource
    from garbi_hil.agent.link import Wakeup

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listen = zenoh.Config()
    listen.insert_json5("listen/endpoints", json.dumps([endpoint]))
    listen.insert_json5("scouting/multicast/enabled", "false")
    wake = Wakeup()
    with zenoh.open(listen) as agent_side, zenoh_session(endpoint) as camera_side:
        source = ZenohVideoSource(agent_side, "video/cam/stream", wake, None)
        pub = camera_side.declare_publisher("video/cam/stream",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        encoder = H264Encoder(64, 48, 12.5)
        units = []
        end = time.monotonic() + 10.0
        i = 0
        while len(units) < 5 and time.monotonic() < end:
            for packet in encoder.encode(np.full((48, 64, 3), 40 + i % 100, np.uint8)):
                pub.put(cv.CompressedVideo(i * 80_000_000, "camera", bytes(packet),
                                           "h264").to_cdr())
            i += 1
            time.sleep(0.05)
            got, errors = source.take()
            assert not errors
            units += got
        source.close()
        pub.undeclare()
    wake.close()
    assert len(units) >= 5 and source.stamps_from_sender is False
    assert "not wall-clock time" in source.age_origin
    for unit in units:
        assert unit.age_from_ns == unit.arrival_ns and unit.stamp_ns < 10**10
    assert [u.stream_time_s for u in units] == sorted(u.stream_time_s for u in units)
