"""The compiled kernel against the pure core, reproducibility, learning, and garbi-train."""

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from garbi_hil.core import training
from garbi_hil.core.olpomdp import OlpomdpConfig
from garbi_hil.core.params import GarbiParams, TaskParams, VehicleParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.io.policy_file import load_policy
from garbi_hil.train import runner
from garbi_hil.train.variants import get_variant

CASES = {
    "faithful": (GarbiParams(), OlpomdpConfig(), PolicyConfig()),
    "trace reset, beta 0.97, scaled inputs": (
        GarbiParams(), OlpomdpConfig(beta=0.97, reset_trace_each_episode=True),
        PolicyConfig(obs_scale=(6.0, 3.0, 1.0, 1.0), init_scale=0.5)),
    "noise, baseline, lost f_x far, dead band, camera offset": (
        GarbiParams(task=TaskParams(feature_noise_std=0.02, lost_fx_far=True),
                    vehicle=VehicleParams(thruster_dead_band=0.25)).replace(
            camera=replace(GarbiParams().camera, forward_offset_m=0.4)),
        OlpomdpConfig(alpha=1e-3, baseline_rate=0.01), PolicyConfig()),
    "entropy term": (GarbiParams(), OlpomdpConfig(entropy_weight=3.0,
                                                  reset_trace_each_episode=True),
                     PolicyConfig(obs_scale=(3.0, 3.0, 1.0, 1.0))),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_kernel_matches_pure_core_step_for_step(case):
    params, learner, policy = CASES[case]
    seed, episodes = 11, 12
    trace = []
    ref = training.train_run(seed, episodes, params, learner, policy,
                             on_step=lambda t, obs, probs, a, r, th: trace.append(r))
    returns, steps, successes, theta = runner.one_run(seed, episodes, params, learner, policy)
    assert np.array_equal(steps, ref.steps)
    assert np.array_equal(returns, ref.returns.astype(np.float32))
    assert np.array_equal(successes, ref.successes)
    assert theta == pytest.approx(ref.theta, abs=1e-9)
    assert len(trace) == steps.sum() > 100


def test_frozen_kernel_evaluation_matches_core_and_keeps_weights():
    params, policy = GarbiParams(), PolicyConfig()
    theta0 = np.random.default_rng(3).normal(size=31)
    returns, steps, _, theta = runner.one_run(5, 5, params, None, policy, theta=theta0)
    assert np.array_equal(theta, theta0)
    from garbi_hil.core import sim
    source = sim.LegacyUniforms(5)
    for episode in range(5):
        start = sim.start_episode(source, params)
        ret, n, _, _ = training.evaluate_episode(theta0, start, source, params, policy)
        assert (ret, n) == (returns[episode], steps[episode])


def test_same_seed_same_results_single_and_parallel():
    params, learner, policy = GarbiParams(), OlpomdpConfig(reset_trace_each_episode=True), \
        PolicyConfig()
    a = runner.one_run(123, 300, params, learner, policy)
    b = runner.one_run(123, 300, params, learner, policy)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = runner.one_run(124, 300, params, learner, policy)
    assert not np.array_equal(a[0], c[0])
    e1 = runner.run_experiment((0.95, 0.97), 4, 200, 9, params, learner, policy, jobs=2)
    e2 = runner.run_experiment((0.95, 0.97), 4, 200, 9, params, learner, policy, jobs=1)
    assert np.array_equal(e1.returns, e2.returns) and np.array_equal(e1.thetas, e2.thetas)
    # Run r of each beta shares its seed, and parallel run r equals the single run.
    single = runner.one_run(runner.run_seed(9, 2), 200, params,
                            replace(learner, beta=0.97), policy)
    assert np.array_equal(e1.returns[1, 2], single[0])


def test_short_seeded_training_clearly_improves():
    variant = get_variant("entropy")
    exp = runner.run_experiment((0.97,), 4, 6000, 1, variant.params, variant.learner,
                                variant.policy, jobs=2)
    first = exp.returns[0, :, :500].mean()
    last = exp.returns[0, :, -500:].mean()
    assert last > first + 150.0, (first, last)
    assert exp.successes[0, :, -500:].mean() > 0.8


def test_statistics_helpers():
    returns = np.array([[-500.0] * 80 + [-30.0] * 80])
    curve = runner.binned(returns, 40)
    assert curve.tolist() == [[-500.0, -500.0, -30.0, -30.0]]
    assert runner.episodes_to_reach(curve[0], -50.0, 40) == 120
    assert runner.episodes_to_reach(curve[0], -10.0, 40) is None


def garbi_train(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "garbi_hil.train.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def test_garbi_train_writes_every_result(tmp_path):
    out = tmp_path / "run"
    done = garbi_train("--runs", "2", "--episodes", "400", "--beta", "0.95", "0.97",
                       "--eval-episodes", "50", "--seed", "4", "--out", str(out), "--quiet")
    assert done.returncode == 0, done.stderr
    for name in ("curve.csv", "fig8.png", "summary.json", "policy.npz", "returns.npy"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["seed"] == 4 and summary["config"]["betas"] == [0.95, 0.97]
    assert summary["code_version"] and summary["config"]["learner"]["alpha"] == 1e-4
    from garbi_hil.io.provenance import cpu_model
    assert summary["environment"]["cpu"] == cpu_model() != ""  # which CPU made it
    assert set(summary["per_beta"]) == {"0.95", "0.97"}
    assert np.load(out / "returns.npy").shape == (2, 2, 400)
    header = (out / "curve.csv").read_text().splitlines()[0]
    assert header == "beta,episode,mean,std,p10,p90"
    policy = load_policy(out / "policy.npz")
    assert policy.metadata["training"]["seed"] == 4
    # the recorded evaluation is what evaluating the saved weights gives, recomputed here
    from garbi_hil.train.evaluate import evaluate_policy
    for mode, greedy in (("stochastic", False), ("greedy", True)):
        again = evaluate_policy(policy, 50, greedy=greedy)
        recorded = policy.metadata["evaluation"][mode]
        assert (recorded["successes"], recorded["mean_return"]) == (
            again["successes"], again["mean_return"]), mode
    # the summary's final return is the mean of the last episodes in returns.npy
    returns = np.load(out / "returns.npy")
    window = summary["per_beta"]["0.95"]["final_window_episodes"]
    assert summary["per_beta"]["0.95"]["final_mean_return"] == pytest.approx(
        float(returns[0, :, -window:].astype(np.float64).mean()), abs=1e-9)


@pytest.mark.parametrize("args", [
    ["--runs", "0"], ["--episodes", "-5"], ["--beta", "1.5"], ["--alpha", "nan"],
    ["--alpha", "-1"], ["--variant", "nope"], ["--jobs", "-2"], ["--runs", "many"],
    ["--episodes", "10", "--bin-size", "40"],
])
def test_garbi_train_bad_arguments_give_one_line_and_exit_2(tmp_path, args):
    done = garbi_train(*args, "--out", str(tmp_path / "x"), timeout=60)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("garbi-train: error:"), done.stderr
    assert "Traceback" not in done.stderr


def test_garbi_train_unwritable_out(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    done = garbi_train("--runs", "1", "--episodes", "50", "--out", str(blocker / "sub"),
                       timeout=60)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "cannot write" in done.stderr


def test_hand_written_rule_calibrates_the_model():
    """docs/task.md: with these defaults the hand-written rule gets about -39 and always succeeds;
    a model change that breaks that breaks the comparison with the paper's -40."""
    from garbi_hil.train.evaluate import evaluate_hand_rule
    # The rule is deterministic and so is the seeded reset stream: exact values, measured
    # when the model was pinned (1,000 episodes of seed 12345 give -37.875, the README's
    # -37.9). Any change to the model, the task rules or the reset draws moves them.
    stats = evaluate_hand_rule(200, seed=3)
    assert (stats["successes"], stats["episodes"]) == (200, 200)
    assert stats["mean_return"] == -35.65
    assert stats["mean_steps"] == 29.24


# --- the multi-lane kernel: bit for bit the golden runs, on every CPU -----------------------

GOLDEN_SHA256 = {
    # runner.one_run(2024, 300, ...) of each variant with the portable kernel (issue 16):
    # the same on every x86-64 CPU, so these hold on any machine (tests/core/test_cross_cpu.py).
    # The C-library kernel's values (98bad6eb..., d62aad00..., d220ee6b...) were Intel's.
    "faithful": "82930c187e76e040321ce4b83f7c4c33ef2516598faff315f2190b03db40e11e",
    "open-choices": "c050ef893cbecd06245bba985b8b589ceab049aa20063734a97dbebdb90e3bc2",
    "entropy": "b0f0ce2cdfe94b5d63efb67a99998cc3a6af9e1107753251728da648be17b2f1",
}


def _digest(returns, steps, successes, theta):
    import hashlib
    return hashlib.sha256(returns.tobytes() + steps.tobytes() + successes.tobytes()
                          + theta.tobytes()).hexdigest()


@pytest.mark.parametrize("name", sorted(GOLDEN_SHA256))
def test_one_run_matches_the_single_run_kernel_bit_for_bit(name):
    v = get_variant(name)
    r, s, ok, th = runner.one_run(2024, 300, v.params, v.learner, v.policy)
    assert (r.dtype, s.dtype, ok.dtype, th.dtype) == (np.float32, np.int16, np.bool_,
                                                      np.float64)
    assert _digest(r, s, ok, th) == GOLDEN_SHA256[name]


@pytest.mark.parametrize("name", sorted(GOLDEN_SHA256))
def test_experiment_path_matches_the_single_run_kernel_bit_for_bit(name, monkeypatch):
    """garbi-train's path: run_experiment with more runs than lanes (lanes take new runs),
    several betas in one batch, one and two threads. The run seeded 2024 with the
    variant's beta must give the golden hash wherever it lands."""
    v = get_variant(name)
    real_seed = runner.run_seed
    monkeypatch.setattr(runner, "run_seed",
                        lambda base, r: 2024 if r == 7 else real_seed(base, r))
    betas = (0.9, v.learner.beta)
    runs = 21  # 42 runs: more than the 32 lanes of one call
    one = runner.run_experiment(betas, runs, 300, 5, v.params, v.learner, v.policy, jobs=1)
    two = runner.run_experiment(betas, runs, 300, 5, v.params, v.learner, v.policy, jobs=2)
    for exp in (one, two):
        assert exp.seeds[7] == 2024
        assert _digest(exp.returns[1, 7], exp.steps[1, 7], exp.successes[1, 7],
                       exp.thetas[1, 7]) == GOLDEN_SHA256[name]
    for a, b in ((one.returns, two.returns), (one.steps, two.steps),
                 (one.successes, two.successes), (one.thetas, two.thetas)):
        assert np.array_equal(a, b)
    # Every other run equals its single run too (spot checks across betas and lanes).
    for bi, r in ((0, 0), (0, 20), (1, 13)):
        single = runner.one_run(one.seeds[r], 300, v.params, replace(v.learner, beta=betas[bi]),
                                v.policy)
        got = (one.returns[bi, r], one.steps[bi, r], one.successes[bi, r], one.thetas[bi, r])
        assert all(np.array_equal(x, y) for x, y in zip(got, single, strict=True))


def _batch(params, learner, policy, seeds, episodes, lanes, greedy=False, thetas=None):
    from garbi_hil.train import kernel
    n = len(seeds)
    ks = np.array([kernel.pack_constants(params, learner, policy, greedy)] * n)
    surge, yaw = kernel.action_arrays(params)
    out = (np.zeros((n, episodes), np.float32), np.zeros((n, episodes), np.int16),
           np.zeros((n, episodes), np.bool_),
           np.zeros((n, policy.shape.n_params)) if thetas is None else thetas.copy())
    progress = np.zeros(2, np.int64)
    kernel.run_batch(np.arange(n), np.array(seeds), episodes, ks, surge, yaw,
                     kernel.sg_weights(params), np.asarray(policy.obs_scale, dtype=float), *out,
                     thetas is not None, progress, lanes=lanes)
    assert progress.tolist() == [n * episodes, n]
    return out


FAST_YAW = GarbiParams(vehicle=VehicleParams(yaw_inertia=2.0, yaw_linear_drag=1.0,
                                             yaw_quadratic_drag=0.2))
"""Yaw rates of ~10 rad/s: turns of ~0.1 rad per sub-step, beyond the Taylor series, so
the kernel's exact cos/sin redo of a period runs."""


SEVEN_SUBSTEPS = GarbiParams(task=TaskParams(control_period_s=0.07))
"""A control period of 7 sub-steps: one pass of five and two single ones."""
EXTRA = {"fast yaw": FAST_YAW, "seven sub-steps": SEVEN_SUBSTEPS}


@pytest.mark.parametrize("case", sorted(CASES) + sorted(EXTRA))
def test_lanes_equal_single_runs(case):
    params, learner, policy = CASES[case] if case in CASES else (EXTRA[case], OlpomdpConfig(),
                                                                 PolicyConfig())
    seeds = [runner.run_seed(31, r) for r in range(40)]
    lanes = _batch(params, learner, policy, seeds, 12, lanes=32)
    for i in (0, 17, 39):
        single = runner.one_run(seeds[i], 12, params, learner, policy)
        assert all(np.array_equal(x[i], y) for x, y in zip(lanes, single, strict=True))


@pytest.mark.parametrize("case", sorted(EXTRA))
def test_unusual_physics_single_run_matches_pure_core(case):
    ref = training.train_run(3, 6, EXTRA[case], OlpomdpConfig(), PolicyConfig())
    returns, steps, _, theta = runner.one_run(3, 6, EXTRA[case], OlpomdpConfig(),
                                              PolicyConfig())
    assert np.array_equal(steps, ref.steps)
    assert np.array_equal(returns, ref.returns.astype(np.float32))
    assert theta == pytest.approx(ref.theta, abs=1e-9)


def test_frozen_and_greedy_lanes_equal_single_runs():
    params, policy = GarbiParams(), PolicyConfig()
    theta0 = np.random.default_rng(8).normal(size=(20, 31))
    seeds = list(range(100, 120))
    for greedy in (False, True):
        lanes = _batch(params, None, policy, seeds, 5, lanes=32, greedy=greedy, thetas=theta0)
        assert np.array_equal(lanes[3], theta0)
        for i in (0, 19):
            single = runner.one_run(seeds[i], 5, params, None, policy, theta=theta0[i],
                                    greedy=greedy)
            assert all(np.array_equal(x[i], y) for x, y in zip(lanes, single, strict=True))


def test_batch_of_mixed_learners_is_refused():
    from garbi_hil.train import kernel
    params, policy = GarbiParams(), PolicyConfig()
    k_learn = kernel.pack_constants(params, OlpomdpConfig(), policy)
    k_frozen = kernel.pack_constants(params, None, policy)
    kernel.check_batch(np.array([k_learn, kernel.pack_constants(
        params, OlpomdpConfig(beta=0.9, alpha=3e-4), policy)]))
    with pytest.raises(ValueError, match="alpha = 0"):
        kernel.check_batch(np.array([k_learn, k_frozen]))
    other = kernel.pack_constants(GarbiParams(task=TaskParams(feature_noise_std=0.1)),
                                  OlpomdpConfig(), policy)
    with pytest.raises(ValueError, match="differ only"):
        kernel.check_batch(np.array([k_learn, other]))


@pytest.mark.parametrize("seed", [0, 1, 2024, 123456789, 2**32 - 1])
def test_lane_generator_is_numpys_legacy_stream(seed):
    from garbi_hil.train import kernel
    mt = np.zeros(3 * kernel.MT_N, np.uint32)
    pos = np.zeros(3, np.int64)
    kernel.mt_seed(mt, pos, 1, seed)
    n = 1000  # crosses three twists (312 doubles each)
    got = np.array([kernel.mt_uniform(mt, pos, 1) for _ in range(n)])
    want = np.random.RandomState(seed).random_sample(n)
    assert np.array_equal(got.view(np.int64), want.view(np.int64))
    assert not mt[:kernel.MT_N].any() and not mt[2 * kernel.MT_N:].any()  # other lanes untouched


def test_exact_division_is_bit_for_bit_and_the_kernel_has_no_library_calls():
    """div_exact equals true division; the kernel's transcendentals are portable_math's
    (tests/core/test_portable_math.py checks those compiled against CPython bit for bit): no
    C-library symbol is bound into it any more."""
    import inspect

    import numba as nb

    from garbi_hil.train import kernel

    @nb.njit(error_model="numpy")
    def mismatches(x):
        bad = np.zeros(2, np.int64)
        for i in range(x.shape[0]):
            t2 = abs(x[i])
            bad[0] += kernel.div_exact(t2, 720.0, kernel.INV_720) != t2 / 720.0
            bad[1] += kernel.div_exact(t2, 5040.0, kernel.INV_5040) != t2 / 5040.0
        return bad

    rng = np.random.default_rng(0)
    n = 400_000
    x = np.concatenate([rng.uniform(-0.05, 0.05, n),               # turns of the series
                        rng.normal(0.0, 2.0, n),
                        np.ldexp(rng.uniform(-2.0, 2.0, n), rng.integers(-900, 9, n))])
    assert mismatches(x).tolist() == [0, 0]
    source = inspect.getsource(kernel)
    for call in ("math.exp(", "math.expm1(", "math.tanh(", "math.log(", "math.sin(",
                 "math.cos(", "math.tan(", "math.atan2(", "math.asin(", "ctypes"):
        assert call not in source, call


def test_kernel_speed_bench_runs_both_paths_and_writes_json(tmp_path):
    """bench/kernel_speed.py: the single-lane path and the lanes on the same work in one run,
    identical results, rates, ratio, machine and code version in the JSON; no git history
    needed, so it runs in any clone."""
    from pathlib import Path
    repo = Path(__file__).resolve().parents[2]
    out = tmp_path / "speed.json"
    done = subprocess.run([sys.executable, "-m", "bench.kernel_speed", "--runs", "3",
                           "--episodes", "3", "--rounds", "1", "--json", str(out)],
                          cwd=repo, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "ratio lanes/single" in done.stdout
    assert "identical in every round: True" in done.stdout
    result = json.loads(out.read_text())
    assert result["identical"] and result["code_version"]
    assert result["config"]["baseline"] == "lanes=1" and result["machine"]["numba"]
    assert result["best_single_steps_per_s"] > 0 and result["best_lanes_steps_per_s"] > 0
