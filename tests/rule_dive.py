"""The hand-written rule as a policy file, and the exact outcomes of its seeded lockstep
dive, shared by the dive, fault, pilot and BlueOS tests."""

from __future__ import annotations

from pathlib import Path

from garbi_hil.contract.episodes import episodes
from garbi_hil.io.policy_file import save_policy
from garbi_hil.train.evaluate import hand_rule_network

RULE_EPISODES = 16


RULE_OUTCOMES = [(-9, 10), (-186, 73), (-9, 10), (-47, 48), (-28, 29), (-12, 13), (-64, 65),
                 (-41, 42), (-185, 72), (-76, 77), (-50, 32), (-11, 12), (-47, 48), (-72, 16),
                 (-14, 15), (-61, 62)]
"""(return, steps) of each seeded lockstep episode with the hand-written rule, all successes:
a lockstep dive is deterministic, so its outcome is exact."""


def outcomes(log) -> list[tuple[int, int]]:
    eps = episodes(log)
    assert all(e.success for e in eps), [e.outcome for e in eps]
    return [(int(e.episode_return), e.steps) for e in eps]


def rule_policy(path: Path) -> Path:
    """docs/task.md's hand-written rule in the 4-3-4 net, as a policy file."""
    return save_policy(path, hand_rule_network(), extra={"origin": "hand-written rule (tests)"})


