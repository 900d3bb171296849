"""Seeded lockstep dives are deterministic: the exact outcome of two reference dives.

The values were recorded with the agent as it was before it was split into rooms (one
985-line runner) and must not change with refactoring: emulator ``--lockstep --seed 11``,
agent ``--policy <shipped> --episodes 6 --seed 11``, without and with ``--learn``."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from agent_harness import Link, Processes, run_agent

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes
from garbi_hil.io.policy_file import shipped_policy_path
from garbi_hil.review.reader import read_dive_log

EPISODES = [(-16, 17, True), (-22, 23, True), (-9, 10, True), (-16, 17, True),
            (-11, 12, True), (-14, 15, True)]
ACTIONS_SHA = "3f70e82a53394501aeb7c83d33545737cc417ae94f397758706cb0264ef96ac4"
LEARN_ACTIONS_SHA = "1335c309ed6cc03ddb4eea12e7d3c0d7ea84048620602455586efc1197742138"
# The final weights of the learning dive, since issue 16: the policy's forward pass and
# gradients sum in a fixed order with portable_math's tanh, exp and log (no BLAS, no NumPy
# SIMD transcendentals), so they are the same on every CPU. The episodes and the actions
# did not change; the weights before (0cd3f38a...) were those of an Intel Xeon's BLAS and
# NumPy paths, and an AMD EPYC gave others.
LEARN_THETA_SHA = "39fdea4f567b4ab3f20bb9a5978f7994dec689f21e7b0581d9b2d0bef744b4c6"


def golden_dive(tmp_path, *extra):
    link = Link()
    path = tmp_path / "golden.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "11", log=tmp_path / "emu.log")
        done = run_agent(link, "--policy", str(shipped_policy_path()), "--episodes", "6",
                         "--seed", "11", "--log", str(path), *extra, timeout=120)
    assert done.returncode == 0, done.stderr
    log = read_dive_log(path)
    # a clean link: nothing the vehicle sent may be taken for bad input (the reset's own
    # sim/step marker once was)
    summary = {k: json.loads(v) for k, v in log.metadata[topics.SUMMARY_METADATA].items()
               if k in ("bad_input", "bad_input_total", "marker_timeouts", "stale_steps")}
    assert summary["bad_input_total"] == 0, summary["bad_input"]
    assert summary["marker_timeouts"] == 0 and summary["stale_steps"] == 0
    got = [(e.episode_return, e.steps, e.success) for e in episodes(log)]
    actions = [a["action"] for a in log.data(topics.ACTION)]
    return log, got, hashlib.sha256(json.dumps(actions).encode()).hexdigest()


@pytest.mark.timeout(150)
def test_golden_dive(tmp_path):
    _, got, actions_sha = golden_dive(tmp_path)
    assert got == EPISODES
    assert actions_sha == ACTIONS_SHA


@pytest.mark.timeout(150)
def test_golden_learning_dive(tmp_path):
    log, got, actions_sha = golden_dive(tmp_path, "--learn", "--weights-every", "25")
    assert got == EPISODES
    assert actions_sha == LEARN_ACTIONS_SHA
    theta = np.asarray(log.data(topics.WEIGHTS)[-1]["theta"], float)
    assert hashlib.sha256(theta.tobytes()).hexdigest() == LEARN_THETA_SHA
