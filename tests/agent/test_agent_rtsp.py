"""The agent on an RTSP camera, as BlueOS's mavlink-camera-manager serves one
(``--camera rtsp://HOST:PORT/NAME``): a real-time dive on the emulator's ``--rtsp`` server,
an RTSP address that refuses, and a camera server that dies mid-dive. Real processes on
127.0.0.1; the dive log read back with the mcap library and its video decoded by PyAV."""

from __future__ import annotations

import signal
import threading
import time

from agent_harness import Link, Processes, free_port, run_agent
from video_dives import NEAR, check_dive, read_back


def test_agent_flies_on_the_emulators_rtsp_camera(tmp_path):
    link = Link()
    log = tmp_path / "dive.mcap"
    plan = tmp_path / "resets.json"
    plan.write_text(NEAR)
    url = f"rtsp://127.0.0.1:{free_port()}/video_stream_0"
    with Processes() as procs:
        procs.emulator(link, "--rtsp", url, log=tmp_path / "emu.log")
        done = run_agent(link, "--camera", url, "--resets", str(plan), "--log", str(log),
                         "--connect-timeout", "20", timeout=90)
    back = check_dive(done, log, 2)
    assert f"RTSP {url}" in done.stdout
    assert back["summary"]["camera"]["source"] == url
    assert back["summary"]["camera"]["lost"] == 0


def test_an_rtsp_address_that_refuses_is_a_one_line_error(tmp_path):
    link = Link()
    url = f"rtsp://127.0.0.1:{free_port()}/video_stream_0"  # nothing listens there
    with Processes() as procs:
        procs.emulator(link, log=tmp_path / "emu.log")
        done = run_agent(link, "--camera", url, "--connect-timeout", "4", "--log",
                         str(tmp_path / "d.mcap"), timeout=60)
    assert done.returncode == 3, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"no usable camera frame from {url}" in lines[0], lines


def test_a_camera_server_that_dies_mid_dive_leaves_the_vehicle_neutral_and_the_log_whole(
        tmp_path):
    link, camera_link = Link(), Link()
    log = tmp_path / "dive.mcap"
    url = f"rtsp://127.0.0.1:{free_port()}/cam"
    up = threading.Event()
    camera_up = threading.Event()

    def on_agent_line(line: str) -> None:
        if " up on " in line:
            up.set()

    def on_camera_line(line: str) -> None:
        if "RTSP at" in line:
            camera_up.set()

    with Processes() as procs:
        procs.emulator(link, log=tmp_path / "emu.log")
        # the camera is a second emulator's RTSP server, killed without a word mid-dive
        camera = procs.emulator(camera_link, "--rtsp", url, log=tmp_path / "camera.log",
                                on_line=on_camera_line)
        assert camera_up.wait(30), (tmp_path / "camera.log").read_text()
        agent = procs.agent(link, "--camera", url, "--duration", "12", "--log", str(log),
                            "--connect-timeout", "20", log=tmp_path / "agent.log",
                            on_line=on_agent_line)
        assert up.wait(40), (tmp_path / "agent.log").read_text()
        time.sleep(3.0)
        killed_ns = time.time_ns()
        camera.send_signal(signal.SIGKILL)
        code = agent.wait(60)
    assert code == 0, (tmp_path / "agent.log").read_text()
    back = read_back(log)
    cam = back["summary"]["camera"]
    assert cam["decoded"] > 10 and cam["last_failure"], cam
    stale = [e for e in back["link"] if e["event"] == "camera_stale"]
    assert stale and stale[0]["wall_time_ns"] > killed_ns
    after = [c for c in back["commands"] if c["sent_ns"] > stale[0]["wall_time_ns"]]
    assert after and all(c["surge"] == 0.0 and c["yaw"] == 0.0 for c in after)
    assert back["summary"]["steps"] > 50
