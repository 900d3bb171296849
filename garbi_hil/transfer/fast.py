"""Setting (a): the fast simulator, i.e. the core model with exact features, no images."""

from __future__ import annotations

import numpy as np

from garbi_hil.core import sim
from garbi_hil.core.training import evaluate_episode
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.io.policy_file import Policy
from garbi_hil.train.evaluate import params_for, policy_config
from garbi_hil.transfer.stats import EpisodeResult
from garbi_hil.transfer.targets import Target

ACTION_SEED_OFFSET = 1_000_003
"""Action sampling of target i in the simulator uses ``LegacyUniforms(seed + offset + i)``:
a stream of its own, apart from the ones that placed the targets."""


def run_fast(policy: Policy, targets: list[Target], seed: int,
             greedy: bool = False) -> list[EpisodeResult]:
    """One episode per target with the reference core (``garbi_hil.core.sim``)."""
    params = params_for(policy)
    config = policy_config(policy)
    out = []
    for t in targets:
        source = sim.LegacyUniforms(seed + ACTION_SEED_OFFSET + t.index)
        start = sim.place(VehicleState(), t.xy, params, source)
        ret, steps, success, rows = evaluate_episode(policy.theta, start, source, params,
                                                     config, greedy)
        out.append(EpisodeResult(t.index, float(ret), int(steps), bool(success),
                                 np.asarray(rows[:, :2], dtype=float)))
    return out
