"""The lockstep loop with nothing but its two transports and the floor's work in it.

This is the ceiling of ``bench/hil_floor.py``'s ratio on this machine: what two processes
taking turns over the dive's own transports reach when they do nothing else. Per step:

* the bare agent sends a command datagram over UDP (the size of a MAVLink 2
  MANUAL_CONTROL, not parsed);
* the bare vehicle renders and encodes the next scene with the emulator's ``Renderer``,
  puts the JPEG on Zenoh with an attachment of the emulator's size, then a step marker;
* the bare agent's Zenoh callbacks hand both to the agent's own ``SampleRing``s, which wake
  its loop through the agent's ``Wakeup`` (``garbi_hil.agent.link``), and the loop decodes
  and detects the frame with the agent's ``perception`` functions once it holds the frame
  and the marker, then sends the next command.

No MAVLink parsing, vehicle model, telemetry, ground truth, logging, tracking or safety:
only what a lockstep step cannot do without. One frame per step, from the scenes given.
Both roles run as child processes; this one only starts them and reads their results.

    .venv/bin/python -m bench.bare_loop [--steps 1500]     (scenes: a fixed random set)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import select
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from bench.zenoh_hop import session
from garbi_hil.loopback import Children, free_port

FRAME_KEY, MARKER_KEY = "bare/camera/image", "bare/sim/step"
COMMAND_BYTES = 32  # a MAVLink 2 MANUAL_CONTROL frame: 12 header + 11 payload + 2 crc, padded
ATTACHMENT_BYTES = 96  # about the emulator's FrameAttachment
MARKER_BYTES = 80  # about the emulator's sim/step marker
WARMUP_STEPS = 100
STARTUP_S, RETRY_S, STEP_TIMEOUT_S = 15.0, 0.2, 2.0
STOP = b"stop"


def _vehicle(endpoint: str, udp_port: int, scene_file: str, seed: int, transport: str) -> None:
    from firmware_emulator.renderer import Renderer, RenderOptions
    from garbi_hil.core.params import GarbiParams
    from garbi_hil.core.vehicle import VehicleState

    params = GarbiParams()
    renderer = Renderer(params.camera, params.task, RenderOptions(), seed)
    scenes = [(VehicleState(*v), tuple(t)) for v, t in json.loads(Path(scene_file).read_text())]
    cpu_ns = []
    with session(endpoint, None, {}) as s, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        frames = s.declare_publisher(FRAME_KEY, congestion_control=zenoh.CongestionControl.DROP)
        markers = s.declare_publisher(MARKER_KEY)
        sock.bind(("127.0.0.1", udp_port))
        sock.settimeout(30.0)
        attachment, marker = b"a" * ATTACHMENT_BYTES, b"m" * MARKER_BYTES
        i = 0
        while True:
            try:
                data, agent = sock.recvfrom(2048)
            except TimeoutError:
                break
            if data == STOP:
                break
            c0 = time.thread_time_ns()
            jpeg = renderer.render_jpeg(*scenes[i % len(scenes)])
            cpu_ns.append(time.thread_time_ns() - c0)
            i += 1
            if transport == "udp":  # the frame (with its attachment) and the marker back
                sock.sendto(attachment + jpeg, agent)
                sock.sendto(marker, agent)
            else:
                frames.put(jpeg, attachment=attachment, encoding=zenoh.Encoding.IMAGE_JPEG)
                markers.put(marker)
    print(json.dumps({"render_encode_cpu_us": _median_us(cpu_ns[WARMUP_STEPS:])}), flush=True)


def _agent(endpoint: str, udp_port: int, steps: int, transport: str) -> None:
    from garbi_hil.agent import perception
    from garbi_hil.agent.link import SampleRing, Wakeup, as_bytes
    from garbi_hil.core.params import GarbiParams

    params = GarbiParams()
    config = perception.PerceptionConfig()
    wake = Wakeup()
    frames, markers = SampleRing(8, wake), SampleRing(64, wake)
    cpu_ns = []
    with session(None, endpoint, {}) as s, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        s.declare_subscriber(FRAME_KEY, frames)
        s.declare_subscriber(MARKER_KEY, markers)
        command, vehicle = b"c" * COMMAND_BYTES, ("127.0.0.1", udp_port)
        if transport == "udp":
            sock.bind(("127.0.0.1", 0))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.setblocking(False)
            fd = sock.fileno()

            def on_datagrams() -> None:  # the same hand-over as Zenoh's: rings and a wake-up
                while True:
                    try:
                        data = sock.recv(65536)
                    except BlockingIOError:
                        return
                    if len(data) == MARKER_BYTES:
                        markers((None, data))
                    else:
                        frames((data[ATTACHMENT_BYTES:], None))
        t0 = None
        give_up = time.monotonic() + STARTUP_S
        for k in range(WARMUP_STEPS + steps):
            if k == WARMUP_STEPS:
                t0 = time.perf_counter_ns()
            sock.sendto(command, vehicle)
            deadline = time.monotonic() + (RETRY_S if k == 0 else STEP_TIMEOUT_S)
            while not (len(frames) and len(markers)):
                left = deadline - time.monotonic()
                if left <= 0:
                    # The first frame is lost if it is put before this subscription has
                    # reached the vehicle: ask again, for a while.
                    if k == 0 and time.monotonic() < give_up:
                        sock.sendto(command, vehicle)
                        deadline = time.monotonic() + RETRY_S
                        continue
                    raise SystemExit(f"bare loop: no frame and marker for step {k}")
                if transport == "udp":
                    select.select([fd], [], [], min(left, 0.25))
                    on_datagrams()
                else:
                    select.select([wake], [], [], min(left, 0.25))
                    wake.drain()
            sample = frames.take_all()[-1][1]
            jpeg = sample[0] if transport == "udp" else as_bytes(sample.payload)
            markers.take_all()
            c0 = time.thread_time_ns()
            image = perception.decode_jpeg(jpeg)
            perception.detect(image, params.camera, params.task, config)
            cpu_ns.append(time.thread_time_ns() - c0)
        wall_s = (time.perf_counter_ns() - t0) / 1e9
        sock.sendto(STOP, vehicle)
    print(json.dumps({"steps": steps, "steps_per_s": steps / wall_s,
                      "decode_detect_cpu_us": _median_us(cpu_ns[WARMUP_STEPS:])}), flush=True)


def _median_us(ns: list[int]) -> float | None:
    return statistics.median(ns) / 1e3 if ns else None


def bare_loop(scenes: list, seed: int, steps: int = 1500, transport: str = "zenoh",
              timeout_s: float = 120.0) -> dict:
    """Run the bare loop over ``scenes`` ((VehicleState, target_xy) pairs) in two child
    processes; its steps/s and the CPU time of the floor's work inside it. ``transport``
    "udp" sends the frame and the marker back as UDP datagrams instead of Zenoh puts (not
    the contract: a measure of what the Zenoh hop costs the loop)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    udp_port = free_port(socket.SOCK_DGRAM)
    me = str(Path(__file__).resolve())
    with tempfile.TemporaryDirectory() as tmp:
        scene_file = Path(tmp) / "scenes.json"
        scene_file.write_text(json.dumps([[dataclasses.astuple(v), list(t)]
                                          for v, t in scenes]))
        lines: dict[str, list[str]] = {"vehicle": [], "agent": []}
        with Children() as procs:
            vehicle = procs.named("vehicle", [me, "--role", "vehicle", endpoint, str(udp_port),
                                              str(scene_file), str(seed), transport],
                                  Path(tmp) / "vehicle.log", lines["vehicle"].append)
            agent = procs.named("agent", [me, "--role", "agent", endpoint, str(udp_port),
                                          str(steps), transport], Path(tmp) / "agent.log",
                                lines["agent"].append)
            for child in (agent, vehicle):
                rc = child.wait(timeout_s)
                if rc != 0:
                    why = f"exited with {rc}" if rc is not None else \
                        f"did not finish within {timeout_s:g} s"
                    tail = (Path(tmp) / f"{child.name}.log").read_text()[-400:].strip()
                    raise RuntimeError(f"bare loop: the {child.name} {why}: {tail}")
            for child in (agent, vehicle):
                child.stop()
    out = {"transport": transport}
    for role in ("agent", "vehicle"):
        out.update(json.loads([x for x in lines[role] if x.startswith("{")][-1]))
    return out


def _default_scenes(n: int = 64) -> list:
    """Targets ahead at 1.5 to 6 m and up to 25 degrees off the axis, the vehicle at rest."""
    import numpy as np

    from garbi_hil.core.vehicle import VehicleState
    rng = np.random.default_rng(3)
    out = []
    for _ in range(n):
        d, b = rng.uniform(1.5, 6.0), math.radians(rng.uniform(-25.0, 25.0))
        out.append((VehicleState(0.0, 0.0, 0.0, 0.0, 0.0), (d * math.cos(b), d * math.sin(b))))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--transport", choices=("zenoh", "udp"), default="zenoh",
                    help="how the frame and the marker travel (udp: not the contract)")
    ap.add_argument("--role", choices=("vehicle", "agent"), help=argparse.SUPPRESS)
    ap.add_argument("role_args", nargs="*", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "vehicle":
        endpoint, port, scene_file, seed, transport = args.role_args
        _vehicle(endpoint, int(port), scene_file, int(seed), transport)
        return 0
    if args.role == "agent":
        endpoint, port, steps, transport = args.role_args
        _agent(endpoint, int(port), int(steps), transport)
        return 0
    try:
        result = bare_loop(_default_scenes(), args.seed, args.steps, args.transport)
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    print(f"bare loop ({args.transport}): {result['steps_per_s']:.0f} steps/s; in it render + "
          f"encode {result['render_encode_cpu_us']:.0f} us, decode + detect "
          f"{result['decode_detect_cpu_us']:.0f} us of CPU per frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
