"""The emulator's main loop: one thread that owns the world, the clock and both links.

Nothing here blocks except ``select`` on the MAVLink sockets and a wake-up socket (Zenoh
queries and signals write to it), with a timeout set by the next deadline: a physics tick,
a camera capture, a delayed frame's release, a heartbeat, a failsafe timer, the 1 Hz
camera/info. Deadlines are absolute (``anchor + sim_time / speed``), so the schedule does
not drift however long each iteration takes; a loop that falls more than
``MAX_LAG_S`` behind (a suspended process) re-anchors instead of bursting.

In ``--lockstep`` nothing advances the world except a MANUAL_CONTROL from the ground
station: see :meth:`Emulator.manual_control`.
"""

from __future__ import annotations

import json
import math
import select
import socket
import time
from collections import deque
from dataclasses import dataclass, field, replace

from firmware_emulator.failsafe import ArmingState, FailsafeConfig
from firmware_emulator.mavlink_vehicle import HEARTBEAT_INTERVAL_S, MavlinkVehicle
from firmware_emulator.mismatch import Mismatch
from firmware_emulator.params_table import ParamDef, ParamTable
from firmware_emulator.renderer import Renderer, RenderOptions
from firmware_emulator.vehicle_sim import US, Capture, VehicleSim
from firmware_emulator.zenoh_io import ZenohIO, ZenohOptions
from garbi_hil.core import task as task_rules
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.sim import LegacyUniforms
from garbi_hil.core.vehicle import VehicleState

MAX_LAG_S = 0.5
"""Behind the schedule by more than this, the real-time clock re-anchors to now."""
INFO_INTERVAL_S = 1.0


@dataclass
class EmulatorConfig:
    mavlink: list[str] = field(default_factory=lambda: ["udpout:127.0.0.1:14550"])
    sysid: int = 1
    compid: int = 1
    gcs_sysid: int = 255
    signing_key: bytes | None = None
    vehicle_id: str = "garbi"
    zenoh: ZenohOptions = field(default_factory=lambda: ZenohOptions(
        listen=["tcp/127.0.0.1:7447"]))
    seed: int = 0
    lockstep: bool = False
    speed: float = 1.0
    mismatch: Mismatch = field(default_factory=Mismatch)
    render: RenderOptions = field(default_factory=RenderOptions)
    params: GarbiParams = field(default_factory=GarbiParams)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)


class Emulator:
    def __init__(self, config: EmulatorConfig):
        self.config = config
        self.lockstep = config.lockstep
        self.speed = config.speed
        self.sim = VehicleSim(config.params, config.mismatch, config.seed)
        self.arming = ArmingState(config.failsafe)
        self.render_options = config.render
        self.renderer = self._make_renderer()
        self.zenoh_prefix = f"garbi/{config.vehicle_id}/"
        self.params = ParamTable(self._param_defs())
        self.pilot_cmd = (0.0, 0.0)
        self.pending: deque[tuple[int, bytes, dict]] = deque()
        self.frames_published = 0
        self.last_frame_seq = -1
        self.frames_dropped = 0
        self.tick_lateness_s: deque[float] = deque(maxlen=200_000)
        self.overruns = 0
        self._stop = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.mavlink = None
        self.zenoh = None
        try:
            self.mavlink = MavlinkVehicle(self, config.mavlink, config.sysid, config.compid,
                                          config.gcs_sysid, config.signing_key)
            self.zenoh = ZenohIO(config.vehicle_id, config.zenoh, self.wake)
        except BaseException:
            self.close()
            raise
        self._anchor_wall = time.monotonic()
        self._anchor_sim_us = self.sim.time_us

    # ================================================================ set-up
    def _make_renderer(self) -> Renderer:
        o = self.render_options
        extra = self.sim.mismatch.camera_noise_std
        options = replace(o, noise_std=math.hypot(o.noise_std, extra)) if extra else o
        return Renderer(self.sim.nominal.camera, self.sim.nominal.task, options,
                        self.config.seed)

    def _param_defs(self) -> list[ParamDef]:
        fs = self.arming.config
        cam, task = self.sim.nominal.camera, self.sim.nominal.task

        def fs_setter(attr, cast=float):
            return lambda v: setattr(fs, attr, cast(v))

        def vehicle(attr, name, lo, hi, doc, read_only=False):
            def get():
                return getattr(self.sim.params.vehicle, attr)

            def put(v):
                self.sim.params = self.sim.params.replace(
                    vehicle=replace(self.sim.params.vehicle, **{attr: v}))
            return ParamDef(name, get, None if read_only else put, lo, hi, doc=doc)

        def render(attr, name, lo, hi, doc):
            def put(v):
                self.render_options = replace(self.render_options, **{attr: v})
                self.renderer = self._make_renderer()
            return ParamDef(name, lambda: getattr(self.render_options, attr), put, lo, hi,
                            doc=doc)

        def set_drop(v):
            self.sim.mismatch = replace(self.sim.mismatch, frame_drop_prob=v)

        def set_gcs(v):
            if self.mavlink is not None:
                self.mavlink.gcs_sysid = int(v)

        def read_only(name, value, integer=False, doc=""):
            return ParamDef(name, lambda: value, None, integer=integer, doc=doc)

        return [
            ParamDef("FS_PILOT_INPUT", lambda: fs.pilot_action, fs_setter("pilot_action", int),
                     0, 2, True, "pilot-input failsafe: 0 off, 1 thrusters neutral, 2 disarm"),
            ParamDef("FS_PILOT_TIMEOUT", lambda: fs.pilot_timeout_s,
                     fs_setter("pilot_timeout_s"), 0.1, 60.0, doc="pilot-input timeout [s]"),
            ParamDef("FS_GCS_ENABLE", lambda: fs.gcs_action, fs_setter("gcs_action", int),
                     0, 2, True, "GCS failsafe: 0 off, 1 warn, 2 disarm"),
            ParamDef("FS_GCS_TIMEOUT", lambda: fs.gcs_timeout_s, fs_setter("gcs_timeout_s"),
                     0.5, 120.0, doc="GCS heartbeat timeout [s]"),
            ParamDef("SYSID_MYGCS", lambda: self.mavlink.gcs_sysid if self.mavlink else
                     self.config.gcs_sysid, set_gcs, 1, 255, True,
                     "system id whose HEARTBEAT and MANUAL_CONTROL count"),
            vehicle("surge_mass_kg", "SIM_SURGE_MASS", 1.0, 1e4, "m + m_a [kg]"),
            vehicle("surge_linear_drag", "SIM_SURGE_KL", 0.0, 1e4, "K_l [N s/m]"),
            vehicle("surge_quadratic_drag", "SIM_SURGE_KQ", 0.0, 1e4, "K_q [N s^2/m^2]"),
            vehicle("yaw_inertia", "SIM_YAW_INERTIA", 0.1, 1e4, "I + I_a [kg m^2]"),
            vehicle("yaw_linear_drag", "SIM_YAW_NL", 0.0, 1e4, "N_l [N m s]"),
            vehicle("yaw_quadratic_drag", "SIM_YAW_NQ", 0.0, 1e4, "N_q [N m s^2]"),
            vehicle("thruster_max_force_n", "SIM_THR_MAX_N", 0.0, 1e4, "thruster saturation [N]"),
            vehicle("thruster_lever_arm_m", "SIM_THR_ARM_M", 0.0, 10.0, "lever arm [m]"),
            vehicle("thruster_time_constant_s", "SIM_THR_TAU_S", 0.01, 10.0,
                    "thruster lag [s]"),
            vehicle("thruster_dead_band", "SIM_THR_DBAND", 0.0, 1.0, "dead band [fraction]"),
            vehicle("substep_s", "SIM_SUBSTEP_S", 0.0, 1.0, "integration sub-step [s]",
                    read_only=True),
            read_only("CAM_HFOV_DEG", cam.horizontal_fov_deg),
            read_only("CAM_VFOV_DEG", cam.vertical_fov_deg),
            read_only("CAM_RATE_HZ", cam.frame_rate_hz),
            read_only("CAM_WIDTH", cam.image_width_px, True),
            read_only("CAM_HEIGHT", cam.image_height_px, True),
            read_only("CAM_OFFSET_M", cam.forward_offset_m),
            read_only("TGT_DIAM_M", task.target_diameter_m),
            render("noise_std", "CAM_NOISE", 0.0, 128.0, "sensor noise [grey levels]"),
            render("blur_sigma_px", "CAM_BLUR", 0.0, 20.0, "blur sigma [px]"),
            render("turbidity_per_m", "CAM_TURBIDITY", 0.0, 10.0, "contrast loss [1/m]"),
            render("light_gain", "CAM_LIGHT", 0.0, 4.0, "illumination gain"),
            ParamDef("CAM_DROP_PROB", lambda: self.sim.mismatch.frame_drop_prob, set_drop,
                     0.0, 1.0, doc="frame drop probability"),
        ]

    def set_param(self, name: str, value: float) -> tuple[int | None, str]:
        return self.params.set(name, value)

    # ================================================================ control API
    def wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass  # buffer full: the loop is awake anyway

    def request_stop(self) -> None:
        self._stop = True
        self.wake()

    def gcs_heartbeat(self, now_s: float) -> None:
        self._events(self.arming.on_gcs_heartbeat(now_s))

    def arm(self, now_s: float) -> tuple[bool, str]:
        was = self.arming.armed
        ok, reason = self.arming.arm(now_s)
        if ok and not was:
            self.pilot_cmd = (0.0, 0.0)
            self.mavlink.statustext(6, "Arming motors")
        return ok, reason

    def disarm(self, reason: str) -> None:
        was = self.arming.armed
        self.arming.disarm()
        self.pilot_cmd = (0.0, 0.0)
        if was:
            self.mavlink.statustext(6, reason)

    def manual_control(self, surge: float, yaw: float, now_s: float) -> None:
        """A valid MANUAL_CONTROL from the ground station (already clamped to [-1, 1])."""
        self._events(self.arming.on_pilot_input(now_s))
        self.pilot_cmd = (surge, yaw) if self.arming.armed else (0.0, 0.0)
        if self.lockstep:
            self.sim.latch(*self._next_command())
            captures = self.sim.captures_until(self.sim.time_us + self.sim.period_us)
            self.sim.step()
            for cap in captures:
                self._publish_capture(cap)
            self._release_pending(self.sim.time_us)
            self._after_step()
            self.zenoh.put_json(self.zenoh.pub_step, self._step_marker())

    def _next_command(self) -> tuple[float, float]:
        return self.pilot_cmd if self.arming.thrust_enabled else (0.0, 0.0)

    def _events(self, events) -> None:
        for e in events:
            self.mavlink.statustext(e.severity, e.text)

    # ================================================================ publishing
    def _publish_capture(self, cap: Capture, immediate: bool = False) -> None:
        if cap.dropped and not immediate:
            self.frames_dropped += 1
            return
        jpeg = self.renderer.render_jpeg(cap.vehicle, cap.target_xy)
        cam = self.sim.nominal.camera
        attachment = {"seq": cap.seq, "sim_time_s": cap.time_us / US,
                      "wall_time_ns": time.time_ns(), "reset_count": cap.reset_count,
                      "width": cam.image_width_px, "height": cam.image_height_px}
        latency_us = int(round(self.sim.mismatch.camera_latency_s * US))
        if latency_us > 0 and not immediate:
            self.pending.append((cap.time_us + latency_us, jpeg, attachment))
        else:
            self._put_image(jpeg, attachment)

    def _release_pending(self, up_to_us: int) -> None:
        while self.pending and self.pending[0][0] <= up_to_us:
            _, jpeg, attachment = self.pending.popleft()
            self._put_image(jpeg, attachment)

    def _put_image(self, jpeg: bytes, attachment: dict) -> None:
        self.zenoh.put_image(jpeg, attachment)
        self.frames_published += 1
        self.last_frame_seq = attachment["seq"]

    def state_message(self) -> dict:
        truth = self.sim.truth()
        truth["armed"] = self.arming.armed
        truth["status"] = self.arming.status
        truth["wall_time_ns"] = time.time_ns()
        return truth

    def _step_marker(self) -> dict:
        # frame_seq lets a subscriber wait for the frames this marker follows: Zenoh keeps
        # the order on the wire, but callbacks of different subscribers may run in any order.
        return {"step": self.sim.step_count, "sim_time_s": self.sim.time_s,
                "reset_count": self.sim.reset_count, "frame_seq": self.last_frame_seq}

    def _after_step(self) -> None:
        self.zenoh.put_json(self.zenoh.pub_thrusters, self.sim.thrusters(self.arming.armed))
        self.zenoh.put_json(self.zenoh.pub_state, self.state_message())
        self.mavlink.telemetry(self.sim.time_us)

    def camera_info(self) -> dict:
        cam, task = self.sim.nominal.camera, self.sim.nominal.task
        f = cam.focal_length_px
        return {"width": cam.image_width_px, "height": cam.image_height_px, "fx": f, "fy": f,
                "cx": cam.image_width_px / 2.0, "cy": cam.image_height_px / 2.0,
                "hfov_deg": cam.horizontal_fov_deg,
                "vfov_deg": math.degrees(2.0 * math.atan(cam.image_height_px / 2.0 / f)),
                "rate_hz": cam.frame_rate_hz, "format": "jpeg",
                "key": self.zenoh_prefix + "camera/image",
                "target_diameter_m": task.target_diameter_m}

    # ================================================================ resets
    def reset(self, request: dict) -> dict:
        """Start a new episode as ``request`` asks (see docs/interfaces.md, ``sim/reset``);
        raises ValueError on a bad request without changing anything."""
        if not isinstance(request, dict):
            raise ValueError("reset request must be a JSON object")
        unknown = set(request) - {"seed", "target", "robot"}
        if unknown:
            raise ValueError(f"unknown reset fields {sorted(unknown)}")
        robot = _parse_robot(request.get("robot"))
        if "target" in request:
            if "seed" in request:
                raise ValueError("give either seed or target, not both")
            target = _parse_target(request["target"], robot, self.sim.nominal)
        else:
            if "seed" in request:
                seed = request["seed"]
                if isinstance(seed, bool) or not isinstance(seed, int) or not (
                        0 <= seed < 2**32):
                    raise ValueError("seed must be an integer in [0, 2**32)")
                source = LegacyUniforms(seed)
                u1, u2 = source.uniform(), source.uniform()
            else:
                u1 = float(self.sim._reset_rng.random_sample())
                u2 = float(self.sim._reset_rng.random_sample())
            _, rel = task_rules.reset_from_uniforms(u1, u2, self.sim.nominal)
            c, s = math.cos(robot.heading_rad), math.sin(robot.heading_rad)
            target = (robot.x_m + c * rel[0] - s * rel[1], robot.y_m + s * rel[0] + c * rel[1])
        self.sim.place(robot, target)
        self.pilot_cmd = (0.0, 0.0)
        self.pending.clear()
        if not self.lockstep:
            self._anchor(time.monotonic(), self.sim.time_us)
        for cap in self.sim.captures_until(self.sim.time_us):
            self._publish_capture(cap, immediate=True)
        state = self.state_message()
        self.zenoh.put_json(self.zenoh.pub_state, state)
        if self.lockstep:
            self.zenoh.put_json(self.zenoh.pub_step, self._step_marker())
        return state

    def _answer_queries(self) -> None:
        for kind, query in self.zenoh.pending_queries():
            try:
                if kind == "camera/info":
                    query.reply(query.key_expr, json.dumps(self.camera_info()).encode())
                else:
                    try:
                        payload = query.payload
                        raw = payload.to_bytes() if payload is not None else b""
                        request = json.loads(raw) if raw.strip() else {}
                        state = self.reset(request)
                    except (ValueError, UnicodeDecodeError) as exc:
                        query.reply_err(json.dumps({"error": str(exc)}).encode())
                    else:
                        query.reply(query.key_expr, json.dumps(state).encode())
            except Exception:  # noqa: BLE001 - the asker may be gone; never stop the vehicle
                pass
            finally:
                try:
                    query.drop()
                except Exception:  # noqa: BLE001
                    pass

    # ================================================================ clock
    def _anchor(self, wall_s: float, sim_us: int) -> None:
        self._anchor_wall, self._anchor_sim_us = wall_s, sim_us

    def wall_of(self, sim_us: int) -> float:
        return self._anchor_wall + (sim_us - self._anchor_sim_us) / US / self.speed

    def _next_sim_event_us(self) -> int:
        t = min(self.sim.time_us + self.sim.period_us, self.sim.next_capture_us())
        if self.pending:
            t = min(t, self.pending[0][0])
        return t

    def _advance_clock(self) -> None:
        """Run every simulated event whose wall-clock deadline has passed."""
        while not self._stop:
            t_tick = self.sim.time_us + self.sim.period_us
            t_frame = self.sim.next_capture_us()
            t_release = self.pending[0][0] if self.pending else t_tick + 1
            t_next = min(t_tick, t_frame, t_release)
            now = time.monotonic()
            due = self.wall_of(t_next)
            if due > now:
                return
            if now - due > MAX_LAG_S:
                self.overruns += 1
                self._anchor(now, t_next)
                due = now
            if t_release == t_next:
                self._release_pending(t_next)
            elif t_frame < t_tick:
                for cap in self.sim.captures_until(t_frame):
                    self._publish_capture(cap)
            else:  # a tick first when a capture falls on it: the capture sees the same state
                self.tick_lateness_s.append(now - due)
                self.sim.step()
                self._after_step()
                self.sim.latch(*self._next_command())

    # ================================================================ main loop
    def run(self) -> None:
        self._anchor(time.monotonic(), self.sim.time_us)
        for cap in self.sim.captures_until(self.sim.time_us):
            self._publish_capture(cap, immediate=True)
        self.zenoh.put_json(self.zenoh.pub_state, self.state_message())
        if self.lockstep:
            self.zenoh.put_json(self.zenoh.pub_step, self._step_marker())
        next_heartbeat = next_info = time.monotonic()
        last_shown = (self.arming.armed, self.arming.status)
        links = self.mavlink.links
        while not self._stop:
            now = time.monotonic()
            deadline = min(next_heartbeat, next_info)
            fs_deadline = self.arming.next_deadline_s()
            if fs_deadline is not None:
                deadline = min(deadline, fs_deadline + 1e-4)
            if not self.lockstep:
                deadline = min(deadline, self.wall_of(self._next_sim_event_us()))
            fds = {self._wake_r.fileno(): None}
            for link in links:
                fd = link.fileno()
                if fd is not None:
                    fds[fd] = link
            try:
                readable, _, _ = select.select(list(fds), [], [], max(0.0, deadline - now))
            except InterruptedError:
                continue
            now = time.monotonic()
            for fd in readable:
                link = fds[fd]
                if link is None:
                    self._drain_wake()
                else:
                    self.mavlink.handle_readable(link, now)
            self._answer_queries()
            now = time.monotonic()
            self._events(self.arming.update(now))
            if not self.arming.armed and self.pilot_cmd != (0.0, 0.0):
                self.pilot_cmd = (0.0, 0.0)
            shown = (self.arming.armed, self.arming.status)
            if now >= next_heartbeat or shown != last_shown:  # a change is told at once
                self.mavlink.send_heartbeat()
                last_shown = shown
                if now >= next_heartbeat:
                    next_heartbeat = max(next_heartbeat + HEARTBEAT_INTERVAL_S, now)
            if now >= next_info:
                self.zenoh.put_json(self.zenoh.pub_info, self.camera_info())
                next_info = max(next_info + INFO_INTERVAL_S, now)
            if not self.lockstep:
                self._advance_clock()

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def stats(self) -> dict:
        lateness = sorted(self.tick_lateness_s)

        def pct(q):
            if not lateness:
                return None
            return lateness[min(len(lateness) - 1, int(q * len(lateness)))] * 1e3

        counters = [vars(link.counters) for link in self.mavlink.links] if self.mavlink else []
        return {"steps": self.sim.step_count, "sim_time_s": self.sim.time_s,
                "frames_published": self.frames_published,
                "frames_dropped": self.frames_dropped, "overruns": self.overruns,
                "tick_lateness_ms": {"n": len(lateness), "p50": pct(0.5), "p99": pct(0.99),
                                     "max": lateness[-1] * 1e3 if lateness else None},
                "links": counters}

    def close(self) -> None:
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self.mavlink is not None:
            self.mavlink.close()
        for s in (self._wake_r, self._wake_w):
            s.close()


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number")
    return float(value)


def _parse_robot(data) -> VehicleState:
    if data is None:
        return VehicleState()
    if not isinstance(data, dict):
        raise ValueError("robot must be a JSON object")
    allowed = {"x_m", "y_m", "heading_rad", "heading_deg", "surge_mps", "yaw_rate_rps"}
    unknown = set(data) - allowed
    if unknown:
        raise ValueError(f"unknown robot fields {sorted(unknown)}")
    if "heading_rad" in data and "heading_deg" in data:
        raise ValueError("give heading_rad or heading_deg, not both")
    heading = (math.radians(_number(data["heading_deg"], "heading_deg"))
               if "heading_deg" in data else _number(data.get("heading_rad", 0.0), "heading_rad"))
    return VehicleState(x_m=_number(data.get("x_m", 0.0), "x_m"),
                        y_m=_number(data.get("y_m", 0.0), "y_m"),
                        heading_rad=heading,
                        surge_mps=_number(data.get("surge_mps", 0.0), "surge_mps"),
                        yaw_rate_rps=_number(data.get("yaw_rate_rps", 0.0), "yaw_rate_rps"))


def _parse_target(data, robot: VehicleState, params: GarbiParams) -> tuple[float, float]:
    if not isinstance(data, dict):
        raise ValueError("target must be a JSON object")
    keys = set(data)
    if keys <= {"x_m", "y_m"} and keys:
        return _number(data.get("x_m", 0.0), "x_m"), _number(data.get("y_m", 0.0), "y_m")
    polar_keys = {"bearing_deg", "bearing_rad", "distance_m"}
    if keys <= polar_keys and "distance_m" in keys and len(keys & {"bearing_deg",
                                                                    "bearing_rad"}) == 1:
        distance = _number(data["distance_m"], "distance_m")
        if distance <= 0.0:
            raise ValueError("distance_m must be positive")
        bearing = (math.radians(_number(data["bearing_deg"], "bearing_deg"))
                   if "bearing_deg" in data else _number(data["bearing_rad"], "bearing_rad"))
        return task_rules.target_from_polar(robot, bearing, distance, params)
    raise ValueError("target needs {x_m, y_m} or {bearing_deg (or bearing_rad), distance_m}")
