"""``garbi-log summary`` on a one-hour dive log (target: <= 10 s).

The log is synthesised with the real writer (``garbi_hil.agent.dive_log.DiveLogWriter``, the
agent's chunk size and its 0.5 s chunk flush on the dive clock) and the agent's topics,
schemas and payload shapes at their real rates for a real-time learn-mode dive against the
emulator. The agent's records are made by the contract's builders and the MAVLink records by
the agent's converter (see ``synthesise``), so they cannot drift from what the agent writes:

* per control step (10 Hz, 36,000 steps): MANUAL_CONTROL out, /agent/command, features,
  action probabilities, action, latency, reward; /sim/state, /sim/pose, /sim/thrusters;
  ATTITUDE, LOCAL_POSITION_NED (+ /vehicle/pose and /tf), SERVO_OUTPUT_RAW, SYS_STATUS,
  SYSTEM_TIME in (the agent asks for all five at 10 Hz);
* per camera frame (12.5 Hz, 45,000 frames): /camera/image (real JPEGs from the emulator's
  renderer, 32 distinct frames cycled) and /perception/detection;
* 1 Hz: HEARTBEAT in and out, /camera/info (+ /camera/calibration); per episode: /sim/reset,
  /agent/episode start and end; learn mode: /agent/weights every 50 steps and at each
  episode end.

It is written to a temporary directory (``--keep DIR`` keeps and reuses it), then
``garbi-log summary`` is timed as a user runs it (a fresh interpreter, ``--repeats``
times: wall and CPU time) and in-process; ``--baseline`` also times ``read_dive_log``
(decode everything) and ``--all`` the other subcommands. Each timed run also gives its
peak RSS.

    .venv/bin/python -m bench.log_summary [--hours 1] [--repeats 3] [--baseline] [--all]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_emulator.renderer import Renderer
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.agent.records import message_to_json
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.log_protos import (
    WORLD_FRAME,
    camera_calibration,
    compressed_image,
    frame_transforms,
    pose_message,
)
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.link.pymavlink_adapter import mavlink2
from garbi_hil.policy_file import load_policy, shipped_policy_path
from garbi_hil.provenance import write_result

ROOT = Path(__file__).resolve().parent.parent
STEP_NS = 100_000_000
FRAME_NS = 80_000_000


def real_jpegs(n: int = 32) -> list[bytes]:
    """Frames exactly as the emulator renders and encodes them (320x240, quality 90, 4:4:4,
    sensor noise, the target in view): about 14 kB each, as in real dive logs. They are
    cycled in order; a chunk (0.5 s, about 6 frames) never holds the same frame twice, so
    zstd cannot shrink them, just as it cannot shrink real frames."""
    params = GarbiParams()
    renderer = Renderer(params.camera, params.task, seed=1)
    return [renderer.render_jpeg(VehicleState(heading_rad=0.3 * math.sin(i)),
                                 (1.5 + 0.1 * i, 0.2)) for i in range(n)]


class Mavlink:
    """MAVLink messages of one side of the link, packed by pymavlink so that they carry real
    headers, and turned into the JSON the agent logs by the agent's own converter."""

    def __init__(self, src: int, comp: int):
        self.mav = mavlink2.MAVLink(None, srcSystem=src, srcComponent=comp)

    def json(self, msg) -> dict:
        msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return message_to_json(msg)


def synthesise(path: Path, steps: int, seed: int = 0) -> dict:
    """A learn-mode dive of ``steps`` control steps: every agent record is made by the
    contract's builders (``garbi_hil.contract.log_topics``, ``log_protos``) and every MAVLink
    record by ``garbi_hil.agent.records.message_to_json`` from a packed message, as the agent
    makes them; only the emulator's JSON (sim/state, sim/thrusters, camera/info) and the
    numbers in the records are made up here."""
    rng = np.random.default_rng(seed)
    jpegs = real_jpegs()
    params = GarbiParams()
    policy = load_policy(shipped_policy_path())
    log = DiveLogWriter(path)
    config = dataclasses.asdict(AgentConfig(learn=True, clock="realtime", log=str(path)))
    theta = np.array(policy.theta, dtype=float)
    log.add_metadata(topics.AGENT_METADATA, {
        "config": config, "policy_path": "", "policy_sha256": "",
        "policy_metadata": policy.metadata, "params": params.to_dict(),
        "initial_theta": theta.tolist(), "code_version": "bench",
        "started_utc": "2026-01-01T00:00:00Z"})
    vehicle, gcs = Mavlink(1, 1), Mavlink(255, 190)
    cam = params.camera
    t0 = time.time_ns()
    frame_seq = 0
    next_frame_ns = t0
    episode, ep_step, ep_return, reset_count = 0, 0, 0.0, 0
    ep_len = 0
    lost_left = 0
    successes = 0
    returns = []
    x = y = psi = 0.0
    tx, ty = 2.0, 0.1
    fx = fy = 0.5

    def start_episode(t: int, step: int) -> None:
        nonlocal ep_step, ep_return, reset_count, ep_len, x, y, psi, tx, ty
        reset_count += 1
        ep_step, ep_return = 0, 0.0
        ep_len = 500 if rng.random() < 0.1 else int(rng.integers(20, 200))
        x = y = psi = 0.0
        tx, ty = float(rng.uniform(1.3, 2.5)), float(rng.uniform(-0.8, 0.8))
        log.write_json(topics.SIM_RESET, state(step, t), t)
        log.write_json(topics.EPISODE, topics.episode_record(
            "start", episode=episode, reset_seed=episode, reset=True, step=step,
            wall_time_ns=t, episode_return=0.0, steps=0, success=False, reason=""), t)

    def state(step: int, t: int) -> dict:
        return {"step": step, "sim_time_s": step * 0.1, "reset_count": reset_count,
                "episode_step": ep_step, "episode_time_s": ep_step * 0.1,
                "robot": {"x_m": x, "y_m": y, "heading_rad": psi,
                          "surge_mps": float(rng.normal(0.3, 0.1)),
                          "yaw_rate_rps": float(rng.normal(0, 0.1))},
                "target": {"x_m": tx, "y_m": ty}, "fx": fx, "fy": fy,
                "visible": lost_left == 0, "reward": -1.0,
                "distance_m": math.hypot(tx - x, ty - y), "bearing_rad": float(rng.normal()),
                "success": False, "armed": True, "status": "active", "wall_time_ns": t}

    start_episode(t0, 0)
    for step in range(steps):
        t = t0 + step * STEP_NS
        # the vehicle: ground truth, thrusters and telemetry of the period just simulated
        x += 0.03 * math.cos(psi)
        y += 0.03 * math.sin(psi)
        psi += float(rng.normal(0, 0.02))
        fx, fy = float(rng.uniform(0, 1)), float(rng.uniform(-1, 1))
        log.write_json(topics.SIM_STATE, state(step, t), t)
        log.write_proto(topics.SIM_POSE, pose_message(WORLD_FRAME, t, x, y, 0.0, 0.0, 0.0, psi),
                        t, step * STEP_NS)
        log.write_json(topics.SIM_THRUSTERS, {"sim_time_s": step * 0.1, "surge_cmd": 0.5,
                                              "yaw_cmd": 0.3, "port_n": float(rng.normal(60, 5)),
                                              "stbd_n": float(rng.normal(20, 5)),
                                              "armed": True}, t)
        boot = step * 100
        m = vehicle.mav
        log.write_json(topics.mavlink_in("ATTITUDE"), vehicle.json(m.attitude_encode(
            boot, 0.0, 0.0, psi, 0.0, 0.0, float(rng.normal()))), t)
        log.write_json(topics.mavlink_in("LOCAL_POSITION_NED"),
                       vehicle.json(m.local_position_ned_encode(
                           boot, x, y, 0.0, float(rng.normal()), float(rng.normal()), 0.0)), t)
        log.write_proto(topics.VEHICLE_POSE, pose_message(WORLD_FRAME, t, x, y, 0.0, 0.0, 0.0,
                                                          psi), t, boot * 1_000_000)
        log.write_proto(topics.TRANSFORMS, frame_transforms(t, x, y, psi, cam), t,
                        boot * 1_000_000)
        log.write_json(topics.mavlink_in("SERVO_OUTPUT_RAW"), vehicle.json(
            m.servo_output_raw_encode(boot * 1000, 0, *([1500] * 5), *([0] * 11))), t)
        log.write_json(topics.mavlink_in("SYS_STATUS"), vehicle.json(m.sys_status_encode(
            98305, 98305, 98305, 0, 16000, -1, -1, 0, 0, 0, 0, 0, 0)), t)
        log.write_json(topics.mavlink_in("SYSTEM_TIME"),
                       vehicle.json(m.system_time_encode(t // 1000, boot)), t)
        if step % 10 == 0:  # 1 Hz
            log.write_json(topics.mavlink_in("HEARTBEAT"),
                           vehicle.json(m.heartbeat_encode(12, 3, 193, 19, 4)), t)
            log.write_json(topics.mavlink_out("HEARTBEAT"),
                           gcs.json(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4)), t)
            f = cam.focal_length_px
            info = {"width": cam.image_width_px, "height": cam.image_height_px, "fx": f,
                    "fy": f, "cx": cam.image_width_px / 2.0, "cy": cam.image_height_px / 2.0,
                    "hfov_deg": cam.horizontal_fov_deg,
                    "vfov_deg": math.degrees(2.0 * math.atan(cam.image_height_px / 2.0 / f)),
                    "rate_hz": cam.frame_rate_hz, "format": "jpeg"}
            log.write_json(topics.CAMERA_INFO, info, t)
            log.write_proto(topics.CAMERA_CALIBRATION, camera_calibration(
                t, info["width"], info["height"], f, f, info["cx"], info["cy"]), t)
        # the camera: 12.5 Hz
        while next_frame_ns < t + STEP_NS:
            ft = next_frame_ns
            arrival = ft + 2_000_000
            log.write_proto(topics.CAMERA_IMAGE,
                            compressed_image(jpegs[frame_seq % len(jpegs)], ft), arrival,
                            ft - t0)
            visible = lost_left == 0
            log.write_json(topics.DETECTION, topics.detection_record(
                frame_seq, (ft - t0) / 1e9, reset_count, ft, arrival,
                float(rng.normal(800, 100)), True,
                {"found": visible, "visible": visible, "u_px": float(rng.uniform(0, 320)),
                 "v_px": float(rng.uniform(0, 240)), "radius_px": float(rng.uniform(5, 30)),
                 "area_px": float(rng.uniform(50, 2000)), "truncated": False,
                 "fx": fx, "fy": fy}), arrival, ft - t0)
            frame_seq += 1
            next_frame_ns += FRAME_NS
        # the agent: command, then its records, then the reward
        sent = t + 3_000_000
        action = int(rng.integers(4))
        command = gcs.mav.manual_control_encode(1, 500, 0, 500, 300, 0)
        log.write_json(topics.mavlink_out("MANUAL_CONTROL"), gcs.json(command), sent)
        log.write_json(topics.COMMAND, topics.command_record(
            step, episode, action, 0.5, 0.3, command, sent), sent)
        observation = (fx, fy, float(rng.normal()), float(rng.normal()))
        log.write_json(topics.FEATURES, topics.features_record(
            step, episode, observation, lost_left == 0, frame_seq - 1), sent)
        log.write_json(topics.ACTION_PROBABILITIES,
                       topics.probabilities_record(step, episode, rng.dirichlet(np.ones(4))),
                       sent)
        log.write_json(topics.ACTION, topics.action_record(
            step, episode, action, float(rng.random()), False), sent)
        log.write_json(topics.LATENCY, topics.latency_record(
            step, episode, frame_seq - 1, float(rng.uniform(3, 83)),
            float(rng.gamma(4.0, 0.5)), None, False), sent)
        if lost_left:
            lost_left -= 1
        elif rng.random() < 0.01:
            lost_left = int(rng.integers(3, 20))
        event = "lost" if lost_left else ("edge" if rng.random() < 0.02 else "step")
        reward = -20.0 if event == "edge" else -1.0
        ep_step += 1
        ep_return += reward
        success = ep_step >= ep_len and ep_len < 500
        timeout = ep_step >= 500
        settle = t + STEP_NS - 1_000_000
        log.write_json(topics.REWARD, topics.reward_record(
            step, episode, reward, event, ep_return, success, timeout), settle)
        theta = theta + rng.normal(0, 1e-4, theta.size)
        weights = topics.weights_record(step + 1, episode, theta, float(np.linalg.norm(theta)),
                                        1.0, 0)
        if (step + 1) % 50 == 0:
            log.write_json(topics.WEIGHTS, weights, settle)
        if success or timeout:
            successes += success
            returns.append(ep_return)
            log.write_json(topics.EPISODE, topics.episode_record(
                "end", episode=episode, reset_seed=episode, reset=True, step=step + 1,
                wall_time_ns=settle, episode_return=ep_return, steps=ep_step,
                success=success, reason="success" if success else "timeout"), settle)
            log.write_json(topics.WEIGHTS, weights, settle)
            episode += 1
            if step + 1 < steps:
                start_episode(settle + 500_000, step + 1)
        log.maybe_flush((step * STEP_NS) / 1e9)  # the agent's 0.5 s chunk timer, dive clock
    log.add_metadata(topics.SUMMARY_METADATA, {
        "episodes": len(returns), "successes": successes, "steps": steps,
        "frames": frame_seq, "frames_dropped": 0, "reconnects": 0,
        "mean_return": float(np.mean(returns)) if returns else 0.0, "stop_reason": "done"})
    log.finish()
    return {"steps": steps, "frames": frame_seq, "episodes": len(returns),
            "messages": log.message_count}


# Runs garbi-log as ``python -m garbi_hil.review.cli`` does, and writes the process's own
# peak RSS (VmHWM) at exit: ``ru_maxrss`` would not do, as Linux carries the parent's peak
# into a child through fork and exec, and this bench's process is the larger.
CLI_WITH_PEAK = """
import atexit, os, runpy, sys
def peak():
    with open("/proc/self/status") as status:
        kb = next(line.split()[1] for line in status if line.startswith("VmHWM:"))
    with open(os.environ["GARBI_BENCH_PEAK"], "w") as out:
        out.write(kb)
atexit.register(peak)
sys.argv[0] = "garbi-log"
runpy.run_module("garbi_hil.review.cli", run_name="__main__", alter_sys=True)
"""


def run_cli(args: list[str]) -> tuple[float, float, str, float]:
    """One ``garbi-log`` run in a fresh interpreter: (wall s, CPU s of the child, stdout,
    its peak RSS in MB). The child is reaped with ``os.wait4`` for its own CPU time
    (``RUSAGE_CHILDREN`` sums every child so far)."""
    with tempfile.TemporaryDirectory() as tmp:
        peak_file = Path(tmp) / "peak_kb"
        with open(Path(tmp) / "out", "w+") as out, open(Path(tmp) / "err", "w+") as err:
            t = time.perf_counter()
            child = subprocess.Popen([sys.executable, "-c", CLI_WITH_PEAK, *args], cwd=ROOT,
                                     stdout=out, stderr=err, text=True,
                                     env=dict(os.environ, GARBI_BENCH_PEAK=str(peak_file)))
            _, status, usage = os.wait4(child.pid, 0)
            wall = time.perf_counter() - t
            child.returncode = os.waitstatus_to_exitcode(status)
            out.seek(0)
            err.seek(0)
            stdout, stderr = out.read(), err.read()
        if child.returncode != 0:
            raise SystemExit(f"garbi-log {args[0]} failed: {stderr.strip()}")
        peak_mb = int(peak_file.read_text()) / 1024
    return wall, usage.ru_utime + usage.ru_stime, stdout, peak_mb


BASELINE = """
import resource, sys, time
from garbi_hil.review.reader import read_dive_log
t = time.perf_counter()
log = read_dive_log(sys.argv[1])
took = time.perf_counter() - t
print(took, len(log.messages), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hours", type=float, default=1.0, help="dive length")
    parser.add_argument("--json", type=Path, default=None,
                        help="also write the results and headline figure here")
    parser.add_argument("--repeats", type=int, default=3, help="timed CLI runs")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="write the log here and reuse it if it is already there")
    parser.add_argument("--all", action="store_true",
                        help="also time plot, export, extract-policy --which best and recover "
                             "once each on the same log")
    parser.add_argument("--baseline", action="store_true",
                        help="also time read_dive_log on the same log (decodes everything)")
    args = parser.parse_args(argv)
    steps = int(round(args.hours * 36_000))
    with tempfile.TemporaryDirectory(prefix="garbi-log-bench-") as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        log = folder / f"dive_{steps}_steps.mcap"
        if not log.exists():
            t = time.perf_counter()
            made = synthesise(log, steps)
            made["write_s"] = time.perf_counter() - t
            print(f"synthesised {log}: {json.dumps(made)}")
        size_mb = log.stat().st_size / 1e6
        print(f"log: {size_mb:.1f} MB, {steps} steps ({steps / 36_000:g} h)")
        from garbi_hil.review.summary import summarize

        t = time.perf_counter()
        s = summarize(log)
        in_process = time.perf_counter() - t
        runs = [run_cli(["summary", str(log)]) for _ in range(args.repeats)]
        print(runs[-1][2])
        wall = [r[0] for r in runs]
        result = {"log_mb": round(size_mb, 1), "steps": s["dive"]["steps"],
                  "frames": s["link"]["frames_received"], "messages": s["log"]["messages"],
                  "summarize_in_process_s": round(in_process, 2),
                  "cli_wall_s": [round(x, 2) for x in wall],
                  "cli_cpu_s": [round(r[1], 2) for r in runs],
                  "cli_wall_median_s": round(float(np.median(wall)), 2),
                  "cli_peak_rss_mb": [round(r[3]) for r in runs],
                  "load_avg_1min": round(os.getloadavg()[0], 2)}
        if args.all:
            out = folder / "out"
            for name, extra in (("plot", ["--out", str(out / "plots")]),
                                ("export", ["--out", str(out / "csv")]),
                                ("extract-policy", ["--out", str(out / "p.npz"),
                                                    "--which", "best"]),
                                ("recover", ["--out", str(out / "fixed.mcap")])):
                took, cpu, _, rss_mb = run_cli([name, str(log), *extra])
                result[f"{name}_wall_s"] = round(took, 2)
                result[f"{name}_cpu_s"] = round(cpu, 2)
                result[f"{name}_peak_rss_mb"] = round(rss_mb)
        if args.baseline:
            out = subprocess.run([sys.executable, "-c", BASELINE, str(log)], cwd=ROOT,
                                 capture_output=True, text=True, timeout=900)
            took, n, rss_kb = out.stdout.split()
            result["read_dive_log_s"] = round(float(took), 2)
            result["read_dive_log_peak_rss_mb"] = round(int(rss_kb) / 1024)
        print(json.dumps(result))
        if args.json:
            figures = [{"figure": f"garbi-log summary of a {args.hours:g}-hour dive log",
                        "value": f"{result['cli_wall_median_s']:.2f} s median of "
                        f"{args.repeats} ({result['log_mb']:.0f} MB, {result['messages']:,} "
                        "messages)", "target": "<= 10 s"},
                       {"figure": f"garbi-log summary of a {args.hours:g}-hour dive log: peak "
                                  "RSS", "value": f"{max(result['cli_peak_rss_mb'])} MB",
                        "target": "none: it must not grow with the dive"}]
            if args.all:
                figures.append({"figure": f"garbi-log plot of a {args.hours:g}-hour dive log",
                                "value": f"{result['plot_wall_s']:.2f} s, peak RSS "
                                         f"{result['plot_peak_rss_mb']} MB", "target": "none"})
            write_result(args.json, "log_summary", sys.argv[1:], result, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
