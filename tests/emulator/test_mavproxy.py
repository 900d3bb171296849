"""MAVProxy, a real ground station, against the emulator: as the GCS (commands typed on its
console, read back from its output), and as a router between the emulator and the agent
for a whole lockstep dive. Both run as subprocesses on 127.0.0.1 with free ports.

MAVProxy is a dev dependency (pyproject's ``dev`` extra); without it these tests skip."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _emulator_harness import REPO, EmulatorProcess, free_port, wait_msg
from pymavlink import mavutil

m = mavutil.mavlink


def mavproxy_script() -> str | None:
    if importlib.util.find_spec("MAVProxy") is None:
        return None
    beside = Path(sys.executable).with_name("mavproxy.py")
    return str(beside) if beside.exists() else shutil.which("mavproxy.py")


MAVPROXY = mavproxy_script()
pytestmark = pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is not installed: pip install -e '.[dev]' installs it")


class MavProxy:
    """``mavproxy.py`` with its console on a pipe: :meth:`say` types a command, and every
    output line is kept with its arrival time."""

    def __init__(self, home: Path, *args: str, console: bool = True):
        env = dict(os.environ, HOME=str(home), PYTHONUNBUFFERED="1")  # no ~/.mavinit.scr
        cmd = [sys.executable, MAVPROXY, "--no-state", *args]
        if not console:
            cmd.append("--non-interactive")
        self.proc = subprocess.Popen(
            cmd, cwd=home, env=env, text=True, bufsize=1,
            stdin=subprocess.PIPE if console else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        self.lines: list[tuple[float, str]] = []
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def say(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def wait_for(self, pattern: str, timeout: float, after: float = 0.0) -> float | None:
        """Arrival time of the first line after ``after`` matching ``pattern``, or None."""
        deadline = time.monotonic() + timeout
        regex = re.compile(pattern)
        while True:
            for t, line in list(self.lines):
                if t >= after and regex.search(line):
                    return t
            if time.monotonic() > deadline or self.proc.poll() is not None:
                return None
            time.sleep(0.02)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(2.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream:
                stream.close()


@pytest.mark.timeout(90)
def test_mavproxy_as_the_ground_station(tmp_path):
    """Connect over TCP as to ArduSub SITL; the parameters arrive at once (FTP is refused),
    so ``param set`` right after connecting works; modes, arming and ``rc`` work; no fence
    breach and no "arming checks disabled"."""
    tcp_port = free_port()
    watch_port = free_port(socket.SOCK_DGRAM)
    watcher = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch_port}", source_system=254)
    emu = EmulatorProcess(mavlink=[f"tcpin:127.0.0.1:{tcp_port}",
                                   f"udpout:127.0.0.1:{watch_port}"])
    mp = MavProxy(tmp_path, f"--master=tcp:127.0.0.1:{tcp_port}")
    try:
        online = mp.wait_for(r"Detected vehicle 1:1", 20.0)
        assert online is not None, mp.text()
        got = mp.wait_for(r"Received \d+ parameters", 6.0)
        assert got is not None and got - online < 5.0, mp.text()  # it was ~11 s
        mp.say("param set FS_GCS_TIMEOUT 7.5")
        shown = None
        for _ in range(10):  # MAVProxy shows its cache, updated by the vehicle's echo
            mp.say("param show FS_GCS_TIMEOUT")
            shown = mp.wait_for(r"FS_GCS_TIMEOUT\s+7\.5", 0.5)
            if shown is not None:
                break
        assert shown is not None, mp.text()
        mp.say("mode ALT_HOLD")
        assert mp.wait_for(r"DO_SET_MODE: ACCEPTED", 5.0) is not None, mp.text()
        assert mp.wait_for(r"Mode ALT_HOLD", 5.0) is not None, mp.text()
        mp.say("mode MANUAL")
        assert mp.wait_for(r"Mode MANUAL", 5.0, after=time.monotonic()) is not None
        t_arm = time.monotonic()
        mp.say("arm throttle")
        assert mp.wait_for(r"^ARMED|> ARMED| ARMED$", 5.0, after=t_arm) is not None, mp.text()
        mp.say("rc 5 1700")  # forward, as ArduSub maps it; MAVProxy resends it at 10 Hz
        servo = wait_msg(watcher, "SERVO_OUTPUT_RAW", 5.0,
                         cond=lambda s: (s.servo1_raw, s.servo2_raw) == (1700, 1700))
        assert servo is not None, mp.text()
        mp.say("rc 4 1300")  # and yaw to port
        servo = wait_msg(watcher, "SERVO_OUTPUT_RAW", 5.0,
                         cond=lambda s: (s.servo1_raw, s.servo2_raw) == (1500, 1900))
        assert servo is not None, mp.text()
        mp.say("rc clear")
        mp.say("disarm")
        assert mp.wait_for(r"DISARMED", 5.0) is not None, mp.text()
        # the read-back is the vehicle's, not MAVProxy's cache
        watcher.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
        assert wait_msg(watcher, "PARAM_VALUE", 3.0,
                        cond=lambda p: p.param_id == "FS_GCS_TIMEOUT").param_value == 7.5
        output = mp.text()
        for bad in ("Unable to find parameter", "UNSUPPORTED", "fence breach",
                    "Arming checks disabled", "FTP: request timed out"):
            assert bad not in output, f"{bad!r} in MAVProxy's output:\n{output}"
        assert emu.alive()
    finally:
        mp.stop()
        watcher.close()
        assert emu.stop() == 0


@pytest.mark.timeout(150)
def test_a_lockstep_dive_through_mavproxy_as_a_router(tmp_path):
    """emulator --mavlink udpout:A -> MAVProxy --master udpin:A --out udpout:B -> agent
    --link udp:B; Zenoh directly between them. The agent's seeded dive completes."""
    master, out = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    emu = EmulatorProcess("--lockstep", "--seed", "11", mavlink=[f"udpout:127.0.0.1:{master}"])
    mp = MavProxy(tmp_path, f"--master=udpin:127.0.0.1:{master}",
                  f"--out=udpout:127.0.0.1:{out}", console=False)
    try:
        assert mp.wait_for(r"Detected vehicle 1:1", 20.0) is not None, mp.text()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        log = tmp_path / "dive.mcap"
        done = subprocess.run(
            [sys.executable, "-m", "garbi_hil.agent.cli", "--link", f"udp:127.0.0.1:{out}",
             "--zenoh", emu.zenoh_endpoint, "--episodes", "3", "--seed", "11",
             "--log", str(log)],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr + done.stdout + mp.text()
        summary = re.search(r"(\d+) episodes, (\d+) successes", done.stdout)
        assert summary is not None, done.stdout
        assert int(summary.group(1)) == 3 and int(summary.group(2)) >= 2, done.stdout
        assert log.exists() and log.stat().st_size > 0
        assert mp.wait_for(r"COMPONENT_ARM_DISARM: ACCEPTED", 1.0) is not None
        assert emu.alive()
    finally:
        mp.stop()
        assert emu.stop() == 0


@pytest.mark.timeout(90)
def test_mavproxy_over_the_ardusub_stream(tmp_path):
    """MAVProxy asks for the streams (REQUEST_DATA_STREAM, as it does at start-up) and
    gets ArduSub's set; its ``status`` shows what QGroundControl's ArduSub view reads
    (depth, heading, battery); an arm typed at the console is not cut by the pilot-input
    failsafe for ArduSub's 3 s."""
    tcp_port = free_port()
    emu = EmulatorProcess(mavlink=[f"tcpin:127.0.0.1:{tcp_port}"])
    mp = MavProxy(tmp_path, f"--master=tcp:127.0.0.1:{tcp_port}")
    try:
        assert mp.wait_for(r"Detected vehicle 1:1", 20.0) is not None, mp.text()
        assert mp.wait_for(r"Received \d+ parameters", 10.0) is not None, mp.text()
        mp.say("param set SIM_DEPTH_M 4")
        wanted = ("VFR_HUD", "SCALED_PRESSURE2", "BATTERY_STATUS", "GLOBAL_POSITION_INT",
                  "GPS_RAW_INT", "AHRS2", "EKF_STATUS_REPORT", "NAMED_VALUE_FLOAT",
                  "RC_CHANNELS", "SERVO_OUTPUT_RAW", "VIBRATION", "SYSTEM_TIME")
        seen = None
        for _ in range(20):
            said = time.monotonic()
            mp.say("status")
            if mp.wait_for(r"VFR_HUD.*alt : -4\.0", 1.0, after=said) is not None:
                seen = [line for t, line in mp.lines if t >= said]
                if all(any(w in line for line in seen) for w in wanted):
                    break
        assert seen is not None, mp.text()
        missing = [w for w in wanted if not any(w in line for line in seen)]
        assert not missing, f"{missing} not in MAVProxy's status:\n" + "\n".join(seen)
        depth = next(line for line in seen if "SCALED_PRESSURE2" in line)
        press = float(re.search(r"press_abs : ([\d.]+)", depth).group(1))
        assert press == pytest.approx(1013.25 + 997 * 9.80665 * 4 / 100, abs=0.01)
        t_arm = time.monotonic()
        mp.say("arm throttle")
        assert mp.wait_for(r"^ARMED|> ARMED| ARMED$", 5.0, after=t_arm) is not None, mp.text()
        assert mp.wait_for(r"Lost manual control", 2.0, after=t_arm) is None, mp.text()
        mp.say("disarm")
        assert mp.wait_for(r"DISARMED", 5.0, after=t_arm) is not None, mp.text()
        assert emu.alive()
    finally:
        mp.stop()
        assert emu.stop() == 0
