"""Online learning over the real link: weights change, checkpoints appear, --resume goes on,
and a non-finite update is skipped without ever poisoning the weights."""

from __future__ import annotations

import numpy as np
import pytest
from agent_harness import Link, Processes, run_agent

from garbi_hil.contract import log_topics as topics
from garbi_hil.io.policy_file import load_policy
from garbi_hil.review.reader import read_dive_log


@pytest.mark.timeout(120)
def test_learn_checkpoint_resume(tmp_path):
    ckpt = tmp_path / "learner.npz"
    link = Link()
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "5", log=tmp_path / "emu.log")
        first = run_agent(link, "--from-scratch", "--learn", "--alpha", "0.01",
                          "--checkpoint", str(ckpt), "--checkpoint-every", "0.2",
                          "--episodes", "3", "--seed", "5", "--weights-every", "20",
                          "--log", str(tmp_path / "a.mcap"), timeout=60)
        assert first.returncode == 0, first.stderr
        log_a = read_dive_log(tmp_path / "a.mcap")
        saved = load_policy(ckpt)
        state = saved.metadata["checkpoint"]
        snapshots = log_a.data(topics.WEIGHTS)
        assert len(snapshots) >= 2
        initial = np.array(snapshots[0]["theta"])
        assert not np.allclose(saved.theta, initial), "learning did not change the weights"
        np.testing.assert_allclose(saved.theta, snapshots[-1]["theta"])
        steps_a = state["steps_total"]
        assert steps_a == len(log_a.data(topics.REWARD)) and state["episodes"] == 3
        checkpoints = [e for e in log_a.data(topics.LEARNER) if e["event"] == "checkpoint"]
        assert any('"periodic"' in e["detail"] for e in checkpoints)
        assert '"exit"' in checkpoints[-1]["detail"]

        second = run_agent(link, "--learn", "--alpha", "0.01", "--resume",
                           "--checkpoint", str(ckpt), "--episodes", "2", "--seed", "5",
                           "--log", str(tmp_path / "b.mcap"), timeout=60)
        assert second.returncode == 0, second.stderr
    log_b = read_dive_log(tmp_path / "b.mcap")
    resumed = load_policy(ckpt).metadata["checkpoint"]
    assert resumed["steps_total"] == steps_a + len(log_b.data(topics.REWARD))
    assert resumed["episodes"] == 5
    # the resumed run started from the checkpoint's weights
    assert log_b.meta_json(topics.AGENT_METADATA, "config")["resume"] is True
    meta = topics.AGENT_METADATA
    np.testing.assert_allclose(log_b.meta_json(meta, "initial_theta"), saved.theta)
    assert log_b.meta_json(meta, "resumed") == {"steps_total": steps_a, "episodes": 3}
    first_b = log_b.data(topics.WEIGHTS)
    assert first_b and not np.allclose(first_b[-1]["theta"], saved.theta)


@pytest.mark.timeout(60)
def test_non_finite_update_is_skipped(tmp_path):
    ckpt = tmp_path / "learner.npz"
    link = Link()
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "3", log=tmp_path / "emu.log")
        done = run_agent(link, "--from-scratch", "--learn", "--alpha", "1e308",
                         "--checkpoint", str(ckpt), "--episodes", "1", "--seed", "3",
                         "--log", str(tmp_path / "n.mcap"), timeout=60)
    assert done.returncode == 0, done.stderr
    log = read_dive_log(tmp_path / "n.mcap")
    skipped = [e for e in log.data(topics.LEARNER)
               if e["event"] == "non_finite_update_skipped"]
    assert skipped, "an overflowing update was not reported"
    for snapshot in log.data(topics.WEIGHTS):
        assert np.all(np.isfinite(snapshot["theta"]))
    assert np.all(np.isfinite(load_policy(ckpt).theta))  # load_policy refuses NaN anyway


def test_learn_settings_follow_the_policy_unless_given():
    from garbi_hil.agent.cli import parse_config
    from garbi_hil.agent.runner import learner_settings
    from garbi_hil.io.policy_file import load_policy, shipped_policy_path

    shipped = load_policy(shipped_policy_path()).metadata
    got = learner_settings(parse_config(["--learn"]), shipped)
    assert (got.alpha, got.beta, got.reset_trace_each_episode, got.entropy_weight) == (
        1e-4, 0.97, True, 0.3)
    given = learner_settings(parse_config(["--learn", "--beta", "0.95", "--no-reset-trace",
                                           "--entropy", "0", "--alpha", "0.001"]), shipped)
    assert (given.alpha, given.beta, given.reset_trace_each_episode, given.entropy_weight) == (
        1e-3, 0.95, False, 0.0)
    paper = learner_settings(parse_config(["--learn"]), {})
    assert (paper.alpha, paper.beta, paper.reset_trace_each_episode, paper.entropy_weight) == (
        1e-4, 0.95, False, 0.0)
    resumed = learner_settings(parse_config(["--learn"]), {
        **shipped, "checkpoint": {"learner": {"alpha": 5e-4, "beta": 0.9,
                                              "reset_trace_each_episode": False,
                                              "baseline_rate": 0.0, "entropy_weight": 0.1}}})
    assert (resumed.alpha, resumed.beta, resumed.entropy_weight) == (5e-4, 0.9, 0.1)
