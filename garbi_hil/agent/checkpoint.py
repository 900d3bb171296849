"""Checkpoints: the learner written as a policy file, and read back for --resume.

A checkpoint is a policy file (usable with --policy) whose metadata holds a ``checkpoint``
object: trace, baseline, counters, the action sampler's random state and the learner's
settings. ``--resume`` refuses any of it that is not what :func:`save` writes (a NaN
baseline would silently stop learning; a negative counter would corrupt the resumed
totals), with one line and exit code 2.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.agent.clock import Clock
from garbi_hil.agent.errors import StartupError
from garbi_hil.core import olpomdp
from garbi_hil.io.policy_file import (
    Policy,
    PolicyFileError,
    load_policy,
    save_policy,
    validate_checkpoint_state,
)


@dataclass(frozen=True)
class Resume:
    """What a checkpoint continues: learner state, sampler state and the totals so far."""

    trace: np.ndarray
    baseline: float
    rng_state: dict[str, Any]
    steps_total: int
    episodes: int


def check_state(state: Any, n_params: int) -> Resume:
    """The checkpoint object of a policy's metadata, checked by the policy-file reader's
    own rules (``policy_file.validate_checkpoint_state``); raises PolicyFileError."""
    if not isinstance(state, dict):
        raise PolicyFileError("not a learner checkpoint (no checkpoint object)")
    validate_checkpoint_state(state, n_params)
    return Resume(trace=np.asarray(state["trace"], dtype=float),
                  baseline=float(state.get("baseline", 0.0)), rng_state=state["rng_state"],
                  steps_total=state["steps_total"], episodes=state["episodes"])


def load(path: Path) -> tuple[Policy, Resume]:
    """The policy and learner state of ``--resume``; StartupError with one line if bad."""
    if not path.is_file():
        raise StartupError(f"nothing to resume: checkpoint {path} does not exist")
    policy = load_policy(path)  # PolicyFileError -> exit 2
    try:
        return policy, check_state(policy.metadata.get("checkpoint"), policy.shape.n_params)
    except PolicyFileError as exc:
        raise StartupError(f"{path}: bad checkpoint state: {exc}") from None


class Checkpointer:
    """Writes the learner every ``--checkpoint-every`` seconds and at exit."""

    def __init__(self, path: str | None, every_s: float, clock: Clock):
        self.path = Path(path) if path else None
        self.every_s = every_s
        self.clock = clock
        self.next_s = clock.monotonic() + every_s

    def due(self) -> bool:
        return self.path is not None and self.clock.monotonic() >= self.next_s

    def save(self, policy: Policy, learner: olpomdp.OlpomdpState, rng: np.random.Generator,
             learner_config: olpomdp.OlpomdpConfig, steps_total: int, episodes: int,
             source_sha256: str | None, skipped_updates: int) -> dict[str, Any]:
        """Write atomically; returns the checkpoint object. Raises OSError."""
        assert self.path is not None
        state = {"trace": [float(v) for v in learner.trace],
                 "baseline": float(learner.baseline),
                 "steps_total": steps_total, "episodes": episodes,
                 "rng_state": rng.bit_generator.state,
                 "learner": dataclasses.asdict(learner_config),
                 "saved_utc": self.clock.utc(),
                 "source_policy_sha256": source_sha256,
                 "skipped_updates": skipped_updates}
        save_policy(self.path, dataclasses.replace(policy, theta=np.array(learner.theta)),
                    extra={"checkpoint": state})
        self.next_s = self.clock.monotonic() + self.every_s
        return state
