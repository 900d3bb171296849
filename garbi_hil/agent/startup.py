"""Set-up: options checked, the policy (or checkpoint) loaded, and everything it says used.

A policy file is more than its weights: the network shape, the observation scaling, the
action table, the task it was trained on (``training.params.task``: reward rules, lost-target
convention, derivative filter) and the learner settings (``training.learner``, or a
checkpoint's ``learner``) all come from it, unless an option overrides them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.agent import camera_source, checkpoint
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.errors import LinkError, StartupError
from garbi_hil.agent.link import mavlink_url
from garbi_hil.core import olpomdp
from garbi_hil.core import policy as mlp
from garbi_hil.core.params import GarbiParams, TaskParams
from garbi_hil.io.policy_file import Policy, load_policy, shipped_policy_path


@dataclass(frozen=True)
class Setup:
    """Everything decided before the link is opened."""

    config: AgentConfig
    params: GarbiParams
    """The model, camera and task the agent runs: the policy's actions and trained task."""
    policy: Policy
    policy_path: Path | None
    policy_sha256: str | None
    learner_config: olpomdp.OlpomdpConfig
    scale: np.ndarray
    """The policy's observation scaling."""
    reset_plan: list[dict[str, Any]]
    episode_limit: int | None
    resume: checkpoint.Resume | None
    camera: camera_source.CameraSpec = camera_source.CameraSpec("zenoh")
    """Where frames come from (``--camera``)."""
    intrinsics: camera_source.Intrinsics | None = None
    """``--camera-intrinsics``; None: GARBI's camera model."""


def learner_settings(cfg: AgentConfig, policy_metadata: dict) -> olpomdp.OlpomdpConfig:
    """OLPOMDP settings for --learn: each option the user gave, else what a checkpoint or the
    policy's training recorded (so online learning continues the set-up that made the
    policy), else the paper's values. ``baseline_rate`` has no option: it always comes from
    the record."""
    checkpoint_state = policy_metadata.get("checkpoint")
    training = policy_metadata.get("training")
    recorded: dict[str, Any] = {}
    if isinstance(training, dict):
        if isinstance(training.get("learner"), dict):
            recorded.update(training["learner"])
        if training.get("chosen_beta") is not None:
            recorded["beta"] = training["chosen_beta"]
    if isinstance(checkpoint_state, dict) and isinstance(checkpoint_state.get("learner"), dict):
        recorded.update(checkpoint_state["learner"])
    paper = olpomdp.OlpomdpConfig()

    def pick(given, key):
        return given if given is not None else recorded.get(key, getattr(paper, key))

    return olpomdp.OlpomdpConfig(
        alpha=float(pick(cfg.alpha, "alpha")), beta=float(pick(cfg.beta, "beta")),
        reset_trace_each_episode=bool(pick(cfg.reset_trace, "reset_trace_each_episode")),
        baseline_rate=float(pick(None, "baseline_rate")),
        entropy_weight=float(pick(cfg.entropy, "entropy_weight")))


def trained_task(policy_metadata: dict, default: TaskParams) -> TaskParams:
    """The task the policy was trained on, if its metadata records one."""
    training = policy_metadata.get("training")
    params = training.get("params") if isinstance(training, dict) else None
    task = params.get("task") if isinstance(params, dict) else None
    if task is None:
        return default
    if not isinstance(task, dict):
        raise ValueError("training.params.task is not an object")
    known = {f.name for f in fields(TaskParams)}
    unknown = set(task) - known
    if unknown:
        raise ValueError(f"training.params.task has unknown fields {sorted(unknown)}")
    try:
        return TaskParams(**task)
    except TypeError as exc:
        raise ValueError(f"training.params.task: {exc}") from None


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


def _check_options(cfg: AgentConfig) -> None:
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
    if not (math.isfinite(cfg.episode_pause) and cfg.episode_pause >= 0):
        raise StartupError("--episode-pause must be a finite number of seconds, zero or more")
    if cfg.start_frames < 1:
        raise StartupError("--start-frames must be at least 1")
    if not (math.isfinite(cfg.lost_timeout) and cfg.lost_timeout > 0):
        raise StartupError("--lost-timeout must be a finite, positive number of seconds")
    for flag, value in (("--sysid", cfg.sysid), ("--compid", cfg.compid),
                        ("--target-system", cfg.target_system),
                        ("--target-component", cfg.target_component)):
        if not 1 <= value <= 255:
            raise StartupError(f"{flag} must lie in [1, 255] (a MAVLink id)")
    if cfg.go_button is not None and not 0 <= cfg.go_button <= 15:
        raise StartupError("--go-button must lie in [0, 15]")
    if cfg.camera != "zenoh" and cfg.clock == "lockstep":
        raise StartupError(f"--camera {cfg.camera} runs in real time; lockstep needs the "
                           "JPEG contract (--camera zenoh)")


def prepare(cfg: AgentConfig, params: GarbiParams | None = None) -> Setup:
    """Check the options and load the policy; raises StartupError or PolicyFileError.
    ``Setup.config`` has ``--link`` in pymavlink's form (``link.mavlink_url``)."""
    _check_options(cfg)
    try:
        cfg = dataclasses.replace(cfg, link=mavlink_url(cfg.link))
    except LinkError as exc:  # before any log is written or socket opened
        raise StartupError(str(exc)) from exc
    camera = camera_source.parse_camera(cfg.camera)
    intrinsics = camera_source.load_intrinsics(cfg.camera_intrinsics)
    params = params or GarbiParams()
    reset_plan = load_reset_plan(cfg.resets) if cfg.resets else []
    if reset_plan and not cfg.reset:
        raise StartupError("--resets needs sim/reset: drop --no-reset")
    episode_limit = cfg.episodes if cfg.episodes is not None else (
        len(reset_plan) if reset_plan else None)
    resume = None
    if cfg.resume:
        path: Path | None = Path(cfg.checkpoint)
        policy, resume = checkpoint.load(path)
    elif cfg.from_scratch:
        shape = mlp.PolicyShape()
        theta = mlp.initial_theta(np.random.default_rng(cfg.seed), shape)
        policy = Policy(theta=theta, shape=shape, actions=params.actions,
                        metadata={"origin": f"from scratch, seed {cfg.seed}"})
        path = None
    else:
        path = Path(cfg.policy) if cfg.policy else shipped_policy_path()
        policy = load_policy(path)
    try:
        task = trained_task(policy.metadata, params.task)
    except ValueError as exc:
        raise StartupError(f"{path or 'policy'}: {exc}") from exc
    try:
        learner_config = learner_settings(cfg, policy.metadata)
    except ValueError as exc:
        raise StartupError(str(exc)) from exc
    return Setup(config=cfg, params=params.replace(actions=policy.actions, task=task),
                 policy=policy, policy_path=path,
                 policy_sha256=hashlib.sha256(path.read_bytes()).hexdigest() if path else None,
                 learner_config=learner_config,
                 scale=np.asarray(policy.obs_scale, dtype=float), reset_plan=reset_plan,
                 episode_limit=episode_limit, resume=resume, camera=camera,
                 intrinsics=intrinsics)
