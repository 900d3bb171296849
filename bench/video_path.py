"""The H.264 camera path beside the JPEG contract, measured side by side in one run.

1. Codec, on the same rendered frames, the two codecs taking turns frame by frame:
   encode time per frame (emulator: OpenCV JPEG q90 vs libx264 zero-latency), decode time
   per frame (agent: OpenCV JPEG vs the H.264 decoder, to a BGR image), bytes per frame
   and bits per second at the camera's 12.5 Hz; and the decoded frame's conversion to BGR
   by swscale (PyAV's ``to_ndarray(format="bgr24")``) against OpenCV's (what the agent uses).
2. Real-time dives, emulator + agent on loopback, one after the other and repeated in
   turns (``--rounds``): ``--camera zenoh`` (JPEG), ``--camera blueos:video/garbi/stream``
   (H.264 CDR on Zenoh) and ``--camera sdp:FILE`` (RTP). For each: agent CPU per step
   (its CPU from the moment the vehicle is up to its exit, divided by the steps; the
   stages before, imports and bring-up, are the same for all paths), frame age at
   command p50 / p99 (capture -> MANUAL_CONTROL; for RTP from the frame's arrival, as RTP
   carries no capture wall time), and the dive log's MB per minute of dive.

    nice -n 19 .venv/bin/python -m bench.video_path --seconds 30 --rounds 2 \\
        --json docs/results/bench/video_path.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from firmware_emulator.renderer import Renderer
from firmware_emulator.video import H264Encoder
from garbi_hil.agent import perception
from garbi_hil.agent.h264 import H264Stream
from garbi_hil.contract import log_topics as topics
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.io.provenance import write_result
from garbi_hil.review.reader import read_log
from garbi_hil.rig.loopback import Children as Processes
from garbi_hil.rig.loopback import LoopbackLink as Link
from garbi_hil.rig.loopback import free_port

RATE_HZ = CameraParams().frame_rate_hz


def codec(frames: int) -> dict:
    cam, task = CameraParams(), TaskParams()
    renderer = Renderer(cam, task, seed=2)
    # a target that drifts across the picture and closes in, as in a dive
    images = [renderer.render(VehicleState(heading_rad=0.25 * math.sin(i / 20.0)),
                              (6.0 - 4.0 * i / frames, 0.3)) for i in range(frames)]
    encoder = H264Encoder(cam.image_width_px, cam.image_height_px, RATE_HZ)
    stream = H264Stream()
    t = {"jpeg_encode": [], "h264_encode": [], "jpeg_decode": [], "h264_decode": [],
         "to_bgr_swscale": [], "to_bgr_opencv": []}
    converter = av.CodecContext.create("h264", "r")  # the conversion alone, both ways
    sizes = {"jpeg": [], "h264": []}
    for image in images:  # turns, frame by frame: both see the same load
        t0 = time.perf_counter_ns()
        jpeg = renderer.encode(image)
        t1 = time.perf_counter_ns()
        packets = encoder.encode(image)
        t2 = time.perf_counter_ns()
        decoded = perception.decode_jpeg(jpeg)
        t3 = time.perf_counter_ns()
        unit = b"".join(bytes(p) for p in packets)
        picture = stream.feed(unit)
        t4 = time.perf_counter_ns()
        assert decoded is not None and picture is not None
        for frame in converter.decode(av.Packet(unit)):
            t5 = time.perf_counter_ns()
            frame.to_ndarray(format="bgr24")
            t6 = time.perf_counter_ns()
            cv2.cvtColor(frame.to_ndarray(), cv2.COLOR_YUV2BGR_I420)
            t["to_bgr_swscale"].append(t6 - t5)
            t["to_bgr_opencv"].append(time.perf_counter_ns() - t6)
        t["jpeg_encode"].append(t1 - t0)
        t["h264_encode"].append(t2 - t1)
        t["jpeg_decode"].append(t3 - t2)
        t["h264_decode"].append(t4 - t3)
        sizes["jpeg"].append(len(jpeg))
        sizes["h264"].append(len(unit))
    out = {"frames": frames, "size": [cam.image_width_px, cam.image_height_px],
           "rate_hz": RATE_HZ}
    for name, values in t.items():
        ms = np.asarray(values) / 1e6
        out[f"{name}_ms_median"] = float(np.median(ms))
        out[f"{name}_ms_p99"] = float(np.percentile(ms, 99))
    for name, values in sizes.items():
        out[f"{name}_bytes_per_frame"] = float(np.mean(values))
        out[f"{name}_kbit_per_s"] = float(np.mean(values)) * 8 * RATE_HZ / 1e3
    return out


def process_cpu_s(pid: int) -> float:
    """User + system CPU time of a running process so far [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_rusage(proc, timeout: float):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return usage
        time.sleep(0.05)
    raise TimeoutError("the agent did not finish")


def dive(path: str, seconds: float, seed: int, tmp: Path, index: int) -> dict:
    link = Link()
    log = tmp / f"{path}-{index}.mcap"
    sdp = tmp / f"camera-{index}.sdp"
    rtp = f"udp://127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
    camera = {"jpeg": "zenoh", "h264-zenoh": "blueos:video/garbi/stream",
              "h264-rtp": f"sdp:{sdp}"}[path]
    with Processes() as procs:
        # the same emulator every time: JPEG, H.264 on Zenoh and RTP all published
        procs.emulator(link, "--seed", str(seed), "--video-zenoh", "garbi", "--video-rtp", rtp,
                       "--video-sdp", str(sdp), log=tmp / f"emu-{path}-{index}.log")
        end = time.monotonic() + 20
        while not sdp.exists() and time.monotonic() < end:
            time.sleep(0.05)
        at_up: list[float] = []
        pid: list[int] = []

        def on_line(line: str) -> None:
            # CPU spent before the vehicle is up (imports, bring-up) is not the path's
            if " up on " in line and pid and not at_up:
                at_up.append(process_cpu_s(pid[0]))

        agent = procs.agent(link, "--camera", camera, "--duration", str(seconds), "--seed",
                            str(seed), "--log", str(log), "--connect-timeout", "20",
                            log=tmp / f"agent-{path}-{index}.log", on_line=on_line)
        pid.append(agent.pid)
        usage = wait_rusage(agent.proc, seconds + 90)
    if agent.returncode != 0:
        raise RuntimeError(f"agent ({path}) exited {agent.returncode}: "
                           + (tmp / f"agent-{path}-{index}.log").read_text()[-500:])
    d = read_log(log, [topics.LATENCY])
    age = np.array([x["capture_to_command_ms"] for x in d.data(topics.LATENCY)])
    span = (d.messages[-1].log_time_ns - d.messages[0].log_time_ns) / 1e9  # steps' span
    cpu = usage.ru_utime + usage.ru_stime - (at_up[0] if at_up else 0.0)
    return {"path": path, "round": index, "steps": len(age), "agent_cpu_s": cpu,
            "agent_cpu_ms_per_step": 1e3 * cpu / len(age),
            "frame_age_ms_p50": float(np.percentile(age, 50)),
            "frame_age_ms_p99": float(np.percentile(age, 99)),
            "log_bytes": log.stat().st_size, "log_span_s": span,
            "log_mb_per_minute": log.stat().st_size / 1e6 / (span / 60.0)}


def summarise(dives: list[dict]) -> dict:
    out = {}
    for path in ("jpeg", "h264-zenoh", "h264-rtp"):
        rows = [d for d in dives if d["path"] == path]
        steps = sum(r["steps"] for r in rows)
        out[path] = {
            "dives": len(rows), "steps": steps,
            "agent_cpu_ms_per_step": 1e3 * sum(r["agent_cpu_s"] for r in rows) / steps,
            "frame_age_ms_p50": float(np.median([r["frame_age_ms_p50"] for r in rows])),
            "frame_age_ms_p99": float(np.median([r["frame_age_ms_p99"] for r in rows])),
            "log_mb_per_minute": float(np.median([r["log_mb_per_minute"] for r in rows]))}
    jpeg = out["jpeg"]
    for path in ("h264-zenoh", "h264-rtp"):
        out[path]["cpu_ratio_to_jpeg"] = out[path]["agent_cpu_ms_per_step"] / \
            jpeg["agent_cpu_ms_per_step"]
        out[path]["age_p50_minus_jpeg_ms"] = out[path]["frame_age_ms_p50"] - \
            jpeg["frame_age_ms_p50"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames for the codec part")
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each dive")
    ap.add_argument("--rounds", type=int, default=2, help="dives of each path, in turns")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args()
    results = {"machine": os.uname().machine, "date_utc": time.strftime(
        "%Y-%m-%d %H:%M", time.gmtime()), "codec": codec(args.frames)}
    print(json.dumps(results["codec"], indent=1), flush=True)
    dives = []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(args.rounds):
            for path in ("jpeg", "h264-zenoh", "h264-rtp"):
                dives.append(dive(path, args.seconds, args.seed, Path(tmp), index))
                print(json.dumps(dives[-1]), flush=True)
    results["dives"] = dives
    results["summary"] = summarise(dives)
    print(json.dumps(results["summary"], indent=1))
    if args.json:
        c, s = results["codec"], results["summary"]
        period_ms = 1e3 / RATE_HZ
        figures = [
            {"figure": "encode time per frame, emulator (JPEG q90 / H.264), median",
             "value": f"{c['jpeg_encode_ms_median']:.2f} / {c['h264_encode_ms_median']:.2f} ms",
             "target": ""},
            {"figure": "decode time per frame, agent (JPEG / H.264), median",
             "value": f"{c['jpeg_decode_ms_median']:.2f} / {c['h264_decode_ms_median']:.2f} ms",
             "target": ""},
            {"figure": "decoded frame to BGR (swscale / OpenCV, the agent's), median",
             "value": f"{c['to_bgr_swscale_ms_median']:.2f} / "
                      f"{c['to_bgr_opencv_ms_median']:.2f} ms", "target": ""},
            {"figure": "camera bit rate at 12.5 Hz (JPEG / H.264)",
             "value": f"{c['jpeg_kbit_per_s']:.0f} / {c['h264_kbit_per_s']:.0f} kbit/s",
             "target": ""},
            {"figure": "dive log MB per minute (JPEG / H.264 Zenoh / H.264 RTP)",
             "value": f"{s['jpeg']['log_mb_per_minute']:.1f} / "
                      f"{s['h264-zenoh']['log_mb_per_minute']:.1f} / "
                      f"{s['h264-rtp']['log_mb_per_minute']:.1f}", "target": ""},
            {"figure": "agent CPU per step (JPEG / H.264 Zenoh / H.264 RTP)",
             "value": f"{s['jpeg']['agent_cpu_ms_per_step']:.2f} / "
                      f"{s['h264-zenoh']['agent_cpu_ms_per_step']:.2f} / "
                      f"{s['h264-rtp']['agent_cpu_ms_per_step']:.2f} ms "
                      f"({s['h264-zenoh']['cpu_ratio_to_jpeg']:.2f}x, "
                      f"{s['h264-rtp']['cpu_ratio_to_jpeg']:.2f}x)",
             "target": "H.264 <= 1.5x JPEG"},
            {"figure": "frame age at command p50 / p99 (JPEG; H.264 Zenoh)",
             "value": f"{s['jpeg']['frame_age_ms_p50']:.1f} / "
                      f"{s['jpeg']['frame_age_ms_p99']:.1f}; "
                      f"{s['h264-zenoh']['frame_age_ms_p50']:.1f} / "
                      f"{s['h264-zenoh']['frame_age_ms_p99']:.1f} ms",
             "target": f"H.264 adds <= one frame period ({period_ms:.0f} ms)"},
        ]
        write_result(args.json, "video_path", sys.argv[1:], results, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
