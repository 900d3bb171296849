"""The dives of the adapt study (``studies.adapt.run``): which settings, seeds and modes, the
targets each dive goes to, and the fresh weights of part scratch. Its run, its report and its
fast-simulator twin all read these from here."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from garbi_hil.core.params import GarbiParams
from garbi_hil.policy_file import Policy
from garbi_hil.transfer.targets import seeded_targets

MATCHED = "matched"
PRESETS = ("latency-100ms", "heavy", "weak-thrusters", "camera-noise")
TARGET_SEED_STRIDE = 1_000_000
"""Seed s of part P places target i where sim/reset {"seed": base(P) + s * stride + i} would."""
TARGET_BASE = {"adapt": 1, "scratch": 500_000}
EPISODE_FIELDS = ("episode", "return", "steps", "success", "true_success")


@dataclass(frozen=True)
class Dive:
    part: str
    """"adapt" (from the shipped policy) or "scratch" (fresh weights)."""
    setting: str
    """"matched" or an emulator mismatch preset."""
    seed: int
    """Agent and emulator seed, and the index of the target set."""
    learn: bool
    alpha: float | None
    """--alpha of the agent; None: as the policy was trained (shipped: 1e-4)."""
    episodes: int

    @property
    def mode(self) -> str:
        if not self.learn:
            return "fixed"
        return "learn" if self.alpha is None else f"learn-a{self.alpha:g}"

    def folder(self, out: Path) -> Path:
        return out / self.part / self.setting / f"seed{self.seed}" / self.mode

    @property
    def target_seed(self) -> int:
        return TARGET_BASE[self.part] + self.seed * TARGET_SEED_STRIDE


def targets_of(dive: Dive, params: GarbiParams):
    return seeded_targets(dive.episodes, dive.target_seed, params)


def trainer_seed(seed: int) -> int:
    """The seed ``garbi-train --seed 0`` gives its run number ``seed``."""
    from garbi_hil.train.runner import run_seed
    return run_seed(0, seed)


def scratch_policy(seed: int) -> Policy:
    """Weights exactly as the faithful trainer's run ``seed`` starts (its first uniforms),
    raw inputs, no training record: the agent then learns with the paper's settings
    (alpha 1e-4, beta 0.95, trace never reset, no entropy), as ``--variant faithful``."""
    from garbi_hil.core.sim import LegacyUniforms
    from garbi_hil.core.training import initial_theta
    from garbi_hil.train.variants import get_variant

    variant = get_variant("faithful")
    theta = initial_theta(LegacyUniforms(trainer_seed(seed)), variant.policy)
    return Policy(theta=theta, shape=variant.policy.shape, obs_scale=variant.policy.obs_scale,
                  actions=variant.params.actions,
                  metadata={"origin": f"garbi-train --variant faithful --seed 0, run {seed} "
                                      f"initial weights (trainer seed {trainer_seed(seed)})"})
