"""The onboard agent: perception -> policy -> MANUAL_CONTROL, online learning, dive log.

One thread does everything, in this order, which is what makes it easy to reason about:

    pump():   select() on the MAVLink socket and the Zenoh wake-up pipe, then drain
              MAVLink (log every message, track heartbeat, ACKs and pose) and the Zenoh
              rings (decode + detect every frame as it arrives, log ground truth, collect
              lockstep markers, watch the liveliness token); send the 1 Hz GCS heartbeat;
              close the log chunk on its timer; notice a lost vehicle.
    act():    observation -> policy -> action -> MANUAL_CONTROL sent; then log the step.
    settle(): after the control period (real time) or the next sim/step marker (lockstep):
              reward, success and time-out from the agent's own perception; OLPOMDP update.

Everything model- or task-related is a call into ``garbi_hil.core``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from garbi_hil import perception
from garbi_hil.agent import link as links
from garbi_hil.agent.config import AgentConfig
from garbi_hil.core import olpomdp
from garbi_hil.core import policy as mlp
from garbi_hil.core import task as task_rules
from garbi_hil.core.params import GarbiParams
from garbi_hil.dive_log import DiveLogWriter
from garbi_hil.policy_file import Policy, load_policy, save_policy, shipped_policy_path
from garbi_hil.provenance import code_version, environment

EVENT_NAMES = {task_rules.EVENT_SUCCESS: "success", task_rules.EVENT_EDGE: "edge",
               task_rules.EVENT_STEP: "step", task_rules.EVENT_LOST: "lost"}
MARKER_TIMEOUT_S = 1.0
"""Lockstep: resend the command if no sim/step marker follows it within this long."""
FRAME_WAIT_S = 0.25
"""Lockstep: how long a marker waits for the frame it names before the step goes on."""
RESET_TIMEOUT_S = 3.0
"""How long to wait for the sim/reset reply and the new episode's first frame."""
NEUTRAL = (0.0, 0.0)


def learner_settings(cfg: AgentConfig, policy_metadata: dict) -> olpomdp.OlpomdpConfig:
    """OLPOMDP settings for --learn: each option the user gave, else what a checkpoint or the
    policy's training recorded (so online learning continues the set-up that made the
    policy), else the paper's values."""
    checkpoint = policy_metadata.get("checkpoint")
    training = policy_metadata.get("training")
    recorded: dict[str, Any] = {}
    if isinstance(training, dict):
        if isinstance(training.get("learner"), dict):
            recorded.update(training["learner"])
        if training.get("chosen_beta") is not None:
            recorded["beta"] = training["chosen_beta"]
    if isinstance(checkpoint, dict) and isinstance(checkpoint.get("learner"), dict):
        recorded.update(checkpoint["learner"])
    paper = olpomdp.OlpomdpConfig()

    def pick(given, key):
        return given if given is not None else recorded.get(key, getattr(paper, key))

    return olpomdp.OlpomdpConfig(
        alpha=float(pick(cfg.alpha, "alpha")), beta=float(pick(cfg.beta, "beta")),
        reset_trace_each_episode=bool(pick(cfg.reset_trace, "reset_trace_each_episode")),
        entropy_weight=float(pick(cfg.entropy, "entropy_weight")))


class StartupError(Exception):
    """Bad configuration or policy: exit code 2."""


class LinkDown(Exception):
    """The link never came up: exit code 3."""


class VehicleLost(Exception):
    """Heartbeat silence or liveliness token gone, in the middle of a dive."""


class Stop(Exception):
    """SIGINT/SIGTERM, or the --duration is over."""


@dataclass
class Frame:
    seq: int
    sim_time_s: float
    capture_ns: int
    arrival_ns: int
    reset_count: int
    detection: perception.Detection


@dataclass
class Pending:
    """A command that was sent and whose outcome is not known yet."""

    scaled_obs: np.ndarray
    probs: np.ndarray
    hidden: np.ndarray
    action: int
    sent_ns: int


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def pose_message(frame_id: str, stamp_ns: int, x: float, y: float, z: float,
                 roll: float, pitch: float, yaw: float) -> PoseInFrame:
    msg = PoseInFrame(frame_id=frame_id)
    msg.timestamp.FromNanoseconds(int(stamp_ns))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
    q = quaternion_from_euler(roll, pitch, yaw)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = q
    return msg


class DeferringLog:
    """The dive log, with writes held back while a command is due.

    In lockstep the command for a step is due as soon as its sim/step marker arrives, so
    while the loop waits for it the log only queues records, and ``release`` writes them
    once the command has gone out. Logging never sits between a frame and its command."""

    def __init__(self, writer: DiveLogWriter):
        self.writer = writer
        self.defer = False
        self._queue: list[tuple[Any, tuple, dict]] = []

    def _call(self, fn, args, kwargs) -> None:
        if self.defer:
            self._queue.append((fn, args, kwargs))
        else:
            fn(*args, **kwargs)

    def write_json(self, *args, **kwargs) -> None:
        self._call(self.writer.write_json, args, kwargs)

    def write_json_bytes(self, *args, **kwargs) -> None:
        self._call(self.writer.write_json_bytes, args, kwargs)

    def write_proto(self, *args, **kwargs) -> None:
        self._call(self.writer.write_proto, args, kwargs)

    def release(self) -> None:
        self.defer = False
        queue, self._queue = self._queue, []
        for fn, args, kwargs in queue:
            fn(*args, **kwargs)

    def maybe_flush(self, now: float) -> None:
        if not self.defer:
            self.writer.maybe_flush(now)

    def flush(self) -> None:
        self.release()
        self.writer.flush()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self.release()
        self.writer.add_metadata(name, data)

    @property
    def finished(self) -> bool:
        return self.writer.finished

    def finish(self) -> None:
        self.release()
        self.writer.finish()


def load_reset_plan(path: str) -> list[dict[str, Any]]:
    """The ``--resets`` file: a non-empty JSON list of sim/reset request objects."""
    try:
        plan = json.loads(Path(path).read_text())
    except OSError as exc:
        raise StartupError(f"cannot read --resets {path}: {exc.strerror}") from exc
    except (ValueError, UnicodeDecodeError) as exc:
        raise StartupError(f"--resets {path} is not JSON: {exc}") from exc
    if not isinstance(plan, list) or not plan or not all(isinstance(r, dict) for r in plan):
        raise StartupError(f"--resets {path} must hold a non-empty JSON list of objects")
    return plan


def default_log_path() -> Path:
    return Path("dives") / (time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + ".mcap")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


class Agent:
    def __init__(self, config: AgentConfig, params: GarbiParams | None = None,
                 out=sys.stdout):
        self.config = config
        self.params = params or GarbiParams()
        self.out = out
        self.stop_reason: str | None = None
        self.shutting_down = False
        self._prepare_policy()
        self.perception_config = perception.PerceptionConfig()
        self._cameras: dict[tuple[int, int], Any] = {}
        self.tracker = perception.FeatureTracker(self.params.camera, self.params.task)
        # link state
        self.last_vehicle_s = -math.inf
        self.vehicle_armed = False
        self.want_armed = False
        self.rearm_needed = False
        self.token_seen = False
        self.token_alive = False
        self.lost = False
        self.acks: list[Any] = []
        self.attitude = (0.0, 0.0, 0.0)
        self.next_heartbeat_s = 0.0
        # lockstep state
        self.lockstep = config.clock == "lockstep"
        self.markers: list[dict] = []
        self.last_marker: dict | None = None
        self.reset_available: bool | None = None if config.reset else False
        # frames
        self.last_frame: Frame | None = None
        self.last_seq: int | None = None
        self.frames_received = 0
        self.frames_dropped = 0
        self.episode_reset_count: int | None = None
        # episode and statistics
        self.episode = 0
        self.episodes_done = 0
        self.successes = 0
        self.returns: list[float] = []
        self.steps_in_episode = 0
        self.steps_total = 0
        self.episode_return = 0.0
        self.reconnects = 0
        self.skipped_updates = 0
        self.marker_timeouts = 0
        self.latencies_ms: list[float] = []
        self.frame_ages_ms: list[float] = []

    # ------------------------------------------------------------------ set-up
    def _prepare_policy(self) -> None:
        cfg = self.config
        if cfg.resume and not cfg.learn:
            raise StartupError("--resume needs --learn")
        if cfg.resume and not cfg.checkpoint:
            raise StartupError("--resume needs --checkpoint PATH")
        if cfg.checkpoint_every <= 0:
            raise StartupError("--checkpoint-every must be positive")
        if cfg.episodes is not None and cfg.episodes < 1:
            raise StartupError("--episodes must be at least 1")
        if cfg.duration is not None and cfg.duration <= 0:
            raise StartupError("--duration must be positive")
        self.reset_plan = load_reset_plan(cfg.resets) if cfg.resets else []
        if self.reset_plan and not cfg.reset:
            raise StartupError("--resets needs sim/reset: drop --no-reset")
        self.episode_limit = cfg.episodes if cfg.episodes is not None else (
            len(self.reset_plan) if self.reset_plan else None)
        self.rng = np.random.default_rng(cfg.seed)
        self.checkpoint_state: dict[str, Any] = {}
        if cfg.resume:
            path = Path(cfg.checkpoint)
            if not path.is_file():
                raise StartupError(f"nothing to resume: checkpoint {path} does not exist")
            self.policy = load_policy(path)  # PolicyFileError -> exit 2
            self.policy_path = path
            state = self.policy.metadata.get("checkpoint")
            if not isinstance(state, dict):
                raise StartupError(f"{path} is a policy file but not a learner checkpoint")
            self.checkpoint_state = state
        elif cfg.from_scratch:
            shape = mlp.PolicyShape()
            theta = mlp.initial_theta(np.random.default_rng(cfg.seed), shape)
            self.policy = Policy(theta=theta, shape=shape,
                                 actions=self.params.actions,
                                 metadata={"origin": f"from scratch, seed {cfg.seed}"})
            self.policy_path = None
        else:
            path = Path(cfg.policy) if cfg.policy else shipped_policy_path()
            self.policy = load_policy(path)
            self.policy_path = path
        self.params = self.params.replace(actions=self.policy.actions)
        try:
            self.learner_config = learner_settings(cfg, self.policy.metadata)
        except ValueError as exc:
            raise StartupError(str(exc)) from exc
        self.policy_sha256 = file_sha256(self.policy_path) if self.policy_path else None
        self.scale = np.asarray(self.policy.obs_scale, dtype=float)
        self.learner = olpomdp.OlpomdpState.start(self.policy.theta)
        if self.checkpoint_state:
            st = self.checkpoint_state
            try:
                trace = np.asarray(st["trace"], dtype=float)
                if trace.shape != self.learner.theta.shape or not np.all(np.isfinite(trace)):
                    raise ValueError("trace shape or values")
                self.learner = olpomdp.OlpomdpState(self.learner.theta, trace,
                                                    float(st.get("baseline", 0.0)))
                self.rng.bit_generator.state = st["rng_state"]
                self.resumed_steps = int(st["steps_total"])
                self.resumed_episodes = int(st["episodes"])
            except (KeyError, TypeError, ValueError) as exc:
                raise StartupError(f"{cfg.checkpoint}: bad checkpoint state ({exc})") from exc
        else:
            self.resumed_steps = 0
            self.resumed_episodes = 0

    # ------------------------------------------------------------------ helpers
    def say(self, text: str) -> None:
        print(f"garbi-agent: {text}", file=self.out, flush=True)

    def camera_for(self, width: int, height: int):
        key = (width, height)
        cam = self._cameras.get(key)
        if cam is None:
            cam = dataclasses.replace(self.params.camera, image_width_px=width,
                                      image_height_px=height)
            self._cameras[key] = cam
        return cam

    def log_event(self, topic: str, event: str, **fields: Any) -> None:
        self.log.write_json(topic, {"event": event, "wall_time_ns": time.time_ns(),
                                    "step": self.steps_total, "episode": self.episode,
                                    "detail": json.dumps(fields)})

    def send(self, msg: Any) -> int:
        self.mav.send(msg)
        now = time.time_ns()
        self.log.write_json(f"/mavlink/out/{msg.get_type()}", links.message_to_json(msg), now)
        return now

    def command(self, surge: float, yaw: float, action: int = -1) -> int:
        msg = self.mav.manual_control(surge, yaw)
        sent = self.send(msg)
        self.log.write_json("/agent/command", {
            "step": self.steps_total, "episode": self.episode, "action": action,
            "surge": surge, "yaw": yaw, "x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r,
            "sent_ns": sent}, sent)
        return sent

    # ------------------------------------------------------------------ the pump
    def pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for input, then handle everything that arrived."""
        if self.stop_reason and not self.shutting_down:
            raise Stop(self.stop_reason)
        if timeout_s > 0 and not len(self.zl.frames) and not len(self.zl.steps):
            self.mav.wait_readable([self.wake], timeout_s)
        self.wake.drain()
        now = time.monotonic()
        for msg in self.mav.poll():
            self.on_mavlink(msg, now)
        self.on_zenoh()
        if now >= self.next_heartbeat_s:
            self.send(self.mav.heartbeat())
            self.next_heartbeat_s = now + 1.0
        self.log.maybe_flush(now)
        if self.config.learn and self.config.checkpoint and now >= self.next_checkpoint_s:
            self.save_checkpoint("periodic")
        if self.shutting_down:
            return
        if self.deadline is not None and now >= self.deadline:
            self.stop_reason = self.stop_reason or "duration reached"
        if self.stop_reason:
            raise Stop(self.stop_reason)
        if not self.lost and self.link_up:
            silent = now - self.last_vehicle_s > self.config.link_timeout
            if silent or (self.token_seen and not self.token_alive):
                self.lost = True
                raise VehicleLost("no MAVLink from the vehicle for "
                                  f"{self.config.link_timeout:g} s" if silent
                                  else "its liveliness token is gone")

    def wait_until(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not predicate():
            left = end - time.monotonic()
            if left <= 0:
                return False
            self.pump(min(left, 0.05))
        return True

    def on_mavlink(self, msg: Any, now: float) -> None:
        now_ns = time.time_ns()
        kind = msg.get_type()
        self.log.write_json(f"/mavlink/in/{kind}", links.message_to_json(msg), now_ns)
        if (msg.get_srcSystem() != self.config.target_system):
            return
        self.last_vehicle_s = now  # any message from the vehicle feeds the link timer
        if kind == "HEARTBEAT" and msg.get_srcComponent() == self.config.target_component:
            armed = bool(msg.base_mode & links.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.want_armed and self.vehicle_armed and not armed:
                self.rearm_needed = True  # a vehicle failsafe disarmed it under us
                self.log_event("/agent/link", "disarmed_by_vehicle",
                               system_status=int(msg.system_status))
            self.vehicle_armed = armed
        elif kind == "COMMAND_ACK":
            self.acks.append(msg)
        elif kind == "ATTITUDE":
            self.attitude = (msg.roll, msg.pitch, msg.yaw)
        elif kind == "LOCAL_POSITION_NED":
            self.log.write_proto("/vehicle/pose", pose_message(
                "ned", now_ns, msg.x, msg.y, msg.z, *self.attitude), now_ns,
                int(msg.time_boot_ms) * 1_000_000)

    def on_zenoh(self) -> None:
        zl = self.zl
        for _arrival, sample in zl.alive.take_all():
            alive = sample.kind == links.zenoh.SampleKind.PUT
            self.token_seen = self.token_seen or alive
            self.token_alive = alive
            self.log_event("/agent/link", "token_" + ("put" if alive else "delete"),
                           key=str(sample.key_expr))
        for arrival, sample in zl.info.take_all():
            self.log_sample_json("/camera/info", sample, arrival)
        for arrival, sample in zl.thrusters.take_all():
            self.log_sample_json("/sim/thrusters", sample, arrival)
        for arrival, sample in zl.states.take_all():
            state = self.log_sample_json("/sim/state", sample, arrival)
            if state and isinstance(state.get("robot"), dict):
                robot = state["robot"]
                sim_ns = int(float(state.get("sim_time_s", 0.0)) * 1e9)
                self.log.write_proto("/sim/pose", pose_message(
                    "ned", arrival, float(robot.get("x_m", 0.0)), float(robot.get("y_m", 0.0)),
                    0.0, 0.0, 0.0, float(robot.get("heading_rad", 0.0))), arrival, sim_ns)
        # Markers are taken before frames: the emulator publishes a step's frames before its
        # marker, so every frame a marker vouches for is already in the frame ring. Taking
        # frames first would race with a frame landing between the two reads.
        steps = zl.steps.take_all()
        for arrival, sample in zl.frames.take_all():
            self.on_frame(arrival, sample)
        for arrival, sample in steps:
            marker = self.log_sample_json("/sim/step", sample, arrival)
            if marker is not None:
                if not self.lockstep and self.config.clock == "auto":
                    self.lockstep = True
                    self.log_event("/agent/link", "lockstep_detected")
                marker["_arrival_ns"] = arrival
                self.markers.append(marker)

    def log_sample_json(self, topic: str, sample: Any, arrival_ns: int) -> dict | None:
        data = sample.payload.to_bytes()
        try:
            obj = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            self.log_event("/agent/link", "bad_json", topic=topic)
            return None
        if not isinstance(obj, dict):
            return None
        self.log.write_json_bytes(topic, data, obj, arrival_ns)
        return obj

    def on_frame(self, arrival_ns: int, sample: Any) -> None:
        t0 = time.perf_counter_ns()
        try:
            meta = json.loads(sample.attachment.to_bytes()) if sample.attachment else {}
        except (ValueError, UnicodeDecodeError):
            meta = {}
        jpeg = sample.payload.to_bytes()
        seq = int(meta.get("seq", -1))
        sim_time = float(meta.get("sim_time_s", math.nan))
        capture_ns = int(meta.get("wall_time_ns", arrival_ns))
        reset_count = int(meta.get("reset_count", 0))
        self.frames_received += 1
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.frames_dropped += seq - self.last_seq - 1
        self.last_seq = seq
        image = perception.decode_jpeg(jpeg)
        if image is None:
            detection = perception.NOT_FOUND
        else:
            h, w = image.shape[:2]
            detection = perception.detect(image, self.camera_for(w, h), self.params.task,
                                          self.perception_config)
        frame = Frame(seq, sim_time, capture_ns, arrival_ns, reset_count, detection)
        current = self.episode_reset_count is None or reset_count >= self.episode_reset_count
        if current and math.isfinite(sim_time):
            last = self.last_frame
            if (last is None or reset_count != last.reset_count
                    or self.tracker.last_time_s is None or sim_time < self.tracker.last_time_s):
                self.tracker.start(sim_time, detection)  # new episode or new vehicle clock
            else:
                self.tracker.update(sim_time, detection)
            self.last_frame = frame
        took_us = (time.perf_counter_ns() - t0) / 1000.0
        # log after the work that matters for control
        img = CompressedImage(frame_id="camera", data=jpeg, format="jpeg")
        img.timestamp.FromNanoseconds(capture_ns)
        sim_ns = int(sim_time * 1e9) if math.isfinite(sim_time) else arrival_ns
        self.log.write_proto("/camera/image", img, arrival_ns, sim_ns)
        self.log.write_json("/perception/detection", {
            "seq": seq, "sim_time_s": sim_time, "reset_count": reset_count,
            "capture_ns": capture_ns, "arrival_ns": arrival_ns, "processing_us": took_us,
            "used": current, **detection.to_dict()}, arrival_ns, sim_ns)

    # ------------------------------------------------------------------ link set-up
    def bring_up(self, first: bool) -> None:
        """Wait for the vehicle, arm it, ask for telemetry. Raises LinkDown on time-out."""
        timeout = self.config.connect_timeout
        got = self.wait_until(lambda: time.monotonic() - self.last_vehicle_s < 1.5, timeout)
        if not got:
            raise LinkDown(f"no heartbeat from vehicle {self.config.target_system} on "
                           f"{self.config.link} within {timeout:g} s")
        self.link_up = True
        self.mav.forget_stale_peers()
        self.next_heartbeat_s = 0.0  # now that the vehicle's address is known
        got = self.wait_until(lambda: self.last_frame is not None or self.token_alive, timeout)
        if not got:
            raise LinkDown(f"nothing from {self.zl.prefix}/ (camera or liveliness) via "
                           f"Zenoh {self.config.zenoh} within {timeout:g} s")
        self.arm(True)
        self.want_armed = True
        self.rearm_needed = False
        for msg_id in links.TELEMETRY.values():
            self.send(self.mav.message_interval(msg_id, self.config.telemetry_hz))
        self.log_event("/agent/link", "connected" if first else "reconnected",
                       signed=self.mav.signed)

    def arm(self, armed: bool, attempts: int = 3) -> bool:
        cmd = links.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        for _ in range(attempts):
            self.acks.clear()
            self.send(self.mav.arm(armed))
            ok = self.wait_until(lambda: any(a.command == cmd for a in self.acks), 1.0)
            if ok:
                ack = next(a for a in self.acks if a.command == cmd)
                accepted = ack.result == links.mavlink.MAV_RESULT_ACCEPTED
                self.log_event("/agent/link", "armed" if armed else "disarmed",
                               result=int(ack.result), accepted=accepted)
                if accepted:
                    return True
                if armed:
                    raise LinkDown(f"vehicle refused to arm (MAV_RESULT {ack.result})")
                return False
        self.log_event("/agent/link", "no_arm_ack", armed=armed)
        if armed:
            raise LinkDown("no COMMAND_ACK to the arm command")
        return False

    # ------------------------------------------------------------------ episodes
    def start_episode(self) -> None:
        cfg = self.config
        self.steps_in_episode = 0
        self.episode_return = 0.0
        index = self.resumed_episodes + self.episode
        reset_seed = cfg.seed + index
        request: dict[str, Any] = {"seed": reset_seed}
        if self.reset_plan:
            request = self.reset_plan[index % len(self.reset_plan)]
            reset_seed = request.get("seed", -1)
        reset_state = None
        if self.reset_available is not False:
            replies = self.zl.query("sim/reset", request, RESET_TIMEOUT_S)
            if not replies and self.reset_plan:
                raise StartupError(f"no sim/reset reply to --resets entry "
                                   f"{index % len(self.reset_plan)} {json.dumps(request)} "
                                   "(refused, or no queryable)")
            if replies:
                self.reset_available = True
                try:
                    reset_state = json.loads(replies[0])
                except ValueError:
                    reset_state = {}
                arrival = time.time_ns()
                self.log.write_json_bytes("/sim/reset", replies[0], reset_state or {}, arrival)
            elif self.reset_available is None:
                self.reset_available = False
                self.log_event("/agent/episode", "no_reset_queryable")
        if reset_state is not None:
            count = int(reset_state.get("reset_count", 0))
            self.episode_reset_count = count
            ok = self.wait_until(lambda: self.last_frame is not None
                                 and self.last_frame.reset_count >= count, RESET_TIMEOUT_S)
            if not ok:
                self.log_event("/agent/episode", "no_frame_after_reset", reset_count=count)
            # The reset's sim/step marker (lockstep) also arrived before the reply.
            self.pump(0.0)
            if self.last_frame is not None:
                self.tracker.start(self.last_frame.sim_time_s, self.last_frame.detection)
        self.wait_first_frame()
        if self.markers:
            self.last_marker = self.markers[-1]
            self.markers.clear()
        if reset_state and "step" in reset_state:
            # The reply and the reset's own sim/step marker travel separately, so the marker
            # may still be on its way: it must not count as the first command's marker.
            at_reset = {"reset_count": int(reset_state.get("reset_count", 0)),
                        "step": int(reset_state["step"]), "_arrival_ns": time.time_ns()}
            if self.is_newer(at_reset, self.last_marker):
                self.last_marker = at_reset
        self.learner = olpomdp.begin_episode(self.learner, self.learner_config)
        self.log.write_json("/agent/episode", {
            "event": "start", "episode": self.episode, "reset_seed": reset_seed,
            "reset": reset_state is not None, "step": self.steps_total,
            "wall_time_ns": time.time_ns(), "return": 0.0, "steps": 0, "success": False,
            "reason": ""})

    def wait_first_frame(self) -> None:
        """No frame yet (a lockstep emulator without sim/reset draws one per step): send
        neutral commands, each advancing one lockstep period, until a frame arrives."""
        end = time.monotonic() + self.config.connect_timeout
        while self.last_frame is None:
            if time.monotonic() > end:
                raise LinkDown(f"no camera frames on {self.zl.key('camera/image')} within "
                               f"{self.config.connect_timeout:g} s")
            self.command(*NEUTRAL)
            self.wait_until(lambda: self.last_frame is not None, 0.5)
        if self.markers:
            self.last_marker = self.markers[-1]
            self.markers.clear()

    def end_episode(self, success: bool, reason: str) -> None:
        self.episodes_done += 1
        self.successes += int(success)
        self.returns.append(self.episode_return)
        if self.config.progress:
            of = f"/{self.episode_limit}" if self.episode_limit is not None else ""
            self.say(f"episode {self.episode} {reason} in {self.steps_in_episode} steps, "
                     f"return {self.episode_return:.1f} ({self.episodes_done}{of} done, "
                     f"{self.successes} successes)")
        self.log.write_json("/agent/episode", {
            "event": "end", "episode": self.episode, "reset_seed": -1, "reset": False,
            "step": self.steps_total, "wall_time_ns": time.time_ns(),
            "return": self.episode_return, "steps": self.steps_in_episode,
            "success": success, "reason": reason})
        if self.config.learn:
            self.log_weights()
        self.episode += 1

    # ------------------------------------------------------------------ one step
    def act(self) -> Pending:
        obs = self.tracker.observation
        scaled = obs * self.scale
        theta = self.learner.theta
        probs, hidden = mlp.forward(theta, scaled, self.policy.shape)
        u = float(self.rng.random())
        action = mlp.greedy_action(probs) if self.config.greedy else mlp.sample_action(probs, u)
        surge, yaw = self.params.actions.command(action)
        sent = self.command(surge, yaw, action)
        self.log.release()
        frame = self.last_frame
        # logging comes after the command is on its way
        s, e = self.steps_total, self.episode
        stamp = {"step": s, "episode": e}
        self.log.write_json("/agent/features", {**stamp, "f_x": obs[0], "f_y": obs[1],
                                                "df_x_dt": obs[2], "df_y_dt": obs[3],
                                                "visible": self.tracker.visible,
                                                "frame_seq": frame.seq if frame else -1}, sent)
        self.log.write_json("/agent/action_probabilities",
                            {**stamp, "probabilities": [float(p) for p in probs]}, sent)
        self.log.write_json("/agent/action", {**stamp, "action": action, "uniform": u,
                                              "greedy": self.config.greedy}, sent)
        if frame is not None:
            age_ms = (sent - frame.capture_ns) / 1e6
            proc_ms = (sent - frame.arrival_ns) / 1e6
            marker_ms = ((sent - self.last_marker["_arrival_ns"]) / 1e6
                         if self.lockstep and self.last_marker else None)
            self.frame_ages_ms.append(age_ms)
            self.latencies_ms.append(proc_ms)
            self.log.write_json("/agent/latency", {
                **stamp, "frame_seq": frame.seq, "capture_to_command_ms": age_ms,
                "arrival_to_command_ms": proc_ms, "marker_to_command_ms": marker_ms,
                "lockstep": self.lockstep}, sent)
        return Pending(scaled, probs, hidden, action, sent)

    def settle(self, pending: Pending) -> tuple[bool, bool]:
        """Reward and learning for the step just completed. Returns (done, success)."""
        task = self.params.task
        tr = self.tracker
        event = task_rules.classify(tr.fx, tr.fy, tr.visible, task)
        reward = task_rules.reward_for(event, task)
        self.steps_in_episode += 1
        self.steps_total += 1
        self.episode_return += reward
        if self.config.learn:
            self.learn(pending, reward)
        success = event == task_rules.EVENT_SUCCESS
        timeout = task_rules.is_timeout(self.steps_in_episode, task)
        self.log.write_json("/agent/reward", {
            "step": self.steps_total - 1, "episode": self.episode, "reward": reward,
            "event": EVENT_NAMES[event], "return": self.episode_return,
            "success": success, "timeout": timeout})
        return success or timeout, success

    def learn(self, pending: Pending, reward: float) -> None:
        shape = self.policy.shape
        with np.errstate(all="ignore"):
            grad = mlp.grad_log_prob(self.learner.theta, pending.scaled_obs, pending.action,
                                     shape, pending.probs, pending.hidden)
            grad_h = (mlp.grad_entropy(self.learner.theta, pending.scaled_obs, shape,
                                       pending.probs, pending.hidden)
                      if self.learner_config.entropy_weight > 0.0 else None)
            new = olpomdp.update(self.learner, grad, reward, self.learner_config, grad_h)
        if (np.all(np.isfinite(new.theta)) and np.all(np.isfinite(new.trace))
                and math.isfinite(new.baseline)):
            self.learner = new
        else:
            self.skipped_updates += 1
            self.log_event("/agent/learner", "non_finite_update_skipped",
                           reward=reward, skipped=self.skipped_updates)
        if self.steps_total % max(1, self.config.weights_every) == 0:
            self.log_weights()

    def log_weights(self) -> None:
        theta = self.learner.theta
        self.log.write_json("/agent/weights", {
            "step": self.steps_total, "episode": self.episode,
            "theta": [float(v) for v in theta], "norm": float(np.linalg.norm(theta)),
            "trace_norm": float(np.linalg.norm(self.learner.trace)),
            "skipped_updates": self.skipped_updates})

    def save_checkpoint(self, why: str) -> None:
        path = Path(self.config.checkpoint)
        policy = dataclasses.replace(self.policy, theta=np.array(self.learner.theta))
        state = {"trace": [float(v) for v in self.learner.trace],
                 "baseline": float(self.learner.baseline),
                 "steps_total": self.resumed_steps + self.steps_total,
                 "episodes": self.resumed_episodes + self.episodes_done,
                 "rng_state": self.rng.bit_generator.state,
                 "learner": dataclasses.asdict(self.learner_config),
                 "saved_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "source_policy_sha256": self.policy_sha256,
                 "skipped_updates": self.skipped_updates}
        save_policy(path, policy, extra={"checkpoint": state})
        self.next_checkpoint_s = time.monotonic() + self.config.checkpoint_every
        self.log_event("/agent/learner", "checkpoint", path=str(path), why=why,
                       steps_total=state["steps_total"])

    # ------------------------------------------------------------------ control loops
    def wait_marker(self) -> bool:
        """Lockstep: wait for the marker of the step just commanded."""
        last = self.last_marker

        def newer() -> bool:
            return any(self.is_newer(m, last) for m in self.markers)

        self.log.defer = True  # released by act() once the next command is out
        if not self.wait_until(newer, MARKER_TIMEOUT_S):
            self.log.release()
            return False
        marker = [m for m in self.markers if self.is_newer(m, last)][-1]
        self.markers.clear()
        self.last_marker = marker
        # The marker can overtake its own frames (separate subscriber callbacks): wait for
        # the last frame it names, unless that frame was dropped on the way.
        wanted = int(marker.get("frame_seq", -1))
        if self.last_seq is None or self.last_seq < wanted:
            if not self.wait_until(lambda: self.last_seq is not None
                                   and self.last_seq >= wanted, FRAME_WAIT_S):
                self.log_event("/agent/link", "marker_frame_missing", frame_seq=wanted)
        return True

    @staticmethod
    def is_newer(marker: dict, last: dict | None) -> bool:
        if last is None:
            return True
        return (int(marker.get("reset_count", 0)), int(marker.get("step", 0))) > (
            int(last.get("reset_count", 0)), int(last.get("step", 0)))

    def dive(self) -> None:
        """Episodes until --episodes, --duration or a signal. Raises VehicleLost."""
        period = self.params.task.control_period_s
        while self.episode_limit is None or self.episodes_done < self.episode_limit:
            self.start_episode()
            done = False
            tick = time.monotonic()
            while not done:
                if self.rearm_needed:
                    self.rearm_needed = False
                    try:
                        self.arm(True)
                    except LinkDown as exc:  # refused for now: go on, try again later
                        self.log_event("/agent/link", "rearm_failed", why=str(exc))
                pending = self.act()
                if self.lockstep:
                    while not self.wait_marker():
                        self.marker_timeouts += 1
                        self.log_event("/agent/link", "marker_timeout")
                        pending.sent_ns = self.command(*self.params.actions.command(
                            pending.action), pending.action)
                else:
                    tick += period
                    now = time.monotonic()
                    if tick < now - period:  # fell far behind: do not try to catch up
                        tick = now
                    while True:
                        left = tick - time.monotonic()
                        if left <= 0:
                            break
                        self.pump(left)
                        if self.lockstep:  # auto clock: a marker just arrived
                            self.wait_marker()
                            break
                done, success = self.settle(pending)
            self.end_episode(success, "success" if success else "timeout")

    def run(self) -> int:
        cfg = self.config
        log_path = Path(cfg.log) if cfg.log else default_log_path()
        try:
            self.log = DeferringLog(DiveLogWriter(log_path, flush_interval_s=cfg.flush_interval))
        except OSError as exc:
            raise StartupError(f"cannot write log {log_path}: {exc.strerror}") from exc
        self.log_path = log_path
        self.deadline = None
        self.link_up = False
        self.next_checkpoint_s = time.monotonic() + cfg.checkpoint_every
        key = links.load_signing_key(cfg.signing_key) if cfg.signing_key else None
        self.write_metadata()
        self.wake = links.Wakeup()
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum, _frame):
            self.stop_reason = signal.Signals(signum).name
            self.wake.signal()

        for s in previous:
            signal.signal(s, on_signal)
        try:
            self.mav = links.MavLink(cfg.link, key, cfg.target_system, cfg.target_component)
            try:
                session = links.zenoh.open(links.zenoh_config(cfg.zenoh))
            except Exception as exc:  # zenoh raises ZError for bad endpoints
                raise StartupError(f"cannot open Zenoh session to {cfg.zenoh!r}: {exc}") from exc
            with session:
                self.zl = links.ZenohLink(session, cfg.vehicle_id, self.wake)
                try:
                    return self._run_linked()
                finally:
                    self.shutdown_vehicle()
                    self.zl.close()
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            self.finish()

    def _run_linked(self) -> int:
        cfg = self.config
        try:
            self.bring_up(first=True)
        except Stop:
            return 0
        if cfg.duration is not None:
            self.deadline = time.monotonic() + cfg.duration
        self.say(f"vehicle {cfg.target_system} up on {cfg.link}"
                 f"{' (signed)' if self.mav.signed else ''}, camera via {cfg.zenoh} "
                 f"{self.zl.key('camera/image')}; logging to {self.log_path}")
        need_recover = False
        while True:
            try:
                if need_recover:
                    self.recover()
                    need_recover = False
                self.dive()
                return 0
            except Stop:
                return 0
            except VehicleLost as exc:
                self.on_vehicle_lost(str(exc))
                need_recover = True

    def on_vehicle_lost(self, why: str) -> None:
        self.log.release()
        self.log_event("/agent/link", "vehicle_lost", why=why)
        try:
            self.command(*NEUTRAL)  # thrusters neutral, in case it can still hear us
        except OSError:
            pass
        if self.steps_in_episode:
            self.log.write_json("/agent/episode", {
                "event": "aborted", "episode": self.episode, "reset_seed": -1,
                "reset": False, "step": self.steps_total, "wall_time_ns": time.time_ns(),
                "return": self.episode_return, "steps": self.steps_in_episode,
                "success": False, "reason": "vehicle lost"})
            self.episode += 1
        self.say(f"vehicle lost ({why}); thrusters neutral, waiting for it to come back")
        self.log.flush()

    def recover(self) -> None:
        lost_at = time.monotonic()
        # A new vehicle must speak (and, if it had one, bring its token back).
        while True:
            self.pump(0.2)
            fresh = self.last_vehicle_s > lost_at
            token_ok = self.token_alive or not self.token_seen
            if fresh and token_ok:
                break
        self.lost = False
        self.last_frame = None
        self.last_seq = None
        self.markers.clear()
        self.last_marker = None
        self.episode_reset_count = None
        self.vehicle_armed = False  # a new vehicle starts disarmed; bring_up arms it
        if self.config.clock == "auto":
            self.lockstep = False
        self.reconnects += 1
        while True:
            try:
                self.bring_up(first=False)
                break
            except LinkDown as exc:  # keep waiting: the vehicle was here before
                self.log_event("/agent/link", "reconnect_incomplete", why=str(exc))
        self.say(f"vehicle back (reconnect {self.reconnects}); continuing")

    # ------------------------------------------------------------------ shutdown
    def write_metadata(self) -> None:
        cfg = dataclasses.asdict(self.config)
        self.log.add_metadata("garbi-agent", {
            "config": cfg,
            "learner": dataclasses.asdict(self.learner_config),
            "policy_path": str(self.policy_path) if self.policy_path else "",
            "policy_sha256": self.policy_sha256 or "",
            "policy_metadata": self.policy.metadata,
            "params": self.params.to_dict(),
            "perception": dataclasses.asdict(self.perception_config),
            "initial_theta": [float(v) for v in self.learner.theta],
            "resumed": {"steps_total": self.resumed_steps,
                        "episodes": self.resumed_episodes} if self.config.resume else {},
            "code_version": code_version(),
            "versions": environment(),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.zeros(0)
        return {
            "episodes": self.episodes_done, "successes": self.successes,
            "success_rate": self.successes / self.episodes_done if self.episodes_done else 0.0,
            "mean_return": float(np.mean(self.returns)) if self.returns else 0.0,
            "steps": self.steps_total, "frames": self.frames_received,
            "frames_dropped": self.frames_dropped, "reconnects": self.reconnects,
            "skipped_updates": self.skipped_updates, "marker_timeouts": self.marker_timeouts,
            "latency_ms_median": float(np.median(lat)) if lat.size else None,
            "stop_reason": self.stop_reason or "done"}

    def shutdown_vehicle(self) -> None:
        """Thrusters neutral and disarm (waits briefly for the ACK). Never raises."""
        if not getattr(self, "link_up", False) or self.lost:
            return
        self.shutting_down = True  # the pump keeps working but raises nothing now
        self.want_armed = False
        try:
            self.command(*NEUTRAL)
            self.arm(False, attempts=1)
        except (Stop, VehicleLost, LinkDown, OSError):
            pass

    def finish(self) -> None:
        """Checkpoint, summary, close the log. Best effort."""
        mav = getattr(self, "mav", None)
        self.shutting_down = True
        if self.config.learn and self.config.checkpoint and hasattr(self, "log"):
            try:
                self.save_checkpoint("exit")
            except OSError as exc:
                self.say(f"could not write checkpoint: {exc}")
        if hasattr(self, "log") and not self.log.finished:
            summary = self.summary()
            self.log.add_metadata("garbi-agent-summary", summary)
            self.log.finish()
            self.say(f"{summary['episodes']} episodes, {summary['successes']} successes, "
                     f"mean return {summary['mean_return']:.1f}, {summary['steps']} steps; "
                     f"log {self.log_path}")
        if mav is not None:
            mav.close()
        if hasattr(self, "wake"):
            self.wake.close()
