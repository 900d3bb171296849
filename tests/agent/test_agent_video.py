"""The agent flying the emulator in real time on its H.264 camera, as on a BlueOS vehicle:
``--camera blueos:video/<name>/stream`` (Zenoh, CDR) and ``--camera sdp:FILE`` (RTP). Real
processes on 127.0.0.1, the dive log read back with the mcap library and its video decoded
with PyAV; bad input (malformed samples, bytes that are not H.264, a resolution change, an
SDP that points nowhere, packet loss) is a counted drop or a one-line error."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from _emulator_harness import zenoh_session
from agent_harness import Link, Processes, free_port, run_agent
from video_dives import FOUR, NEAR, check_dive, read_back

from firmware_emulator.renderer import Renderer
from firmware_emulator.video import H264Encoder
from garbi_hil.contract import compressed_video as cv
from garbi_hil.contract import log_topics as topics
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.rig.impairment import Impairment
from garbi_hil.rig.netem import ProxyThread


def test_agent_flies_on_the_blueos_zenoh_video_and_drops_bad_samples(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    plan = tmp_path / "resets.json"
    plan.write_text(FOUR)
    stop = threading.Event()
    junk_sent = []

    def pester():
        # a peer on the vehicle network puts junk on the camera key all through the dive
        key = cv.stream_key("garbi")
        not_h264 = cv.CompressedVideo(time.time_ns(), "camera", b"\xff\xd8\xff\xe0" + bytes(64),
                                      "h264").to_cdr()
        not_cdr = b"\x00\x01\x00\x00\xff\xff\xff\x7f"
        with zenoh_session(f"tcp/127.0.0.1:{link.tcp}") as session:
            while not stop.wait(0.2):
                for payload in (not_cdr, not_h264):
                    session.put(key, payload)
                junk_sent.append(2)

    with Processes() as procs:
        procs.emulator(link, "--video-zenoh", "garbi", log=tmp_path / "emu.log")
        peer = threading.Thread(target=pester, daemon=True)
        peer.start()
        time.sleep(1.0)  # the peer's session meets the emulator's before the dive starts
        try:
            done = run_agent(link, "--camera", "blueos:video/garbi/stream", "--resets",
                             str(plan), "--log", str(log), "--connect-timeout", "15",
                             timeout=90)
        finally:
            stop.set()
            peer.join(10)
    back = check_dive(done, log, 4)
    assert "intrinsics: GARBI's camera model" in done.stdout
    assert "frame size 320x240 from the stream" in done.stdout
    assert "sender's capture time stamps" in done.stdout
    bad = back["summary"]["bad_input"]
    assert junk_sent and bad.get("video sample", 0) > 0 and bad.get("video frame", 0) > 0
    assert back["summary"]["camera"]["refused"] == bad["video frame"]


def test_agent_flies_on_rtp_described_by_the_emulators_sdp(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    plan = tmp_path / "resets.json"
    plan.write_text(NEAR)
    sdp = tmp_path / "camera.sdp"
    rtp = f"udp://127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    with Processes() as procs:
        procs.emulator(link, "--video-rtp", rtp, "--video-sdp", str(sdp),
                       log=tmp_path / "emu.log")
        assert wait_file(sdp, 20.0)
        done = run_agent(link, "--camera", f"sdp:{sdp}", "--resets", str(plan), "--log",
                         str(log), "--connect-timeout", "15", timeout=90)
    back = check_dive(done, log, 2)
    assert "each frame's arrival" in done.stdout
    assert back["summary"]["camera"]["lost"] == 0


def test_agent_reads_rtp_as_qgroundcontrol_assumes_it_without_an_sdp(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    port = free_port(socket.SOCK_DGRAM)
    with Processes() as procs:
        procs.emulator(link, "--video-rtp", f"udp://127.0.0.1:{port}",
                       log=tmp_path / "emu.log")
        done = run_agent(link, "--camera", f"rtp://127.0.0.1:{port}", "--duration", "5",
                         "--log", str(log), "--connect-timeout", "15", timeout=60)
    assert done.returncode == 0, done.stderr + done.stdout
    assert f"RTP/H.264 on rtp://127.0.0.1:{port} (payload type 96)" in done.stdout
    assert read_back(log)["summary"]["camera"]["decoded"] > 10


def wait_file(path: Path, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists():
            return True
        time.sleep(0.05)
    return False


def test_packet_loss_drops_frames_until_the_next_key_frame_and_the_dive_goes_on(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    target = free_port(socket.SOCK_DGRAM)
    emu_sdp = tmp_path / "emulator.sdp"
    with ProxyThread(udp=[(("127.0.0.1", 0), ("127.0.0.1", target))],
                     forward=Impairment(loss=0.04), seed=5) as proxy, Processes() as procs:
        procs.emulator(link, "--video-rtp", f"udp://127.0.0.1:{proxy.udp_ports[0]}",
                       "--video-sdp", str(emu_sdp), log=tmp_path / "emu.log")
        assert wait_file(emu_sdp, 20.0)
        # the agent listens where the relay delivers
        agent_sdp = tmp_path / "agent.sdp"
        agent_sdp.write_text(emu_sdp.read_text().replace(f"m=video {proxy.udp_ports[0]} ",
                                                         f"m=video {target} "))
        done = run_agent(link, "--camera", f"sdp:{agent_sdp}", "--duration", "14", "--log",
                         str(log), "--connect-timeout", "15", timeout=90)
    assert done.returncode == 0, done.stderr + done.stdout
    back = read_back(log)
    cam = back["summary"]["camera"]
    assert cam["lost"] + cam["damaged"] + cam["waiting_for_key"] > 0, cam
    assert cam["resyncs"] >= 1 and cam["decoded"] > 20, cam
    assert back["summary"]["frames_dropped"] >= cam["lost"] + cam["damaged"]
    assert any(e["event"] == "video_resync" for e in back["link"])
    assert back["summary"]["steps"] > 50


def test_a_resolution_change_mid_dive_is_refused_and_the_vehicle_held_neutral(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    stop = threading.Event()
    up = threading.Event()
    switched = []

    def camera():
        # a camera of our own on BlueOS's key: 320x240, reconfigured to 160x120 two seconds
        # after the agent has come up on it
        key = cv.stream_key("cam")
        streams = {}
        for w, h in ((320, 240), (160, 120)):
            renderer = Renderer(CameraParams(image_width_px=w, image_height_px=h),
                                TaskParams(), seed=1)
            streams[w] = (renderer, H264Encoder(w, h, 12.5))
        up_at = None
        with zenoh_session(f"tcp/127.0.0.1:{link.tcp}") as session:
            pub = session.declare_publisher(key, encoding=zenoh.Encoding(cv.ZENOH_ENCODING),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            i = 0
            while not stop.wait(0.08):
                if up.is_set() and up_at is None:
                    up_at = time.monotonic()
                small = up_at is not None and time.monotonic() - up_at > 2.0
                if small and not switched:
                    switched.append(time.time_ns())
                renderer, encoder = streams[160 if small else 320]
                image = renderer.render(VehicleState(heading_rad=0.01 * i), (3.0, 0.3))
                for packet in encoder.encode(image):
                    pub.put(cv.CompressedVideo(time.time_ns(), "camera", bytes(packet),
                                               "h264").to_cdr())
                i += 1
            pub.undeclare()

    def on_line(line: str) -> None:
        if " up on " in line:
            up.set()

    with Processes() as procs:
        procs.emulator(link, log=tmp_path / "emu.log")
        cam = threading.Thread(target=camera, daemon=True)
        cam.start()
        try:
            agent = procs.agent(link, "--camera", "blueos:video/cam/stream", "--no-reset",
                                "--duration", "8", "--log", str(log), "--connect-timeout",
                                "20", log=tmp_path / "agent.log", on_line=on_line)
            code = agent.wait(90)
        finally:
            stop.set()
            cam.join(10)
    assert code == 0, (tmp_path / "agent.log").read_text()
    back = read_back(log)
    assert switched
    assert back["summary"]["bad_input"].get("video frame", 0) > 10
    assert back["summary"]["camera"]["size"] == [320, 240]
    stale = [e for e in back["link"] if e["event"] == "camera_stale"]
    assert stale and stale[0]["wall_time_ns"] > switched[0]
    after = [c for c in back["commands"] if c["sent_ns"] > stale[0]["wall_time_ns"]]
    assert after and all(c["surge"] == 0.0 and c["yaw"] == 0.0 for c in after)


def test_an_sdp_that_points_nowhere_is_a_one_line_error(tmp_path):
    link = Link()
    nowhere = tmp_path / "nowhere.sdp"
    port = free_port(socket.SOCK_DGRAM)
    nowhere.write_text("v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=x\r\nc=IN IP4 127.0.0.1\r\n"
                       f"t=0 0\r\nm=video {port} RTP/AVP 96\r\na=rtpmap:96 H264/90000\r\n")
    with Processes() as procs:
        procs.emulator(link, log=tmp_path / "emu.log")
        done = run_agent(link, "--camera", f"sdp:{nowhere}", "--connect-timeout", "4",
                         "--log", str(tmp_path / "d.mcap"), timeout=60)
    assert done.returncode == 3, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"no usable camera frame from sdp:{nowhere}" in lines[0]


def test_bad_camera_options_are_one_line_usage_errors(tmp_path):
    link = Link()
    not_sdp = tmp_path / "x.sdp"
    not_sdp.write_text("hello\n")
    cases = [
        (["--camera", f"sdp:{tmp_path / 'missing.sdp'}"], "cannot read SDP file"),
        (["--camera", f"sdp:{not_sdp}"], "is not an SDP file"),
        (["--camera", "rtp://127.0.0.1"], "expected rtp://HOST:PORT"),
        (["--camera", "webcam"], "expected zenoh, blueos:"),
        (["--camera", "blueos:video/*/stream"], "without wildcards"),
        (["--camera", "blueos:video/a/stream", "--clock", "lockstep"], "runs in real time"),
        (["--camera-intrinsics", "fx=300"], "fy is missing"),
        (["--camera-intrinsics", str(not_sdp)], "is not JSON"),
    ]
    for args, message in cases:
        done = run_agent(link, *args, "--connect-timeout", "1", timeout=30)
        assert done.returncode == 2, (args, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, done.stderr)


def test_intrinsics_from_a_file_are_used_and_said(tmp_path):
    link = Link()
    intrinsics = tmp_path / "camera.json"
    f = 160.0 / np.tan(np.radians(57.0) / 2.0)  # GARBI's own, so the dive still works
    intrinsics.write_text(json.dumps({"fx": f, "fy": f, "cx": 160.0, "cy": 120.0,
                                      "width": 320, "height": 240}))
    log = tmp_path / "dive.mcap"
    with Processes() as procs:
        procs.emulator(link, "--video-zenoh", "garbi", log=tmp_path / "emu.log")
        done = run_agent(link, "--camera", "blueos:video/garbi/stream", "--camera-intrinsics",
                         str(intrinsics), "--duration", "4", "--log", str(log),
                         "--connect-timeout", "15", timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"intrinsics from {intrinsics}: fx {f:g}" in done.stdout
    assert read_back(log)["summary"]["camera"]["decoded"] > 10


def test_transfer_presets_fly_the_h264_camera_and_report_their_gap(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "transfer"
    done = subprocess.run([sys.executable, "-m", "garbi_hil.transfer.cli", "--targets", "2",
                           "--presets", "h264", "h264-loss", "--no-fig9", "--time-limit",
                           "240", "--out", str(out)], cwd=Path(__file__).resolve().parents[2],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode in (0, 1), done.stderr + done.stdout
    result = json.loads((out / "transfer.json").read_text())
    rows = {s["name"]: s for s in result["settings"]}
    for name in ("h264", "h264-loss"):
        assert rows[name]["status"] == "complete", rows[name]
        assert rows[name]["gap"] is not None
    assert "(c) h264-loss" in done.stdout
    logs = {name: out / f"hil-{name}" / "dive.mcap" for name in ("h264", "h264-loss")}
    assert read_back(logs["h264"])["schemas"][topics.CAMERA_VIDEO] == \
        "foxglove.CompressedVideo"
    assert read_back(logs["h264-loss"])["summary"]["camera"]["source"].startswith("sdp:")
