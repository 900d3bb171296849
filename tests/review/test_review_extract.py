"""garbi-log extract-policy: a snapshot of a learn-mode dive becomes a policy file that
load_policy accepts and garbi-agent flies."""

from __future__ import annotations

import numpy as np
import pytest
from agent_harness import Link, Processes, run_agent

from garbi_hil.contract import log_topics as topics
from garbi_hil.io.policy_file import load_policy
from garbi_hil.review import cli
from garbi_hil.review.extract import extract_policy, score, snapshots
from garbi_hil.review.reader import read_dive_log, read_log


@pytest.mark.timeout(120)
def test_last_snapshot_to_policy_and_fly_it(learn, tmp_path, capsys):
    out = tmp_path / "last.npz"
    assert cli.main(["extract-policy", str(learn.log), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    policy = load_policy(out)
    log = read_dive_log(learn.log)
    last = log.data(topics.WEIGHTS)[-1]
    np.testing.assert_array_equal(policy.theta, last["theta"])
    assert not np.allclose(policy.theta, log.meta_json("garbi-agent", "initial_theta"))
    source = load_policy(learn.policy)
    assert policy.obs_scale == source.obs_scale and policy.actions == source.actions
    meta = policy.metadata
    assert meta["source_log"]["name"] == learn.log.name
    assert meta["snapshot"]["which"] == "last" and meta["snapshot"]["step"] == last["step"]
    assert meta["snapshot"]["time_utc"].endswith("Z") and meta["code_version"]
    assert meta["source_code_version"] == log.metadata["garbi-agent"]["code_version"]
    assert "checkpoint" not in meta  # not mistaken for a learner checkpoint

    # garbi-agent flies it: a short lockstep dive
    flown = tmp_path / "flown.mcap"
    link = Link()
    with Processes() as procs:
        emu = procs.emulator(link, "--lockstep", "--seed", "14", log=tmp_path / "emu.log")
        done = run_agent(link, "--policy", str(out), "--episodes", "2", "--seed", "14",
                         "--greedy", "--log", str(flown), timeout=60)
    assert emu.poll() is not None
    assert done.returncode == 0, done.stderr
    dive = read_dive_log(flown)
    assert dive.complete
    assert len([e for e in dive.data(topics.EPISODE) if e["event"] == "end"]) == 2
    assert dive.metadata["garbi-agent"]["policy_path"] == str(out)

    # that dive did not learn: nothing to extract, exit 2, one line
    assert cli.main(["extract-policy", str(flown), "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no weight snapshots" in err
    assert "not a --learn dive" in err and not (tmp_path / "x.npz").exists()


@pytest.mark.timeout(120)
def test_best_snapshot_by_the_episodes_that_follow(learn, tmp_path):
    log = read_log(learn.log, [topics.WEIGHTS, topics.EPISODE])
    snaps = snapshots(log)
    window = 3
    score(snaps, log, window)
    result = extract_policy(learn.log, tmp_path / "best.npz", "best", window, log=log)
    best = [s for s in snaps if s.index == result["index"]][0]
    assert best.scored_episodes == window
    assert best.score == max(s.score for s in snaps if s.scored_episodes == window)
    # the score is the mean return of the next `window` finished episodes
    ends = [e for e in log.data(topics.EPISODE) if e["event"] == "end"]
    starts = [e for e in log.data(topics.EPISODE) if e["event"] == "start"]
    following = [end["return"] for start, end in zip(starts, ends, strict=True)
                 if start["step"] >= best.step][:window]
    assert best.score == pytest.approx(np.mean(following))
    policy = load_policy(tmp_path / "best.npz")
    np.testing.assert_array_equal(policy.theta, best.theta)
    assert policy.metadata["snapshot"]["score_window"] == window
    assert policy.metadata["return_achieved"] == pytest.approx(best.score)


@pytest.mark.timeout(120)
def test_extract_from_a_sigkilled_learn_dive(killed, tmp_path, capsys):
    out = tmp_path / "k.npz"
    assert cli.main(["extract-policy", str(killed.log), "--out", str(out)]) == 0
    assert "TRUNCATED" in capsys.readouterr().err
    assert load_policy(out).metadata["source_log"]["complete"] is False
