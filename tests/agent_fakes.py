"""Fakes at the agent's room boundaries, for in-process tests of the control logic.

No sockets, no processes, no threads: a fake clock that only moves when the loop waits,
and a small lockstep vehicle (the core's physics, frames rendered as JPEGs) behind fake
MAVLink and Zenoh transports. Each delivery the vehicle makes is scheduled on the fake clock,
so a test can make a marker overtake its frames, or the reset's marker come late, exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from synthetic_frames import render

from garbi_hil.agent import runner
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.dive_log import DiveLogWriter
from garbi_hil.agent.link import Replies, SampleRing, mavlink, zenoh
from garbi_hil.agent.records import DeferringLog, Tally
from garbi_hil.agent.startup import prepare
from garbi_hil.contract.messages import FrameAttachment, StepMarker
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core import camera as cam_model
from garbi_hil.core import vehicle as vehicle_model
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.link.pymavlink_adapter import mavlink2

EPOCH_NS = 1_700_000_000_000_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def monotonic(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return EPOCH_NS + int(round(self.t * 1e9))

    def perf_ns(self) -> int:
        return int(round(self.t * 1e9))

    def utc(self) -> str:
        return "2023-11-14T22:13:20Z"

    def advance(self, dt: float) -> None:
        self.t += max(0.0, dt)


class FakeWake:
    def signal(self) -> None:
        pass

    def drain(self) -> None:
        pass

    def fileno(self) -> int:
        return -1

    def close(self) -> None:
        pass


@dataclass
class Sample:
    payload: bytes
    attachment: bytes | None = None
    kind: Any = field(default_factory=lambda: zenoh.SampleKind.PUT)
    key_expr: str = ""


class FakeZenoh:
    def __init__(self, clock: FakeClock, wake: FakeWake, reset_handler=None):
        self.frames = SampleRing(8, wake, clock.time_ns)
        self.steps = SampleRing(4096, wake, clock.time_ns)
        self.states = SampleRing(256, wake, clock.time_ns)
        self.thrusters = SampleRing(256, wake, clock.time_ns)
        self.info = SampleRing(4, wake, clock.time_ns)
        self.alive = SampleRing(64, wake, clock.time_ns)
        self.reset_handler: Callable[[dict | None], list[bytes]] | None = reset_handler
        self.queries: list[dict | None] = []
        self.hold_queries = False

    @property
    def rings(self) -> dict[str, SampleRing]:
        return {"frames": self.frames, "steps": self.steps, "states": self.states,
                "thrusters": self.thrusters, "info": self.info, "alive": self.alive}

    def ask(self, key: str, request: dict | None, timeout_s: float) -> Replies:
        """The handler's replies, all in at once (a real query delivers them as they come)."""
        self.queries.append(request)
        replies = Replies(None)
        if self.hold_queries:
            return replies  # a queryable that never finishes its reply
        for raw in self.reset_handler(request) if self.reset_handler is not None else ():
            replies.add(raw)
        replies.on_done()
        return replies


@dataclass
class Delivery:
    due: float
    ring: SampleRing
    sample: Sample


@dataclass
class FakeVehicle:
    """A lockstep GARBI: one control period per MANUAL_CONTROL, one frame per period."""

    clock: FakeClock
    zenoh: FakeZenoh
    params: GarbiParams = field(default_factory=GarbiParams)
    step_delay_s: float = 0.0
    """A step's frame and marker arrive this long after its command."""
    frame_delay_s: float = 0.0
    """Frames of a step arrive this long after its marker (> 0: the marker overtakes)."""
    reset_marker_delay_s: float = 0.0
    """The reset's own marker arrives this long after the reply."""
    vehicle_type: int = mavlink.MAV_TYPE_SUBMARINE
    state: VehicleState = field(default_factory=VehicleState)
    target: tuple[float, float] = (2.0, 0.0)
    step: int = 0
    seq: int = 0
    reset_count: int = 0
    armed: bool = False
    pending: list[Delivery] = field(default_factory=list)
    outbox: list[Any] = field(default_factory=list)
    commands: list[tuple[int, int]] = field(default_factory=list)
    next_heartbeat: float = 0.0

    def __post_init__(self) -> None:
        self.encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.zenoh.reset_handler = self.reset
        self.zenoh.alive(Sample(b"", key_expr=VehicleKeys().alive))  # the vehicle is up

    # -- what the vehicle sends ---------------------------------------------------------
    def _mav(self, msg: Any) -> None:
        msg.pack(self.encoder)  # fills the header (source system and component)
        self.outbox.append(msg)

    def _frame(self, due: float) -> None:
        fwd, stb = cam_model.target_in_camera_frame(self.state, self.target, self.params.camera)
        rng = np.random.default_rng(self.seq)
        jpeg = render(fwd, stb, rng) if fwd > 0.3 else water(rng)
        c = self.params.camera
        meta = FrameAttachment(self.seq, round(self.step * 0.1, 6),
                               self.clock.time_ns(), self.reset_count, c.image_width_px,
                               c.image_height_px)
        self.seq += 1
        self.pending.append(Delivery(due, self.zenoh.frames, Sample(jpeg, meta.to_bytes())))

    def _marker(self, due: float) -> None:
        m = StepMarker(self.step, round(self.step * 0.1, 6), self.reset_count, self.seq - 1)
        self.pending.append(Delivery(due, self.zenoh.steps, Sample(m.to_bytes())))

    def reset(self, request: dict | None) -> list[bytes]:
        self.reset_count += 1
        self.state = VehicleState()
        bearing = 0.1 * ((request or {}).get("seed", 0) % 5 - 2)
        self.target = (1.9 * math.cos(bearing), 1.9 * math.sin(bearing))
        now = self.clock.t
        self._frame(now)
        self._marker(now + self.reset_marker_delay_s)
        self.deliver(now)  # frames before the reply, as the emulator does
        return [json.dumps({"step": self.step, "reset_count": self.reset_count,
                            "sim_time_s": self.step * 0.1,
                            "query_id": (request or {}).get("query_id")}).encode()]

    def deliver(self, until: float) -> None:
        due = [d for d in self.pending if d.due <= until]
        self.pending = [d for d in self.pending if d.due > until]
        for d in sorted(due, key=lambda d: d.due):
            d.ring(d.sample)

    # -- what the agent sends -------------------------------------------------------------
    def receive(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
            self._mav(self.encoder.command_ack_encode(msg.command,
                                                      mavlink.MAV_RESULT_ACCEPTED))
        elif kind == "MANUAL_CONTROL":
            self.commands.append((msg.x, msg.r))
            surge, yaw = (msg.x / 1000.0, msg.r / 1000.0) if self.armed else (0.0, 0.0)
            self.state = vehicle_model.step(self.state, surge, yaw, 0.1, self.params.vehicle)
            self.step += 1
            now = self.clock.t + self.step_delay_s
            self._frame(now + self.frame_delay_s)
            self._marker(now)

    def heartbeat(self) -> None:
        if self.clock.t >= self.next_heartbeat:
            base = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            self._mav(self.encoder.heartbeat_encode(
                self.vehicle_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 0,
                mavlink.MAV_STATE_ACTIVE))
            self.next_heartbeat = self.clock.t + 1.0


def water(rng: np.random.Generator, width: int = 320, height: int = 240) -> bytes:
    img = np.clip(rng.normal((150, 90, 25), 6.0, (height, width, 3)), 0, 255).astype(np.uint8)
    ok, jpg = cv2.imencode(".jpg", img)
    assert ok
    return jpg.tobytes()


class FakeMav:
    """The agent's MavLink, wired to a FakeVehicle; waiting moves the fake clock."""

    signed = False

    def __init__(self, vehicle: FakeVehicle):
        self.vehicle = vehicle
        self.encoder = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.sent: list[Any] = []

    def wait_readable(self, extra_fds: list, timeout_s: float, own: bool = True) -> None:
        v = self.vehicle
        now = v.clock.t
        soon = [d.due for d in v.pending if d.due <= now + timeout_s]
        v.clock.advance((min(soon) - now) if soon else timeout_s)
        v.deliver(v.clock.t)

    def poll(self) -> list[Any]:
        v = self.vehicle
        v.deliver(v.clock.t)
        v.heartbeat()
        out, v.outbox = v.outbox, []
        return out

    def send(self, msg: Any) -> Any:
        msg.pack(self.encoder)
        self.sent.append(msg)
        self.vehicle.receive(msg)
        return msg

    def forget_stale_peers(self) -> None:
        pass

    def close(self) -> None:
        pass

    def heartbeat(self) -> Any:
        return self.encoder.heartbeat_encode(mavlink.MAV_TYPE_GCS,
                                             mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE)

    def manual_control(self, surge: float, yaw: float) -> Any:
        x = int(round(1000.0 * max(-1.0, min(1.0, surge))))
        r = int(round(1000.0 * max(-1.0, min(1.0, yaw))))
        return self.encoder.manual_control_encode(1, x, 0, 500, r, 0)

    def arm(self, armed: bool) -> Any:
        return self.encoder.command_long_encode(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if armed else 0.0,
            0, 0, 0, 0, 0, 0)

    def param_read(self, name: str) -> Any:
        return self.encoder.param_request_read_encode(1, 1, name.encode("ascii"), -1)

    def message_interval(self, message_id: int, rate_hz: float) -> Any:
        return self.encoder.command_long_encode(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(message_id),
            float(int(1e6 / rate_hz)), 0, 0, 0, 0, 0)


@dataclass
class Bench:
    """One in-process agent around a fake vehicle."""

    rooms: runner.Rooms
    vehicle: FakeVehicle
    mav: FakeMav
    zenoh: FakeZenoh
    clock: FakeClock
    log: DeferringLog
    tally: Tally
    log_path: Path

    def close(self) -> None:
        self.log.finish()


def bench(tmp_path: Path, *args: str, config: AgentConfig | None = None,
          **vehicle_options: Any) -> Bench:
    """An agent (``garbi-agent ARGS``) built in process around a fake lockstep vehicle."""
    from garbi_hil.agent.cli import parse_config

    cfg = config or parse_config(["--clock", "lockstep", "--log", str(tmp_path / "d.mcap"),
                                  *args])
    setup = prepare(cfg)
    clock = FakeClock()
    wake = FakeWake()
    zl = FakeZenoh(clock, wake)
    vehicle = FakeVehicle(clock, zl, params=setup.params, **vehicle_options)
    mav = FakeMav(vehicle)
    tally = Tally()
    log = DeferringLog(DiveLogWriter(tmp_path / "d.mcap", time_ns=clock.time_ns,
                                     monotonic=clock.monotonic))
    rooms = runner.assemble(setup, log, tally, mav, zl, wake, clock,
                            VehicleKeys(cfg.vehicle_id), "fake")
    return Bench(rooms, vehicle, mav, zl, clock, log, tally, tmp_path / "d.mcap")
