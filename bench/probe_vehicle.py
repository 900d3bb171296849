"""A minimal lockstep vehicle that times the agent: the measuring end of link_latency.py.

It speaks the contract of docs/interfaces.md (HEARTBEAT, COMMAND_ACK, MANUAL_CONTROL;
camera/image with the JSON attachment, sim/state, sim/step, sim/reset, alive) with the
core's physics and the emulator's renderer, and it records, on one clock, when it
published each frame and when the MANUAL_CONTROL that answered it arrived. The emulator
does not time-stamp MANUAL_CONTROL arrival, so this probe stands in for it: it measures
frame publish -> command arrival, which bounds the agent's frame arrival -> command
arrival from above (it includes the Zenoh hop).

    python -m bench.probe_vehicle --mavlink udpout:127.0.0.1:14550 \
        --zenoh-listen tcp/127.0.0.1:7447 --steps 2000 --out latencies.json
"""

from __future__ import annotations

import argparse
import json
import os
import select
import time
from collections import deque

os.environ["MAVLINK20"] = "1"

import zenoh
from pymavlink import mavutil

from firmware_emulator.renderer import Renderer
from garbi_hil.contract.messages import FrameAttachment, StepMarker
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core import task as task_rules
from garbi_hil.core.camera import view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.core.vehicle import step as vehicle_step

m = mavutil.mavlink


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mavlink", default="udpout:127.0.0.1:14550")
    ap.add_argument("--zenoh-listen", default="tcp/127.0.0.1:7447")
    ap.add_argument("--vehicle-id", default="garbi")
    ap.add_argument("--steps", type=int, default=100000,
                    help="stop after this many commands (or when the agent disarms)")
    ap.add_argument("--out", required=True, help="JSON file for the latency samples")
    args = ap.parse_args()

    params = GarbiParams()
    renderer = Renderer(params.camera, params.task, seed=1)
    conn = mavutil.mavlink_connection(args.mavlink, source_system=1, source_component=1)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps([args.zenoh_listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    r, w = os.pipe()
    os.set_blocking(r, False)
    os.set_blocking(w, False)
    queries: deque = deque()

    def on_query(q):
        queries.append(q)
        try:
            os.write(w, b"\0")
        except BlockingIOError:
            pass

    keys = VehicleKeys(args.vehicle_id)
    samples: list[float] = []
    with zenoh.open(conf) as s:
        pub_img = s.declare_publisher(keys.image,
                                      congestion_control=zenoh.CongestionControl.DROP)
        pub_step = s.declare_publisher(keys.step,
                                       congestion_control=zenoh.CongestionControl.BLOCK)
        pub_state = s.declare_publisher(keys.state,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        queryable = s.declare_queryable(keys.reset, on_query)
        token = s.liveliness().declare_token(keys.alive)
        robot, target = VehicleState(), (2.0, 0.0)
        step, sim_us, seq, resets, armed = 0, 0, 0, 0, False
        frame_period_us = int(round(1e6 / params.camera.frame_rate_hz))
        next_frame_us = 0
        last_frame_pub_ns = None
        next_hb = 0.0

        def publish_frames(until_us: int) -> None:
            nonlocal next_frame_us, seq, last_frame_pub_ns
            while next_frame_us <= until_us:
                jpeg = renderer.render_jpeg(robot, target)
                now = time.time_ns()
                att = FrameAttachment(seq=seq, sim_time_s=next_frame_us / 1e6, wall_time_ns=now,
                                      reset_count=resets, width=params.camera.image_width_px,
                                      height=params.camera.image_height_px)
                pub_img.put(jpeg, attachment=att.to_bytes())
                last_frame_pub_ns = now
                seq += 1
                next_frame_us += frame_period_us

        def state() -> dict:
            view = view_target(robot, target, params.camera, params.task)
            return {"step": step, "sim_time_s": sim_us / 1e6, "reset_count": resets,
                    "robot": {"x_m": robot.x_m, "y_m": robot.y_m,
                              "heading_rad": robot.heading_rad, "surge_mps": robot.surge_mps,
                              "yaw_rate_rps": robot.yaw_rate_rps},
                    "target": {"x_m": target[0], "y_m": target[1]}, "fx": view.fx,
                    "fy": view.fy, "visible": view.visible,
                    "reward": task_rules.reward(view.fx, view.fy, view.visible, params.task)}

        def marker() -> None:
            pub_step.put(StepMarker(step=step, sim_time_s=sim_us / 1e6, reset_count=resets,
                                    frame_seq=seq - 1).to_bytes())

        publish_frames(0)
        done = False
        while len(samples) < args.steps and not done:
            now = time.monotonic()
            if now >= next_hb:
                conn.mav.heartbeat_send(m.MAV_TYPE_SUBMARINE, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                        m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                        | (m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0),
                                        0, m.MAV_STATE_ACTIVE if armed else m.MAV_STATE_STANDBY)
                next_hb = now + 1.0
            select.select([conn.fd, r], [], [], 0.05)
            try:
                os.read(r, 4096)
            except BlockingIOError:
                pass
            while queries:
                q = queries.popleft()
                req = json.loads(q.payload.to_bytes()) if q.payload else {}
                resets += 1
                robot, step, sim_us, next_frame_us = VehicleState(), 0, 0, 0
                seed = int(req.get("seed", 0))
                target = task_rules.reset_from_uniforms((seed * 0.618) % 1.0,
                                                        (seed * 0.382) % 1.0, params)[1]
                publish_frames(0)
                marker()
                q.reply(keys.reset, json.dumps(state()).encode())
                q.drop()
            while True:
                msg = conn.recv_msg()
                if msg is None:
                    break
                kind = msg.get_type()
                if kind == "COMMAND_LONG":
                    conn.mav.command_ack_send(msg.command, m.MAV_RESULT_ACCEPTED)
                    if msg.command == m.MAV_CMD_COMPONENT_ARM_DISARM:
                        if armed and msg.param1 == 0.0:
                            done = True  # the agent finished its dive
                        armed = msg.param1 == 1.0
                elif kind == "MANUAL_CONTROL":
                    arrived = time.time_ns()
                    if last_frame_pub_ns is not None:
                        samples.append((arrived - last_frame_pub_ns) / 1e6)
                    robot = vehicle_step(robot, msg.x / 1000.0, msg.r / 1000.0,
                                         params.task.control_period_s, params.vehicle)
                    step += 1
                    sim_us += int(round(params.task.control_period_s * 1e6))
                    publish_frames(sim_us)
                    pub_state.put(json.dumps(state()).encode())
                    marker()
        token.undeclare()
        queryable.undeclare()
    with open(args.out, "w") as f:
        json.dump({"frame_publish_to_command_arrival_ms": samples}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
