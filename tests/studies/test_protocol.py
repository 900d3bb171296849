"""The measurement protocol (studies/protocol/run.py) and its statistics (garbi_hil/stats.py)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from garbi_hil import stats
from garbi_hil.core import task
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from studies.protocol import run as protocol

REPO = Path(__file__).resolve().parents[2]


def test_paired_difference_counts_and_intervals():
    a = np.array([-10.0, -12.0, -30.0, -9.0, -15.0, -11.0])
    b = np.array([-11.0, -12.0, -32.0, -10.0, -14.0, -13.0])
    got = stats.paired_difference(a, b)
    assert got["mean_difference"] == pytest.approx(np.mean(a - b))
    assert (got["wins"], got["ties"], got["losses"]) == (4, 1, 1)
    lo, hi = got["difference_ci95_bootstrap"]
    assert lo <= got["mean_difference"] <= hi
    # the same data gives the same interval to the last digit (the bootstrap is seeded)
    assert stats.paired_difference(a, b)["difference_ci95_bootstrap"] == [lo, hi]
    with pytest.raises(ValueError):
        stats.paired_difference(a, b[:-1])


def test_a_clear_shift_excludes_zero_and_noise_does_not():
    rng = np.random.default_rng(1)
    base = rng.normal(-20.0, 10.0, 1000)
    assert stats.paired_difference(base + 0.5, base)["excludes_zero"]
    noise = stats.paired_difference(base + rng.normal(0.0, 5.0, 1000), base)
    # pure noise around zero: the interval straddles it (seeded data, so this is fixed)
    assert noise["difference_ci95_bootstrap"][0] < 0.0 < noise["difference_ci95_bootstrap"][1]
    assert not noise["excludes_zero"]


def test_seed_summary_is_robust_to_a_stuck_seed():
    got = stats.seed_summary([-18.0, -17.5, -18.2, -17.9, -42.0])
    assert got["median"] == -18.0
    assert got["iqr"] == [-18.2, -17.9]
    assert got["mean"] == pytest.approx(-22.72)
    lo, hi = got["mean_ci95_bootstrap"]
    assert lo < got["median"] and hi <= -17.5
    assert stats.seed_summary([])["seeds"] == 0


def test_band_starts_follow_the_reward_rules_edge():
    params = GarbiParams()
    half = params.camera.half_hfov_rad
    edge = params.task.edge_fy_abs_min
    start = VehicleState()
    inside = task.target_from_polar(start, (edge + 0.02) * half, 2.0, params)
    outside = task.target_from_polar(start, (edge - 0.02) * half, 2.0, params)
    mirrored = task.target_from_polar(start, -(edge + 0.02) * half, 2.0, params)
    got = protocol.band_starts(np.array([inside, outside, mirrored]), params)
    assert got.tolist() == [True, False, True]


def test_the_planner_set_is_the_optimum_tables_targets():
    ts = protocol.target_set("planner", GarbiParams())
    with (REPO / "docs/results/optimum.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == len(ts.targets) == protocol.TARGETS_PER_SET
    stored = np.array([[float(r["target_x_m"]), float(r["target_y_m"])] for r in rows])
    # the same starts: optimum.csv was drawn with the C library's cos and sin, the targets
    # now with portable_math's, which may differ in the last bit (issue 16)
    assert np.allclose(stored, ts.targets, rtol=0.0, atol=1e-12)
    held = protocol.target_set("held-out", GarbiParams())
    assert not np.array_equal(held.targets, ts.targets)


def run_protocol(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "studies.protocol.run", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_the_protocol_writes_paired_results_with_provenance(tmp_path):
    out = tmp_path / "protocol"
    done = run_protocol("--shipped", "--hand-rule", "--baseline", "hand rule",
                        "--targets", "30", "--repeats", "2", "--out", str(out))
    assert done.returncode == 0, done.stderr
    record = json.loads((out / "summary.json").read_text())
    assert record["command"].startswith("python -m studies.protocol.run")
    assert record["machine"]["cpu"] is not None and record["code_version"]
    summary = record["results"]["summary"]
    assert set(summary) == {"planner", "held-out"}
    for per_mode in summary.values():
        assert set(per_mode) == {"greedy", "sampled"}
        # the hand rule is deterministic: its sampled returns are its greedy ones
        hand = [per_mode[m]["contenders"]["hand rule"]["all"]["mean_return"]
                for m in ("greedy", "sampled")]
        assert hand[0] == hand[1]
        paired = per_mode["greedy"]["paired_against_hand rule"]["shipped"]
        parts = paired["band"]["targets"] + paired["outside_band"]["targets"]
        assert parts == paired["all"]["targets"] == 30
    with (out / "per_target.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 2 * 2 * 30
    assert {"shipped", "hand rule", "band_start"} <= set(rows[0])


@pytest.mark.parametrize("args", [("--policy", "no-equals-sign", "--out", "x"),
                                  ("--policy", "p=/nonexistent/policy.npz", "--out", "x"),
                                  ("--shipped", "--baseline", "nobody", "--out", "x")])
def test_bad_arguments_get_one_line_and_exit_2(tmp_path, args):
    done = run_protocol(*args, timeout=60)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("studies.protocol.run: error: ")


def test_cmaes_search_keeps_the_network_and_never_scores_below_its_start(tmp_path):
    """A tiny CMA-ES run: a policy the agent can load (same 4-3-4 network, inputs and
    actions), scored on the training targets at least as well as its start, with the
    training set's seed recorded and disjoint from the protocol's sets."""
    pytest.importorskip("cma")
    from garbi_hil.io.policy_file import load_policy, shipped_policy_path
    from studies.policy_search import cmaes
    out = tmp_path / "cmaes"
    done = subprocess.run([sys.executable, "-m", "studies.policy_search.cmaes",
                           "--evaluations", "16", "--popsize", "8", "--train-targets", "40",
                           "--jobs", "1",
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr
    found, shipped = load_policy(out / "policy.npz"), load_policy(shipped_policy_path())
    assert found.shape == shipped.shape and found.obs_scale == shipped.obs_scale
    record = json.loads((out / "summary.json").read_text())
    assert record["result"]["best_score"] >= record["result"]["start_score"]
    assert record["config"]["train_seed"] == cmaes.TRAIN_SEED
    assert cmaes.TRAIN_SEED not in protocol.TARGET_SETS.values()
    # the score it reports is the policy's own mean greedy return on those targets
    params = GarbiParams()
    from garbi_hil.train import fastmodel
    targets = fastmodel.common_targets(params, cmaes.TRAIN_SEED, 40)
    got = cmaes.greedy_returns(params, found.obs_scale, found.theta, targets).mean()
    assert got == pytest.approx(record["result"]["best_score"])


def test_cmaes_refuses_a_bad_start_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a policy")
    done = subprocess.run([sys.executable, "-m", "studies.policy_search.cmaes", "--start", str(bad),
                           "--out", str(tmp_path / "o")], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().startswith("studies.policy_search.cmaes: error: ")
