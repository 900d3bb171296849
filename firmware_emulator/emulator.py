"""The emulator's main loop: one thread that owns the world, the clock and both links.

Nothing here blocks except ``select`` on the MAVLink sockets and a wake-up socket (Zenoh
queries and signals write to it), with a timeout set by the next deadline: a physics tick,
a camera capture, a delayed frame's release, a heartbeat, a failsafe timer, the 1 Hz
camera/info. Real time follows :class:`~firmware_emulator.clock.RealTimeClock`. In
``--lockstep`` nothing advances the world except a MANUAL_CONTROL from the ground station:
see :meth:`Emulator.manual_control`.

The rooms: :mod:`~firmware_emulator.transport` (links), :mod:`~firmware_emulator.dispatch`
and :mod:`~firmware_emulator.commands` (MAVLink in), :mod:`~firmware_emulator.telemetry`,
:mod:`~firmware_emulator.streams` and :mod:`~firmware_emulator.instruments` (MAVLink out),
:mod:`~firmware_emulator.parameters` and
:mod:`~firmware_emulator.param_store` (the parameter table), :mod:`~firmware_emulator.
vehicle_sim` (the world), :mod:`~firmware_emulator.camera` (frames),
:mod:`~firmware_emulator.clock`, :mod:`~firmware_emulator.zenoh_io`,
:mod:`~firmware_emulator.failsafe`, :mod:`~firmware_emulator.modes` and
:mod:`~firmware_emulator.health` (the emulator's own faults, counted and told). The rooms
that get the Emulator itself use only what :mod:`~firmware_emulator.host` declares.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass, field

from firmware_emulator import modes
from firmware_emulator.camera import CameraPipeline, camera_info
from firmware_emulator.clock import RealTimeClock
from firmware_emulator.dispatch import MavlinkVehicle
from firmware_emulator.failsafe import ArmingState, FailsafeConfig
from firmware_emulator.health import Health
from firmware_emulator.mismatch import Mismatch
from firmware_emulator.param_store import EmulatorParams
from firmware_emulator.parameters import ROWS, ParamTable, stream_rows
from firmware_emulator.queries import answer_queries
from firmware_emulator.renderer import RenderOptions
from firmware_emulator.streams import HEARTBEAT_INTERVAL_S
from firmware_emulator.vehicle_sim import VehicleSim
from firmware_emulator.video import VideoConfig, VideoOutputs
from firmware_emulator.zenoh_io import ZenohIO, ZenohOptions
from firmware_emulator.zenoh_mavlink import ZenohMavlinkLink
from garbi_hil.contract.messages import ResetRequest, StepMarker
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import integration_problems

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
    blueos: bool = False
    """Also serve MAVLink on BlueOS's Zenoh keys (``firmware_emulator.zenoh_mavlink``)."""
    video: VideoConfig = field(default_factory=VideoConfig)
    """The camera as H.264 too (Zenoh ``video/<name>/stream``, RTP): off by default."""
    video_uri: str = "udp://127.0.0.1:5600"
    """The RTP H.264 stream the camera component (compid 100) announces."""


class Emulator:
    def __init__(self, config: EmulatorConfig):
        self.config = config
        self.lockstep = config.lockstep
        self.keys = VehicleKeys(config.vehicle_id)
        self.sim = VehicleSim(config.params, config.mismatch, config.seed)
        problems = integration_problems(self.sim.params.vehicle)
        if problems:
            raise ValueError(f"the simulated vehicle model is not stable: {problems[0]}")
        self.arming = ArmingState(config.failsafe)
        self.mode = modes.MODES[modes.MANUAL]
        self.health = Health(statustext=self._statustext)
        self.camera = CameraPipeline(self.sim, config.render, config.seed, self._put_image)
        self.params = ParamTable(ROWS + stream_rows(len(config.mavlink)), EmulatorParams(self))
        self.pilot_cmd = (0.0, 0.0)
        self.resets_refused = 0
        self.live = None
        """The ground-truth live view (``firmware_emulator.live_view``), with --foxglove."""
        self._stop = False
        self._loop: dict | None = None
        self._boot_ns = time.monotonic_ns()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.mavlink = None
        self.zenoh = None
        self.video: VideoOutputs | None = None
        try:
            # the camera component announces the RTP stream the emulator really sends, if any
            self.mavlink = MavlinkVehicle(self, config.mavlink, config.sysid, config.compid,
                                          config.gcs_sysid, config.signing_key, self.health,
                                          lockstep=config.lockstep,
                                          video_uri=config.video.rtp_url or config.video_uri)
            self.zenoh = ZenohIO(self.keys, config.zenoh, self.wake)
            if config.blueos:
                self.mavlink.add_link(lambda link_id, verifier: ZenohMavlinkLink(
                    self.zenoh.session, link_id, config.sysid, config.compid, verifier,
                    self.health.log))
            if config.video.enabled:
                self.video = VideoOutputs(config.video, self.sim.nominal.camera,
                                          self.zenoh.session, config.seed)
                self.camera.video = self.video.frame
                if self.video.rtsp is not None and config.video.rtp_url is None:
                    # the camera component points at the RTSP server, as BlueOS's does
                    self.mavlink.telemetry.settings.video_uri = self.video.rtsp.url
        except BaseException:
            self.close()
            raise
        self.clock = RealTimeClock(config.speed, self.sim.time_us)

    # ================================================================ control API
    def wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass  # buffer full: the loop is awake anyway

    def request_stop(self) -> None:
        self._stop = True
        self.wake()

    def uptime_ns(self) -> int:
        return time.monotonic_ns() - self._boot_ns

    def gcs_heartbeat(self, now_s: float) -> None:
        self._events(self.arming.on_gcs_heartbeat(now_s))

    def arm(self, now_s: float, force: bool = False) -> tuple[bool, str]:
        was = self.arming.armed
        ok, reason = self.arming.arm(now_s, force)
        if ok and not was:
            self.pilot_cmd = (0.0, 0.0)
            self._statustext(6, "Arming motors")
        return ok, reason

    def disarm(self, reason: str) -> None:
        was = self.arming.armed
        self.arming.disarm()
        self.pilot_cmd = (0.0, 0.0)
        self._events(self.arming.clear_fault())
        if was:
            self._statustext(6, reason)

    def set_mode(self, number) -> tuple[bool, str]:
        mode, reason = modes.check(number)
        if mode is None:
            return False, reason
        self.mode = mode
        return True, ""

    def manual_control(self, surge: float, yaw: float, now_s: float) -> None:
        """A valid MANUAL_CONTROL from the ground station (already clamped to [-1, 1])."""
        self.pilot_override(surge, yaw, now_s)
        if self.lockstep:
            self.sim.latch(*self._next_command())
            captures = self.sim.captures_until(self.sim.time_us + self.sim.period_us)
            self._step()
            for cap in captures:
                self.camera.publish(cap)
            self.camera.release(self.sim.time_us)
            self._after_step()
            self.zenoh.put_bytes(self.zenoh.pub_step, self._step_marker().to_bytes())

    def pilot_override(self, surge: float | None, yaw: float | None, now_s: float) -> None:
        """Pilot input from the GCS (MANUAL_CONTROL or RC override); None leaves an axis
        as it is. It feeds the pilot-input failsafe."""
        self._events(self.arming.on_pilot_input(now_s))
        if not self.arming.armed:
            self.pilot_cmd = (0.0, 0.0)
            return
        old = self.pilot_cmd
        self.pilot_cmd = (old[0] if surge is None else surge, old[1] if yaw is None else yaw)

    def _next_command(self) -> tuple[float, float]:
        if self.arming.thrust_enabled and self.mode.thrusters == modes.PILOT:
            return self.pilot_cmd
        return 0.0, 0.0

    def _step(self) -> None:
        if not self.sim.step():
            self.pilot_cmd = (0.0, 0.0)
            self.health.physics_fault(self.sim.fault)
            self._events(self.arming.set_fault(self.sim.fault))

    def _events(self, events) -> None:
        for e in events:
            self._statustext(e.severity, e.text)

    def _statustext(self, severity: int, text: str) -> None:
        if self.mavlink is not None:
            self.mavlink.statustext(severity, text)

    # ================================================================ publishing
    def _put_image(self, jpeg: bytes, attachment: bytes) -> None:
        self.zenoh.put_image(jpeg, attachment)
        if self.live is not None:
            self.live.frame(jpeg, attachment)

    def _put_state(self, state: dict) -> None:
        self.zenoh.put_json(self.zenoh.pub_state, state)
        if self.live is not None:
            self.live.state(state)

    def state_message(self) -> dict:
        truth = self.sim.truth()
        truth["armed"] = self.arming.armed
        truth["status"] = self.arming.status
        truth["wall_time_ns"] = time.time_ns()
        return truth

    def _step_marker(self) -> StepMarker:
        # frame_seq lets a subscriber wait for the frames this marker follows: Zenoh keeps
        # the order on the wire, but callbacks of different subscribers may run in any order.
        return StepMarker(step=self.sim.step_count, sim_time_s=self.sim.time_s,
                          reset_count=self.sim.reset_count,
                          frame_seq=self.camera.last_frame_seq)

    def _after_step(self) -> None:
        self.zenoh.put_json(self.zenoh.pub_thrusters, self.sim.thrusters(self.arming.armed))
        self._put_state(self.state_message())
        self.mavlink.telemetry.send_due(self.sim.time_us)

    # ================================================================ resets
    def reset(self, request: ResetRequest) -> dict:
        """Start a new episode as a parsed ``sim/reset`` request asks (docs/interfaces.md)."""
        self.sim.reset(request)
        self._events(self.arming.clear_fault())
        self.pilot_cmd = (0.0, 0.0)
        self.camera.clear()
        if not self.lockstep:
            self.clock.anchor(time.monotonic(), self.sim.time_us)
        for cap in self.sim.captures_until(self.sim.time_us):
            self.camera.publish(cap, immediate=True)
        state = self.state_message()
        self._put_state(state)
        if self.lockstep:
            self.zenoh.put_bytes(self.zenoh.pub_step, self._step_marker().to_bytes())
        return state

    # ================================================================ clock
    def _next_sim_event_us(self) -> int:
        t = min(self.sim.time_us + self.sim.period_us, self.sim.next_capture_us())
        release = self.camera.next_release_us()
        return t if release is None else min(t, release)

    def _advance_clock(self) -> None:
        """Run every simulated event whose wall-clock deadline has passed."""
        sim = self.sim
        while not self._stop:
            t_tick = sim.time_us + sim.period_us
            t_frame = sim.next_capture_us()
            release = self.camera.next_release_us()
            t_release = release if release is not None else t_tick + 1
            t_next = min(t_tick, t_frame, t_release)
            now = time.monotonic()
            due = self.clock.due(t_next, now)
            if due is None:
                return
            if t_release == t_next:
                self.camera.release(t_next)
            elif t_frame < t_tick:
                for cap in sim.captures_until(t_frame):
                    self.camera.publish(cap)
            else:  # a tick first when a capture falls on it: the capture sees the same state
                self.clock.record_tick(now - due)
                self._step()
                self._after_step()
                sim.latch(*self._next_command())

    def _guarded(self, where: str, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - our bug: count, tell, keep the vehicle up
            self.health.internal_error(where, exc)

    # ================================================================ main loop
    def run(self, duration_s: float | None = None) -> None:
        """Serve until :meth:`request_stop` (or for ``duration_s`` of wall time; a later
        call goes on where this one stopped)."""
        end = None if duration_s is None else time.monotonic() + duration_s
        if self._loop is None:
            self._start()
        loop, links = self._loop, self.mavlink.links
        while not self._stop:
            now = time.monotonic()
            if end is not None and now >= end:
                return
            deadline = min(loop["heartbeat"], loop["info"], end if end is not None else now + 1)
            fs_deadline = self.arming.next_deadline_s()
            if fs_deadline is not None:
                deadline = min(deadline, fs_deadline + 1e-4)
            if not self.lockstep:
                deadline = min(deadline, self.clock.wall_of(self._next_sim_event_us()))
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
                    self._guarded("reading MAVLink", self.mavlink.handle_readable, link, now)
            answer_queries(self, self.zenoh.pending_queries(), self.health)
            now = time.monotonic()
            for link in links:
                link.housekeeping(now)
            self._events(self.arming.update(now))
            if not self.arming.armed and self.pilot_cmd != (0.0, 0.0):
                self.pilot_cmd = (0.0, 0.0)
            shown = (self.arming.armed, self.arming.status, self.mode.number)
            if now >= loop["heartbeat"] or shown != loop["shown"]:  # a change is told at once
                self._guarded("sending HEARTBEAT", self.mavlink.send_heartbeat)
                loop["shown"] = shown
                if now >= loop["heartbeat"]:
                    loop["heartbeat"] = max(loop["heartbeat"] + HEARTBEAT_INTERVAL_S, now)
            if now >= loop["info"]:
                self._guarded(f"publishing {self.keys.info}", self.zenoh.put_json,
                              self.zenoh.pub_info, camera_info(self.sim, self.keys))
                loop["info"] = max(loop["info"] + INFO_INTERVAL_S, now)
            if not self.lockstep:
                self._guarded("advancing the clock", self._advance_clock)

    def _start(self) -> None:
        now = time.monotonic()
        self.clock.anchor(now, self.sim.time_us)
        for cap in self.sim.captures_until(self.sim.time_us):
            self.camera.publish(cap, immediate=True)
        self._put_state(self.state_message())
        if self.lockstep:
            self.zenoh.put_bytes(self.zenoh.pub_step, self._step_marker().to_bytes())
        self._loop = {"heartbeat": now, "info": now, "shown": None}

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except OSError:
            pass

    def stats(self) -> dict:
        links = [vars(link.counters) for link in self.mavlink.links] if self.mavlink else []
        return {"steps": self.sim.step_count, "sim_time_s": self.sim.time_s,
                "frames_published": self.camera.frames_published,
                "frames_dropped": self.camera.frames_dropped,
                "overruns": self.clock.overruns,
                "tick_lateness_ms": self.clock.lateness_stats(),
                "resets_refused": self.resets_refused, "mode": self.mode.name,
                **self.health.stats(), "links": links,
                **({"video": self.video.stats()} if self.video is not None else {})}

    def close(self) -> None:
        if self.video is not None:
            self.video.close()
            self.video = None
        if self.zenoh is not None:
            for link in self.mavlink.links if self.mavlink is not None else ():
                if isinstance(link, ZenohMavlinkLink):
                    link.undeclare()  # while the session is open; the link closes after
            self.zenoh.close()
            self.zenoh = None
        if self.mavlink is not None:
            self.mavlink.close()
        for s in (self._wake_r, self._wake_w):
            s.close()
