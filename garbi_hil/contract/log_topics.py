"""Dive-log (MCAP) topics and the layout of every JSON record the agent writes.

The builders are plain functions returning dicts (the agent writes about ten records per
step, so no dataclass round trip). Review, transfer, benchmarks and tests read the same
names from here. docs/interfaces.md lists the topics for people.
"""

from __future__ import annotations

import json
import math
from typing import Any

# --- what the vehicle sent, as received (JSON objects as they came, or protobuf) ---------
CAMERA_IMAGE = "/camera/image"          # foxglove.CompressedImage
CAMERA_VIDEO = "/camera/video"          # foxglove.CompressedVideo (--camera blueos:, sdp:, ...)
CAMERA_INFO = "/camera/info"
CAMERA_CALIBRATION = "/camera/calibration"  # foxglove.CameraCalibration, from camera/info
TRANSFORMS = "/tf"                      # foxglove.FrameTransforms: ned -> base_link -> camera
SIM_STATE = "/sim/state"                # ground truth, for evaluation only
SIM_POSE = "/sim/pose"                  # foxglove.PoseInFrame from sim/state
SIM_STEP = "/sim/step"
SIM_RESET = "/sim/reset"                # the reset replies
SIM_THRUSTERS = "/sim/thrusters"
VEHICLE_POSE = "/vehicle/pose"          # foxglove.PoseInFrame from MAVLink telemetry
MAVLINK_IN_PREFIX = "/mavlink/in/"
MAVLINK_OUT_PREFIX = "/mavlink/out/"

# --- what the agent did ---------------------------------------------------------------
DETECTION = "/perception/detection"
FEATURES = "/agent/features"
ACTION_PROBABILITIES = "/agent/action_probabilities"
ACTION = "/agent/action"
COMMAND = "/agent/command"
LATENCY = "/agent/latency"
REWARD = "/agent/reward"
EPISODE = "/agent/episode"
WEIGHTS = "/agent/weights"
LINK = "/agent/link"                    # link events: connected, vehicle_lost, drops, ...
LEARNER = "/agent/learner"              # learner events: checkpoints, skipped updates

# --- the emulator's live view (--foxglove): ground truth, never in the agent's log -------
TRUTH_STATE = "/truth/state"            # sim/state as the emulator publishes it (JSON)
TRUTH_POSE = "/truth/pose"              # foxglove.PoseInFrame in ned: the true vehicle pose
TRUTH_TARGET = "/truth/target"          # foxglove.PoseInFrame in ned: the target's position
TRUTH_SCENE = "/truth/scene"            # foxglove.SceneUpdate: the target, a sphere to size
TRUTH_IMAGE = "/truth/camera/image"     # foxglove.CompressedImage, as put on Zenoh
TRUTH_CALIBRATION = "/truth/camera/calibration"  # foxglove.CameraCalibration
TRUTH_TRANSFORMS = "/truth/tf"          # foxglove.FrameTransforms: ned -> base_link -> camera

AGENT_METADATA = "garbi-agent"
SUMMARY_METADATA = "garbi-agent-summary"

EPISODE_START, EPISODE_END, EPISODE_ABORTED = "start", "end", "aborted"


def mavlink_in(message_type: str) -> str:
    return MAVLINK_IN_PREFIX + message_type


def mavlink_out(message_type: str) -> str:
    return MAVLINK_OUT_PREFIX + message_type


def is_mavlink(topic: str) -> bool:
    return topic.startswith((MAVLINK_IN_PREFIX, MAVLINK_OUT_PREFIX))


# --- encoding ---------------------------------------------------------------------------
def finite(obj: Any) -> Any:
    """JSON has no NaN or infinity: they become null, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


_COMPACT = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
"""``json.dumps(obj, separators=(",", ":"), allow_nan=False)`` without building an encoder
per call (the same bytes; a few microseconds per record, some twenty records per step)."""


def encode_record(obj: dict[str, Any]) -> bytes:
    """A JSON record as the dive log and the live view carry it: compact UTF-8, NaN and
    infinity as null."""
    try:  # fast path: nothing to sanitise
        return _COMPACT(obj).encode()
    except ValueError:
        return json.dumps(finite(obj), separators=(",", ":")).encode()


def json_schema_for(example: dict[str, Any], title: str) -> dict[str, Any]:
    """A JSON Schema describing the shape of ``example`` (types of its top-level fields)."""

    def kind(value: Any) -> dict[str, Any]:
        if isinstance(value, bool):
            return {"type": "boolean"}
        if isinstance(value, int):
            return {"type": "integer"}
        if isinstance(value, float):
            return {"type": ["number", "null"]}
        if isinstance(value, str):
            return {"type": "string"}
        if isinstance(value, list | tuple):
            items = kind(value[0]) if value else {}
            return {"type": "array", "items": items}
        if isinstance(value, dict):
            return {"type": "object", "properties": {k: kind(v) for k, v in value.items()}}
        return {}

    schema = kind(example)
    schema["title"] = title
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


# --- record builders --------------------------------------------------------------------
def event_record(event: str, wall_time_ns: int, step: int, episode: int,
                 detail: dict[str, Any]) -> dict[str, Any]:
    """``/agent/link`` and ``/agent/learner``: ``detail`` is kept as a JSON string so the
    channel keeps one schema whatever the event carries."""
    return {"event": event, "wall_time_ns": wall_time_ns, "step": step, "episode": episode,
            "detail": json.dumps(detail)}


def episode_record(event: str, *, episode: int, reset_seed: int | None, reset: bool,
                   step: int, wall_time_ns: int, episode_return: float, steps: int,
                   success: bool, reason: str) -> dict[str, Any]:
    """``/agent/episode``: ``start``, ``end`` or ``aborted``. Start and end of an episode
    carry the same ``reset_seed`` and ``reset``; ``reset_seed`` is -1 when the reset had
    no seed (a planned target, or no sim/reset at all)."""
    return {"event": event, "episode": episode,
            "reset_seed": -1 if reset_seed is None else reset_seed, "reset": reset,
            "step": step, "wall_time_ns": wall_time_ns, "return": episode_return,
            "steps": steps, "success": success, "reason": reason}


def command_record(step: int, episode: int, action: int, surge: float, yaw: float,
                   msg: Any, sent_ns: int) -> dict[str, Any]:
    return {"step": step, "episode": episode, "action": action, "surge": surge, "yaw": yaw,
            "x": msg.x, "y": msg.y, "z": msg.z, "r": msg.r, "sent_ns": sent_ns}


def features_record(step: int, episode: int, observation, visible: bool,
                    frame_seq: int) -> dict[str, Any]:
    return {"step": step, "episode": episode, "f_x": observation[0], "f_y": observation[1],
            "df_x_dt": observation[2], "df_y_dt": observation[3], "visible": visible,
            "frame_seq": frame_seq}


def probabilities_record(step: int, episode: int, probs) -> dict[str, Any]:
    return {"step": step, "episode": episode, "probabilities": [float(p) for p in probs]}


def action_record(step: int, episode: int, action: int, uniform: float,
                  greedy: bool) -> dict[str, Any]:
    return {"step": step, "episode": episode, "action": action, "uniform": uniform,
            "greedy": greedy}


def latency_record(step: int, episode: int, frame_seq: int, capture_to_command_ms: float,
                   arrival_to_command_ms: float, marker_to_command_ms: float | None,
                   lockstep: bool) -> dict[str, Any]:
    return {"step": step, "episode": episode, "frame_seq": frame_seq,
            "capture_to_command_ms": capture_to_command_ms,
            "arrival_to_command_ms": arrival_to_command_ms,
            "marker_to_command_ms": marker_to_command_ms, "lockstep": lockstep}


def reward_record(step: int, episode: int, reward: float, event: str, episode_return: float,
                  success: bool, timeout: bool) -> dict[str, Any]:
    return {"step": step, "episode": episode, "reward": reward, "event": event,
            "return": episode_return, "success": success, "timeout": timeout}


def weights_record(step: int, episode: int, theta, norm: float, trace_norm: float,
                   skipped_updates: int) -> dict[str, Any]:
    return {"step": step, "episode": episode, "theta": [float(v) for v in theta],
            "norm": norm, "trace_norm": trace_norm, "skipped_updates": skipped_updates}


def detection_record(seq: int, sim_time_s: float, reset_count: int, capture_ns: int,
                     arrival_ns: int, processing_us: float, used: bool,
                     detection: dict[str, Any]) -> dict[str, Any]:
    return {"seq": seq, "sim_time_s": sim_time_s, "reset_count": reset_count,
            "capture_ns": capture_ns, "arrival_ns": arrival_ns,
            "processing_us": processing_us, "used": used, **detection}
