"""The pump: wait for input, hand each arrival to the room that owns it, keep the link alive.

``pump(timeout)`` ``select``s on the MAVLink socket and the Zenoh wake-up pipe, then drains
MAVLink (log every message, track heartbeat, ACKs and pose) and the Zenoh rings (frames to
``Frames``, markers to ``Lockstep``, ground truth to the log, the liveliness token here),
sends the 1 Hz GCS heartbeat, closes the log chunk on its timer and notices a lost vehicle.

Every Zenoh sample is checked against the contract before use; a refused one is counted and
dropped (``Records.bad_input``), never fatal. Any peer on the vehicle network can publish.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from garbi_hil.agent.clock import Clock
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.errors import Stop, VehicleLost
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.link import as_bytes, mavlink, zenoh
from garbi_hil.agent.lockstep import Lockstep
from garbi_hil.agent.real_episodes import ButtonWatch
from garbi_hil.agent.records import DeferringLog, Records
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract import zenoh_keys
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import (
    MAX_IMAGE_SIDE_PX,
    MAX_SIM_TIME_S,
    MIN_IMAGE_SIDE_PX,
    SimPose,
    decode_json_object,
    get_bool,
    get_float,
    get_int,
)

GCS_HEARTBEAT_S = 1.0
BIG = 1e12
"""Bound on logged physical values from peers (thrust, focal lengths): finite and sane."""


@dataclass
class LinkState:
    """What the agent knows about the vehicle and its own run."""

    last_vehicle_s: float = -math.inf
    """Any MAVLink message from the vehicle's system feeds the link timer."""
    last_heartbeat_s: float = -math.inf
    """The last HEARTBEAT from the vehicle's autopilot of an accepted type."""
    wrong_type: int | None = None
    """HEARTBEAT type of a vehicle that is not a submarine (refused)."""
    wrong_type_s: float = -math.inf
    """When that HEARTBEAT came."""
    vehicle_armed: bool = False
    want_armed: bool = False
    rearm_needed: bool = False
    token_seen: bool = False
    token_alive: bool = False
    lost: bool = False
    link_up: bool = False
    shutting_down: bool = False
    stop_reason: str | None = None
    deadline: float | None = None
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acks: deque = field(default_factory=lambda: deque(maxlen=16))
    next_heartbeat_s: float = 0.0
    go_button: ButtonWatch = field(default_factory=lambda: ButtonWatch(None))
    """Presses of --go-button in the pilot's MANUAL_CONTROL (garbi_hil.agent.real_episodes)."""


def check_state(obj: dict) -> SimPose:
    return SimPose.parse(obj)


def check_thrusters(obj: dict) -> None:
    w = zenoh_keys.THRUSTERS
    get_float(obj, "sim_time_s", w, 0.0, MAX_SIM_TIME_S)
    for name in ("surge_cmd", "yaw_cmd", "port_n", "stbd_n"):
        get_float(obj, name, w, -BIG, BIG)
    get_bool(obj, "armed", w)


def check_info(obj: dict) -> None:
    w = zenoh_keys.INFO
    for name in ("width", "height"):
        get_int(obj, name, w, MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)
    for name in ("fx", "fy", "cx", "cy"):
        get_float(obj, name, w, -BIG, BIG)


class Pump:
    def __init__(self, config: AgentConfig, mav: Any, zenoh: Any, wake: Any, clock: Clock,
                 records: Records, log: DeferringLog, frames: Frames, lockstep: Lockstep,
                 state: LinkState):
        self.config = config
        self.mav = mav
        self.zenoh = zenoh
        self.wake = wake
        self.clock = clock
        self.records = records
        self.log = log
        self.frames = frames
        self.lockstep = lockstep
        self.state = state

    def send(self, msg: Any) -> int:
        """Send one MAVLink message and log it; returns the wall time it went out.

        The time is read just before the send: the datagram wakes the vehicle, which can
        act on it (and a third party see the effect) before this process runs again, so a
        time read after the send could postdate the command's own effects."""
        now = self.clock.time_ns()
        self.mav.send(msg)
        self.records.mavlink(topics.mavlink_out(msg.get_type()), msg, now)
        return now

    def pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for input, then handle everything that arrived."""
        st = self.state
        if st.stop_reason and not st.shutting_down:
            raise Stop(st.stop_reason)
        if timeout_s > 0 and not len(self.zenoh.frames) and not len(self.zenoh.steps):
            self.mav.wait_readable([self.wake], timeout_s)
        self.wake.drain()
        now = self.clock.monotonic()
        for msg in self.mav.poll():
            self.on_mavlink(msg, now)
        self.on_zenoh()
        if now >= st.next_heartbeat_s:
            self.send(self.mav.heartbeat())
            st.next_heartbeat_s = now + GCS_HEARTBEAT_S
        self.log.maybe_flush(now)
        if st.shutting_down:
            return
        if st.deadline is not None and now >= st.deadline:
            st.stop_reason = st.stop_reason or "duration reached"
        if st.stop_reason:
            raise Stop(st.stop_reason)
        if not st.lost and st.link_up:
            silent = now - st.last_vehicle_s > self.config.link_timeout
            if silent or (st.token_seen and not st.token_alive):
                st.lost = True
                raise VehicleLost("no MAVLink from the vehicle for "
                                  f"{self.config.link_timeout:g} s" if silent
                                  else "its liveliness token is gone")

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        end = self.clock.monotonic() + timeout_s
        while not predicate():
            left = end - self.clock.monotonic()
            if left <= 0:
                return False
            self.pump(min(left, 0.05))
        return True

    def pump_step(self, timeout_s: float) -> None:
        """The lockstep marker wait's pump: frames and markers only.

        Between a step's marker and the next command nothing else is needed, and the
        vehicle sends its telemetry and ground truth just before the marker: parsing them
        first (pymavlink, JSON) put a few hundred microseconds on every step's critical
        path. They wait in the socket and the rings until :meth:`pump` runs once the
        command is out; the MAVLink socket is left out of the ``select``, so unread
        telemetry does not wake the loop over and over."""
        st = self.state
        if st.stop_reason and not st.shutting_down:
            raise Stop(st.stop_reason)
        zl = self.zenoh
        if timeout_s > 0 and not len(zl.frames) and not len(zl.steps):
            self.mav.wait_readable([self.wake], timeout_s, own=False)
        self.wake.drain()
        self.on_frames_and_markers()

    def wait_step(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """:meth:`wait_until` with :meth:`pump_step`."""
        end = self.clock.monotonic() + timeout_s
        while not predicate():
            left = end - self.clock.monotonic()
            if left <= 0:
                return False
            self.pump_step(min(left, 0.05))
        return True

    def on_mavlink(self, msg: Any, now: float) -> None:
        now_ns = self.clock.time_ns()
        kind = msg.get_type()
        self.records.mavlink(topics.mavlink_in(kind), msg, now_ns)
        cfg, st = self.config, self.state
        if msg.get_srcSystem() != cfg.target_system:
            if kind == "MANUAL_CONTROL" and msg.target == cfg.target_system:
                st.go_button.on_manual_control((msg.get_srcSystem(), msg.get_srcComponent()),
                                               msg.buttons)
            return
        st.last_vehicle_s = now  # any message from the vehicle feeds the link timer
        if kind == "HEARTBEAT" and msg.get_srcComponent() == cfg.target_component:
            if msg.type != mavlink.MAV_TYPE_SUBMARINE and not cfg.any_vehicle_type:
                st.wrong_type, st.wrong_type_s = int(msg.type), now
                if st.link_up:
                    self.records.bad_input(ContractError(
                        "vehicle heartbeat", f"type {msg.type}, not MAV_TYPE_SUBMARINE"),
                        topics.mavlink_in(kind))
                return
            st.last_heartbeat_s = now
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if st.want_armed and st.vehicle_armed and not armed:
                st.rearm_needed = True  # a vehicle failsafe disarmed it under us
                self.records.link("disarmed_by_vehicle", system_status=int(msg.system_status))
            st.vehicle_armed = armed
        elif kind == "COMMAND_ACK":
            st.acks.append(msg)
        elif kind == "ATTITUDE":
            st.attitude = (msg.roll, msg.pitch, msg.yaw)
        elif kind == "LOCAL_POSITION_NED":
            boot_ns = int(msg.time_boot_ms) * 1_000_000
            self.records.pose(topics.VEHICLE_POSE, now_ns, msg.x, msg.y, msg.z, *st.attitude,
                              now_ns, boot_ns)
            self.records.transforms(now_ns, msg.x, msg.y, st.attitude[2], boot_ns)

    def on_zenoh(self) -> None:
        zl, st = self.zenoh, self.state
        for _arrival, sample in zl.alive.take_all():
            alive = sample.kind == zenoh.SampleKind.PUT
            st.token_seen = st.token_seen or alive
            st.token_alive = alive
            self.records.link("token_" + ("put" if alive else "delete"),
                              key=str(sample.key_expr))
        for arrival, sample in zl.info.take_all():
            info = self._vehicle_json(topics.CAMERA_INFO, zenoh_keys.INFO, sample, arrival,
                                      check_info)
            if info is not None:
                self.records.calibration(info, arrival)
        for arrival, sample in zl.thrusters.take_all():
            self._vehicle_json(topics.SIM_THRUSTERS, zenoh_keys.THRUSTERS, sample, arrival,
                               check_thrusters)
        for arrival, sample in zl.states.take_all():
            pose = self._vehicle_json(topics.SIM_STATE, SimPose.WHAT, sample, arrival,
                                      check_state)
            if pose is not None:
                self.records.pose(topics.SIM_POSE, arrival, pose.x_m, pose.y_m, 0.0, 0.0, 0.0,
                                  pose.heading_rad, arrival, int(pose.sim_time_s * 1e9))
        self.on_frames_and_markers()

    def on_frames_and_markers(self) -> None:
        zl = self.zenoh
        # Markers are taken before frames: the emulator publishes a step's frames before its
        # marker, so every frame a marker vouches for is already in the frame ring. Taking
        # frames first would race with a frame landing between the two reads.
        steps = zl.steps.take_all()
        for arrival, sample in zl.frames.take_all():
            self.frames.on_sample(arrival, sample)
        for arrival, sample in steps:
            self.lockstep.on_sample(arrival, sample)

    def _vehicle_json(self, topic: str, what: str, sample: Any, arrival_ns: int,
                      check: Callable[[dict], Any]) -> Any:
        """Log a JSON sample from the vehicle as it came, if it passes ``check``; returns
        what ``check`` returns, or None when the sample was refused."""
        data = as_bytes(sample.payload)
        try:
            obj = decode_json_object(data, what)
            result = check(obj)
        except ContractError as exc:
            self.records.bad_input(exc, topic)
            return None
        self.records.vehicle_json(topic, data, obj, arrival_ns)
        return result if result is not None else obj
