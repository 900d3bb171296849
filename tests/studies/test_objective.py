"""The compiled rollouts against the kernel, and the objective measurements on streams whose
values are known by hand."""

import math

import numpy as np
import pytest

from garbi_hil.core.params import GarbiParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.io.policy_file import load_policy, shipped_policy_path
from garbi_hil.train import fastmodel, runner
from garbi_hil.train.evaluate import evaluate_hand_rule, hand_rule_action, params_for
from studies.optimum import objective

PARAMS = GarbiParams()


def returns_of(rewards, offsets):
    return np.add.reduceat(rewards, offsets[:-1]), np.diff(offsets)


@pytest.mark.parametrize("case", ["shipped", "shipped greedy", "random weights", "uniform"])
def test_rollouts_reproduce_the_kernel_evaluation(case):
    shipped = load_policy(shipped_policy_path())
    theta, scale, greedy = {
        "shipped": (shipped.theta, shipped.obs_scale, False),
        "shipped greedy": (shipped.theta, shipped.obs_scale, True),
        "random weights": (np.random.default_rng(1).normal(size=31) * 0.7, (3, 3, 1, 1), False),
        "uniform": (np.zeros(31), (1, 1, 1, 1), False),
    }[case]
    params = params_for(shipped)
    rewards, offsets = fastmodel.run_rollouts(
        params, scale, theta, 321, 60, fastmodel.MODE_GREEDY if greedy else fastmodel.MODE_SAMPLE)
    ret, steps = returns_of(rewards, offsets)
    k_ret, k_steps, k_succ, _ = runner.one_run(321, 60, params, None,
                                               PolicyConfig(obs_scale=tuple(scale)),
                                               theta=theta, greedy=greedy)
    assert np.array_equal(steps, k_steps)
    assert np.array_equal(ret.astype(np.float32), k_ret)
    assert np.array_equal(rewards[offsets[1:] - 1] == 0.0, k_succ)


def test_fixed_action_equals_a_saturated_greedy_network():
    """Holding action 2 is what the kernel does with a network that always prefers it."""
    theta = np.zeros(31)
    theta[-4 + 2] = 50.0  # output bias of action 2
    rewards, offsets = fastmodel.run_rollouts(PARAMS, (1, 1, 1, 1), None, 8, 5,
                                              fastmodel.MODE_FIXED, 2)
    k_ret, k_steps, _, _ = runner.one_run(8, 5, PARAMS, None, PolicyConfig(), theta=theta,
                                          greedy=True)
    ret, steps = returns_of(rewards, offsets)
    assert np.array_equal(steps, k_steps) and np.array_equal(ret.astype(np.float32), k_ret)


def test_common_targets_follow_the_reset_distribution_and_do_not_depend_on_a_policy():
    t = fastmodel.common_targets(PARAMS, 12345, 2000)
    assert np.array_equal(t, fastmodel.common_targets(PARAMS, 12345, 2000))
    bearing = np.degrees(np.arctan2(t[:, 1], t[:, 0]))
    distance = np.hypot(t[:, 0], t[:, 1])
    assert np.all(np.abs(bearing) <= 28.5) and np.all((distance >= 1.3) & (distance <= 2.5))
    assert 0.07 < np.mean(np.abs(bearing) > 0.9 * 28.5) < 0.13  # ~10 % start in the band


@pytest.mark.parametrize("action", [0, 3])
def test_rollouts_to_given_targets_match_the_core(action):
    from garbi_hil.core import sim
    from garbi_hil.core.vehicle import VehicleState
    targets = np.array([[2.0, 0.3], [1.4, -0.5]])
    rewards, offsets = fastmodel.run_rollouts(PARAMS, (1, 1, 1, 1), None, 0, 2,
                                              fastmodel.MODE_FIXED, action, targets=targets)
    for e, xy in enumerate(targets):
        source = sim.LegacyUniforms(0)
        state, done, ref = sim.place(VehicleState(), tuple(xy), PARAMS, source), False, []
        while not done:
            state, r, done, _ = sim.advance(state, action, source, PARAMS)
            ref.append(r)
        assert list(rewards[offsets[e]:offsets[e + 1]]) == ref


def test_core_stream_of_the_hand_rule_matches_garbi_eval():
    stream = objective.core_stream(PARAMS, lambda obs: hand_rule_action(obs, PARAMS), 12345,
                                   40)
    ret, _ = returns_of(stream.rewards, stream.offsets)
    assert ret.mean() == pytest.approx(evaluate_hand_rule(40, 12345)["mean_return"])


def test_measure_on_a_stream_known_by_hand():
    """Episode 1: -1, -1, 0 (success). Episode 2: -20, -1, 0. Then a long continuation of
    -1s, so that V_stream can be checked term by term."""
    beta = 0.95
    tail = objective.tail_steps(max(objective.BETAS)) + 5
    rewards = np.array([-1.0, -1.0, 0.0, -20.0, -1.0, 0.0] + [-1.0] * tail)
    offsets = np.array([0, 3, 6, 6 + tail])
    row = objective.measure(objective.Stream(rewards, offsets), 2, PARAMS)
    assert row["mean_return"] == -11.5 and row["mean_steps"] == 3.0
    assert row["success_rate"] == 1.0 and row["edge_steps_per_episode"] == 0.5
    assert row["eta"] == pytest.approx(-23.0 / 6.0)
    assert row[f"J_episode_{beta:g}"] == pytest.approx(((-1 - beta) + (-20 - beta)) / 2)
    v = [sum(beta ** i * r for i, r in enumerate(rewards[t:])) for t in range(6)]
    assert row[f"V_stream_{beta:g}"] == pytest.approx(np.mean(v))
    with pytest.raises(ValueError, match="continuation"):
        objective.measure(objective.Stream(rewards[:10], np.array([0, 3, 6, 10])), 2, PARAMS)


def test_v_stream_is_eta_over_one_minus_beta_on_a_long_stream():
    rewards, offsets = fastmodel.run_rollouts(PARAMS, (1, 1, 1, 1), None, 3, 120)
    row = objective.measure(objective.Stream(rewards, offsets), 100, PARAMS)
    for b in objective.BETAS:
        assert row[f"V_stream_{b:g}"] == pytest.approx(
            row[f"eta_over_1_minus_beta_{b:g}"], rel=0.02)
    # and the episodic criterion is a different number
    assert not math.isclose(row["J_episode_0.95"], row["V_stream_0.95"], rel_tol=0.05)
