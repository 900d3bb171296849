"""Records: every dive-log write, through the contract's topic names and record builders.

Two things live here besides the writes themselves:

* :class:`DeferringLog` holds writes back while a command is due (lockstep), so logging
  never sits between a frame and its command, and turns a failing disk into one
  :class:`~garbi_hil.agent.errors.LogWriteFailed`.
* :class:`Tally`, the counters the summary reports. Refused input from a peer is counted by
  kind in ``bad_input`` and described on ``/agent/link``, at most once a second per kind so
  that a flood cannot fill the disk.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from garbi_hil.agent.clock import Clock
from garbi_hil.agent.dive_log import DiveLogWriter, LogWriteError
from garbi_hil.agent.errors import LogWriteFailed
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.log_protos import (
    WORLD_FRAME,
    camera_calibration,
    compressed_image,
    compressed_video,
    frame_transforms,
    pose_message,
)
from garbi_hil.core.params import CameraParams
from garbi_hil.link.pymavlink_adapter import mavlink2

BAD_INPUT_EVENT_INTERVAL_S = 1.0
"""At most one ``bad_input`` event per kind of input this often; the counts are exact."""
MAX_WHY_CHARS = 200


@dataclass
class Tally:
    """What the summary reports, counted where it happens."""

    episode: int = 0
    """Index of the current episode in this run."""
    episodes_done: int = 0
    successes: int = 0
    returns: list[float] = field(default_factory=list)
    steps_in_episode: int = 0
    steps_total: int = 0
    episode_return: float = 0.0
    reconnects: int = 0
    skipped_updates: int = 0
    marker_timeouts: int = 0
    stale_steps: int = 0
    """Real-time steps commanded neutral because the camera had gone stale."""
    latencies_ms: list[float] = field(default_factory=list)
    frame_ages_ms: list[float] = field(default_factory=list)
    frames_received: int = 0
    """Frames that passed validation and were processed."""
    frames_dropped: int = 0
    """Frames missing from the sequence (gaps in ``seq`` up to MAX_FRAME_SEQ_GAP)."""
    seq_discontinuities: int = 0
    """Jumps in ``seq`` too large to be drops: a new vehicle, or a forged frame."""
    bad_input: Counter = field(default_factory=Counter)
    """Refused samples and replies from peers, by kind (``ContractError.what``)."""
    pilot_disarms: int = 0
    """Disarms the agent did not ask for and no failsafe explains: the pilot's."""
    failsafe_disarms: int = 0
    """Disarms by a vehicle failsafe (CRITICAL status or a failsafe STATUSTEXT)."""
    mode_changes: int = 0
    """Mode changes the vehicle reported (the first one only if it is not the agent's)."""
    overrides: int = 0
    """Times the vehicle's outputs stopped showing the agent's commands."""
    override_samples: int = 0
    """Reported outputs that matched none of the agent's recent commands, in overrides."""
    paused_s: float = 0.0
    """Time the agent held off because the vehicle was in another mode than its own."""
    episodes_unobserved: int = 0
    """Episodes that never had a frame of their own: aborted, never a success."""


def message_to_json(msg: Any) -> dict[str, Any]:
    """A MAVLink message as a JSON-ready dict, with its header."""
    out: dict[str, Any] = {}
    for key, value in msg.to_dict().items():
        if isinstance(value, bytes | bytearray):
            value = list(value)
        out[key] = value
    header = msg.get_header()
    out["_header"] = {"srcSystem": msg.get_srcSystem(), "srcComponent": msg.get_srcComponent(),
                      "seq": getattr(header, "seq", 0), "msgId": msg.get_msgId(),
                      "signed": bool(getattr(msg, "_signed", False)
                                     or getattr(header, "incompat_flags", 0)
                                     & mavlink2.MAVLINK_IFLAG_SIGNED)}
    return out


class DeferringLog:
    """The dive log, with writes held back while a command is due.

    In lockstep the command for a step is due as soon as its sim/step marker arrives, so
    while the loop waits for it the log only queues records, and ``release`` writes them
    once the command has gone out."""

    def __init__(self, writer: DiveLogWriter):
        self.writer = writer
        self.defer = False
        self._queue: list[tuple[Any, tuple, dict]] = []

    def _run(self, fn, args, kwargs) -> None:
        try:
            fn(*args, **kwargs)
        except LogWriteError as exc:
            self._queue.clear()
            raise LogWriteFailed(str(exc.strerror or exc)) from exc

    def _call(self, fn, args, kwargs) -> None:
        if self.defer:
            self._queue.append((fn, args, kwargs))
        else:
            self._run(fn, args, kwargs)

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
            self._run(fn, args, kwargs)

    def maybe_flush(self, now: float) -> None:
        if not self.defer:
            self._run(self.writer.maybe_flush, (now,), {})

    def flush(self) -> None:
        self.release()
        self._run(self.writer.flush, (), {})

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        self.release()
        self._run(self.writer.add_metadata, (name, data), {})

    @property
    def failed(self) -> bool:
        return self.writer.failed is not None

    @property
    def finished(self) -> bool:
        return self.writer.finished

    def finish(self) -> None:
        try:
            self.release()
        finally:
            self._run(self.writer.finish, (), {})


class Records:
    """The agent's writes, one method per kind of record."""

    def __init__(self, log: DeferringLog, tally: Tally, clock: Clock,
                 camera: CameraParams | None = None):
        self.log = log
        self.tally = tally
        self.clock = clock
        self.camera = camera or CameraParams()
        """Where the camera sits on the vehicle, for the frame transforms."""
        self._last_bad_event: dict[str, float] = {}
        self._bad_since_event: Counter = Counter()

    # -- events ---------------------------------------------------------------------------
    def event(self, topic: str, name: str, **detail: Any) -> None:
        t = self.tally
        self.log.write_json(topic, topics.event_record(name, self.clock.time_ns(),
                                                       t.steps_total, t.episode, detail))

    def link(self, name: str, **detail: Any) -> None:
        self.event(topics.LINK, name, **detail)

    def learner(self, name: str, **detail: Any) -> None:
        self.event(topics.LEARNER, name, **detail)

    def bad_input(self, error: ContractError, source: str) -> None:
        """Count a refused sample or reply from a peer; describe it now and then."""
        what = error.what
        self.tally.bad_input[what] += 1
        self._bad_since_event[what] += 1
        now = self.clock.monotonic()
        last = self._last_bad_event.get(what)
        if last is not None and now - last < BAD_INPUT_EVENT_INTERVAL_S:
            return
        self._last_bad_event[what] = now
        self.link("bad_input", what=what, source=source, why=error.why[:MAX_WHY_CHARS],
                  count=self.tally.bad_input[what], since_last_event=self._bad_since_event[what])
        self._bad_since_event[what] = 0

    # -- what the vehicle sent ------------------------------------------------------------
    def mavlink(self, topic: str, msg: Any, time_ns: int) -> None:
        self.log.write_json(topic, message_to_json(msg), time_ns)

    def vehicle_json(self, topic: str, data: bytes, obj: dict[str, Any], arrival_ns: int,
                     publish_ns: int | None = None) -> None:
        self.log.write_json_bytes(topic, data, obj, arrival_ns, publish_ns)

    def pose(self, topic: str, stamp_ns: int, x: float, y: float, z: float, roll: float,
             pitch: float, yaw: float, log_ns: int, publish_ns: int) -> None:
        self.log.write_proto(topic, pose_message(WORLD_FRAME, stamp_ns, x, y, z, roll, pitch,
                                                 yaw),
                             log_ns, publish_ns)

    def calibration(self, info: dict[str, Any], time_ns: int) -> None:
        """Foxglove's camera model from a checked ``camera/info``."""
        self.log.write_proto(topics.CAMERA_CALIBRATION, camera_calibration(
            time_ns, info["width"], info["height"], info["fx"], info["fy"], info["cx"],
            info["cy"]), time_ns)

    def transforms(self, time_ns: int, x: float, y: float, heading_rad: float,
                   publish_ns: int) -> None:
        """``ned`` -> ``base_link`` -> ``camera`` at the vehicle's reported pose."""
        self.log.write_proto(topics.TRANSFORMS, frame_transforms(time_ns, x, y, heading_rad,
                                                                 self.camera),
                             time_ns, publish_ns)

    def frame(self, jpeg: bytes, capture_ns: int, arrival_ns: int, sim_ns: int,
              detection: dict[str, Any]) -> None:
        self.log.write_proto(topics.CAMERA_IMAGE, compressed_image(jpeg, capture_ns),
                             arrival_ns, sim_ns)
        self.log.write_json(topics.DETECTION, detection, arrival_ns, sim_ns)

    def video(self, data: bytes, stamp_ns: int, arrival_ns: int,
              sim_ns: int | None = None) -> None:
        """One H.264 access unit as it came, as foxglove.CompressedVideo."""
        self.log.write_proto(topics.CAMERA_VIDEO, compressed_video(data, stamp_ns),
                             arrival_ns, sim_ns)

    # -- what the agent did ---------------------------------------------------------------
    def command(self, action: int, surge: float, yaw: float, msg: Any, sent_ns: int) -> None:
        t = self.tally
        self.log.write_json(topics.COMMAND, topics.command_record(
            t.steps_total, t.episode, action, surge, yaw, msg, sent_ns), sent_ns)

    def step(self, observation, visible: bool, frame_seq: int, probs, action: int,
             uniform: float, greedy: bool, sent_ns: int) -> None:
        s, e = self.tally.steps_total, self.tally.episode
        self.log.write_json(topics.FEATURES, topics.features_record(
            s, e, observation, visible, frame_seq), sent_ns)
        self.log.write_json(topics.ACTION_PROBABILITIES,
                            topics.probabilities_record(s, e, probs), sent_ns)
        self.log.write_json(topics.ACTION, topics.action_record(s, e, action, uniform, greedy),
                            sent_ns)

    def latency(self, frame_seq: int, age_ms: float, processing_ms: float,
                marker_ms: float | None, lockstep: bool, sent_ns: int) -> None:
        t = self.tally
        self.log.write_json(topics.LATENCY, topics.latency_record(
            t.steps_total, t.episode, frame_seq, age_ms, processing_ms, marker_ms, lockstep),
            sent_ns)

    def reward(self, reward: float, event: str, success: bool, timeout: bool) -> None:
        t = self.tally
        self.log.write_json(topics.REWARD, topics.reward_record(
            t.steps_total - 1, t.episode, reward, event, t.episode_return, success, timeout))

    def episode(self, event: str, reset_seed: int | None, reset: bool, success: bool,
                reason: str) -> None:
        t = self.tally
        self.log.write_json(topics.EPISODE, topics.episode_record(
            event, episode=t.episode, reset_seed=reset_seed, reset=reset, step=t.steps_total,
            wall_time_ns=self.clock.time_ns(), episode_return=t.episode_return,
            steps=t.steps_in_episode, success=success, reason=reason))

    def weights(self, theta, norm: float, trace_norm: float) -> None:
        t = self.tally
        self.log.write_json(topics.WEIGHTS, topics.weights_record(
            t.steps_total, t.episode, theta, norm, trace_norm, t.skipped_updates))
