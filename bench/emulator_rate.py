"""How fast and how steady the vehicle emulator is.

(a) lockstep control steps per second with a minimal client: pymavlink sends MANUAL_CONTROL
    and a Zenoh subscriber waits for that step's ``sim/step`` marker while it also receives
    every camera frame; rendering, JPEG and publishing are all inside the loop;
(b) the real-time 10 Hz loop's jitter: lateness of each physics tick against its absolute
    deadline (from the emulator's --stats-json), and the spread of ``sim/state`` arrivals
    at a subscriber around the ideal 10 Hz grid;
(c) the camera rate measured at a subscriber, against 12.5 Hz.

    .venv/bin/python -m bench.emulator_rate [--steps 3000] [--seconds 30]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ["MAVLINK20"] = "1"

import zenoh
from pymavlink import mavutil

from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.provenance import write_result

REPO = Path(__file__).resolve().parents[1]
KEYS = VehicleKeys()


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(*args: str, repo: Path = REPO):
    """The emulator of the checkout ``repo`` (``-m`` runs the code in its working dir)."""
    mport, zport = free_port(socket.SOCK_DGRAM), free_port()
    cmd = [sys.executable, "-m", "firmware_emulator", "--mavlink", f"udpin:127.0.0.1:{mport}",
           "--zenoh-listen", f"tcp/127.0.0.1:{zport}", *args]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 20)
    if not ready or not proc.stdout.readline():
        proc.kill()
        raise SystemExit("emulator did not start")
    return proc, mport, f"tcp/127.0.0.1:{zport}"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` [s] (Linux /proc): unlike a wall-clock
    rate, it hardly moves with the load other processes put on the machine."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stop(proc) -> None:
    proc.send_signal(signal.SIGTERM)
    proc.wait(10)


def session(endpoint: str):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def gcs(port: int):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2):
            return conn
    raise SystemExit("no heartbeat from the emulator")


def bench_lockstep(steps: int, repo: Path = REPO, ask=None) -> dict:
    """``ask(conn)``, if given, asks for streams after arming (as a GCS or the agent)."""
    proc, mport, endpoint = start("--lockstep", "--seed", "1", repo=repo)
    try:
        with session(endpoint) as s:
            frames = s.declare_subscriber(KEYS.image, zenoh.handlers.RingChannel(64))
            markers = s.declare_subscriber(KEYS.step, zenoh.handlers.FifoChannel(64))
            conn = gcs(mport)
            conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
            if ask is not None:
                ask(conn)
            time.sleep(0.5)
            while markers.try_recv() is not None:
                pass

            def run(n: int, first: int | None) -> tuple[float, int]:
                t0 = time.perf_counter()
                n_frames = 0
                expected = first
                for k in range(n):
                    conn.mav.manual_control_send(1, 500, 0, 500, 300 if k % 20 < 10 else -300, 0)
                    while True:
                        marker = json.loads(markers.recv().payload.to_bytes())
                        if expected is None or marker["step"] >= expected:
                            break
                    expected = marker["step"] + 1
                    while frames.try_recv() is not None:
                        n_frames += 1
                    if k % 100 == 0:
                        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                        while conn.recv_match(blocking=False) is not None:
                            pass
                return time.perf_counter() - t0, n_frames

            run(200, None)  # warm-up
            cpu0, own0 = cpu_seconds(proc.pid), time.process_time()
            elapsed, n_frames = run(steps, None)
            cpu = cpu_seconds(proc.pid) - cpu0
            own = time.process_time() - own0
            for sub in (frames, markers):
                sub.undeclare()
            conn.close()
        return {"steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed,
                "realtime_factor": steps * 0.1 / elapsed, "frames_seen": n_frames,
                "emulator_cpu_us_per_step": cpu / steps * 1e6,
                "client_cpu_us_per_step": own / steps * 1e6}
    finally:
        stop(proc)


def bench_realtime(seconds: float) -> dict:
    stats_path = Path(tempfile.mkdtemp()) / "stats.json"
    proc, mport, endpoint = start("--seed", "1", "--stats-json", str(stats_path))
    try:
        with session(endpoint) as s:
            frames = s.declare_subscriber(KEYS.image, zenoh.handlers.FifoChannel(4096))
            states = s.declare_subscriber(KEYS.state, zenoh.handlers.FifoChannel(4096))
            conn = gcs(mport)
            conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            time.sleep(1.0)
            while frames.try_recv() is not None or states.try_recv() is not None:
                pass
            frame_arrivals, frame_stamps, state_arrivals = [], [], []
            end = time.monotonic() + seconds
            next_cmd = next_hb = 0.0
            while (now := time.monotonic()) < end:
                if now >= next_cmd:  # an agent-like client: 10 Hz commands, 1 Hz heartbeat
                    conn.mav.manual_control_send(1, 500, 0, 500, 300, 0)
                    next_cmd = now + 0.1
                if now >= next_hb:
                    conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                    next_hb = now + 1.0
                while conn.recv_match(blocking=False) is not None:
                    pass
                while (f := frames.try_recv()) is not None:
                    frame_arrivals.append(time.monotonic())
                    frame_stamps.append(json.loads(f.attachment.to_bytes())["wall_time_ns"])
                while states.try_recv() is not None:
                    state_arrivals.append(time.monotonic())
                time.sleep(0.001)
            conn.close()
            for sub in (frames, states):
                sub.undeclare()
    finally:
        stop(proc)
    stats = json.loads(stats_path.read_text())

    def grid_residual_ms(times: list[float], period: float) -> np.ndarray:
        t = np.asarray(times)
        k = np.round((t - t[0]) / period)
        slope, intercept = np.polyfit(k, t, 1)
        return (t - (intercept + slope * k)) * 1e3

    def pct(x, q):
        return float(np.percentile(x, q))

    res = np.abs(grid_residual_ms(state_arrivals, 0.1))
    fa = np.asarray(frame_arrivals)
    stamp_s = np.asarray(frame_stamps) / 1e9
    arrivals_rate = (len(fa) - 1) / (fa[-1] - fa[0])
    stamped_rate = (len(stamp_s) - 1) / (stamp_s[-1] - stamp_s[0])
    period_fit = np.polyfit(np.arange(len(state_arrivals)), np.asarray(state_arrivals), 1)[0]
    return {
        "seconds": seconds,
        "tick_lateness_ms": stats["tick_lateness_ms"],
        "overruns": stats["overruns"],
        "state_arrival_abs_residual_ms": {"n": int(res.size), "p50": pct(res, 50),
                                          "p99": pct(res, 99), "max": float(res.max())},
        "state_period_fit_s": float(period_fit),
        "camera": {"frames": int(fa.size), "rate_at_subscriber_hz": arrivals_rate,
                   "rate_from_capture_stamps_hz": stamped_rate,
                   "error_pct": 100.0 * (arrivals_rate - 12.5) / 12.5},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="lockstep steps to time")
    ap.add_argument("--seconds", type=float, default=30.0, help="real-time run length")
    ap.add_argument("--json", type=Path, default=None,
                    help="also write the results and headline figures here")
    args = ap.parse_args()
    lock = bench_lockstep(args.steps)
    print(f"(a) lockstep: {lock['steps_per_s']:.0f} control steps/s "
          f"({lock['realtime_factor']:.0f}x real time; {lock['steps']} steps in "
          f"{lock['seconds']:.2f} s; {lock['frames_seen']} frames received)  target >= 500/s")
    rt = bench_realtime(args.seconds)
    tl = rt["tick_lateness_ms"]
    sr = rt["state_arrival_abs_residual_ms"]
    print(f"(b) real time: tick lateness vs absolute deadline p50 {tl['p50']:.3f} ms, "
          f"p99 {tl['p99']:.3f} ms, max {tl['max']:.3f} ms over {tl['n']} ticks "
          f"(overruns {rt['overruns']}); {KEYS.state} arrival |residual| from a 10 Hz grid "
          f"p50 {sr['p50']:.3f} ms, p99 {sr['p99']:.3f} ms; fitted period "
          f"{rt['state_period_fit_s'] * 1e3:.4f} ms  target p99 < 5 ms")
    cam = rt["camera"]
    print(f"(c) camera: {cam['rate_at_subscriber_hz']:.4f} Hz at the subscriber "
          f"({cam['error_pct']:+.3f} % vs 12.5 Hz; {cam['frames']} frames), "
          f"{cam['rate_from_capture_stamps_hz']:.4f} Hz from capture stamps  target within 1 %")
    print(json.dumps({"lockstep": lock, "realtime": rt}, indent=1))
    if args.json:
        figures = [
            {"figure": "emulator lockstep rate", "value": f"{lock['steps_per_s']:.0f} steps/s "
             f"({lock['realtime_factor']:.0f}x real time)", "target": ">= 500 steps/s"},
            {"figure": "emulator real-time tick lateness p50 / p99 / max",
             "value": f"{tl['p50']:.2f} / {tl['p99']:.2f} / {tl['max']:.2f} ms "
             f"({tl['n']} ticks)", "target": "p99 < 5 ms"},
            {"figure": "camera rate at the subscriber", "value":
             f"{cam['rate_at_subscriber_hz']:.4f} Hz ({cam['error_pct']:+.3f} %)",
             "target": "within 1 % of 12.5 Hz"}]
        write_result(args.json, "emulator_rate", sys.argv[1:],
                     {"lockstep": lock, "realtime": rt}, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
