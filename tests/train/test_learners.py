"""The value-function learners (garbi-train --learner sarsa|actor-critic): the compiled loops
against garbi_hil.core.td's pure updates on the pure core simulator, gradient checks, a
short run that improves, seeds, and the command line."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from garbi_hil.core import policy as mlp
from garbi_hil.core import sim, td
from garbi_hil.train import fastmodel, runner
from garbi_hil.train.cli import main as train_main
from garbi_hil.train.learners import compiled
from garbi_hil.train.learners.experiment import Setup, one_run, run_experiment
from garbi_hil.train.variants import get_variant

VARIANT = get_variant("open-choices")
TILES = td.TileConfig()
SARSA, AC = td.SarsaConfig(), td.ActorCriticConfig()


def setup_for(learner: str, sarsa=SARSA, ac=AC,
              alpha: float | None = None) -> Setup:
    olp = VARIANT.learner if alpha is None else replace(VARIANT.learner, alpha=alpha)
    return Setup(learner, VARIANT.params, TILES, sarsa, ac, olp, VARIANT.policy)


def compiled_tiles(obs, tiles: td.TileConfig) -> np.ndarray:
    E = np.zeros(compiled.env_size(5))
    E[compiled.E_OBS:compiled.E_OBS + 4] = obs
    out = np.zeros(tiles.tilings, np.int64)
    compiled.tile_indices(E, np.array(tiles.low), np.array(tiles.high),
                          np.array(tiles.bins, np.int64), out)
    return out


def test_tile_indices_by_hand_and_compiled_equals_pure():
    small = td.TileConfig(tilings=2, bins=(2, 2, 2, 2), low=(0, 0, 0, 0), high=(1, 1, 1, 1))
    assert small.tiles_per_tiling == 81 and small.n_features == 162
    # grid 0 unshifted; grid 1 shifted by half a tile in every dimension
    assert list(td.tile_indices([0, 0, 0, 0], small)) == [0, 81]
    assert list(td.tile_indices([0.3] * 4, small)) == [0, 81 + 27 + 9 + 3 + 1]
    assert list(td.tile_indices([0.6, 0, 0, 0], small)) == [27, 81 + 27]
    assert list(td.tile_indices([5, -5, 0.3, 0.3], small)) == list(
        td.tile_indices([1, 0, 0.3, 0.3], small))  # clipped into the box
    rng = np.random.default_rng(0)
    for obs in rng.uniform([-0.2, -1.2, -4, -6], [1.2, 1.2, 4, 6], size=(300, 4)):
        ref = td.tile_indices(obs, TILES)
        assert np.array_equal(compiled_tiles(obs, TILES), ref)
        blocks = ref // TILES.tiles_per_tiling
        assert np.array_equal(blocks, np.arange(TILES.tilings))
        assert ((ref >= 0) & (ref < TILES.n_features)).all()
    # generalisation: a small move keeps most tiles, a move across the box keeps none
    a = td.tile_indices([0.5, 0.0, 0.0, 0.0], TILES)
    near = td.tile_indices([0.51, 0.0, 0.0, 0.0], TILES)
    far = td.tile_indices([0.9, 0.5, 0.0, 0.0], TILES)
    assert (a == near).sum() >= TILES.tilings - 2 and (a == far).sum() == 0


def test_compiled_log_policy_gradient_matches_finite_differences_and_core():
    rng = np.random.default_rng(1)
    shape = mlp.PolicyShape()
    theta = rng.normal(0, 0.7, shape.n_params)
    obs = np.array([0.4, -0.3, 0.8, -1.1])
    hidden, probs, grad = np.zeros(3), np.zeros(4), np.zeros(shape.n_params)

    def log_prob(th, a):
        compiled.policy_forward(th, obs, hidden, probs)
        return np.log(probs[a])

    for action in range(4):
        compiled.policy_forward(theta, obs, hidden, probs)
        compiled.grad_log_policy(theta, obs, hidden, probs, action, grad)
        numeric = np.zeros_like(theta)
        for i in range(theta.size):
            step = np.zeros_like(theta)
            step[i] = 1e-6
            numeric[i] = (log_prob(theta + step, action) - log_prob(theta - step, action)) / 2e-6
        np.testing.assert_allclose(grad, numeric, atol=1e-8)
        np.testing.assert_allclose(grad, mlp.grad_log_prob(theta, obs, action, shape),
                                   atol=1e-14)


def test_critic_update_is_the_semi_gradient_of_the_td_error():
    rng = np.random.default_rng(2)
    cfg = td.ActorCriticConfig(critic_alpha=0.3, critic_lambda=0.0)
    w = rng.normal(size=TILES.n_features)
    feats = td.tile_indices([0.3, 0.1, -0.5, 0.2], TILES)
    target = -7.0  # r + gamma V(y'), held fixed (semi-gradient)

    def loss(wv):
        return 0.5 * (target - wv[feats].sum()) ** 2

    delta = target - w[feats].sum()
    new = w.copy()
    td.critic_update(new, np.zeros_like(w), feats, delta, cfg, 0.95)
    numeric = np.zeros(TILES.n_features)
    for i in np.unique(np.concatenate([feats, [0, 1, 2]])):
        step = np.zeros_like(w)
        step[i] = 1e-6
        numeric[i] = (loss(w + step) - loss(w - step)) / 2e-6
    np.testing.assert_allclose(new - w, -(cfg.critic_alpha / TILES.tilings) * numeric,
                               atol=1e-9)
    assert loss(new) < loss(w)  # the step moves V(y) toward the target


def reference_sarsa(seed, episodes, cfg: td.SarsaConfig, gamma):
    """SARSA(lambda) in pure Python on the pure core simulator, drawing the uniforms in the
    compiled loop's order."""
    params, n_act = VARIANT.params, VARIANT.params.actions.n_actions
    w = np.zeros((TILES.n_features, n_act))
    e = np.zeros_like(w)
    source, returns = sim.LegacyUniforms(seed), []
    for _ in range(episodes):
        state, e[:] = sim.start_episode(source, params), 0.0
        feats = td.tile_indices(state.observation, TILES)
        action = td.epsilon_greedy(td.q_values(w, feats), source.uniform(), cfg.epsilon)
        total, done = 0.0, False
        while not done:
            state, reward, done, success = sim.advance(state, action, source, params)
            total += reward
            nxt = td.tile_indices(state.observation, TILES)
            if success:
                target, next_action = reward, None
            elif done:
                target, next_action = reward + gamma * td.q_values(w, nxt).max(), None
            else:
                next_action = td.epsilon_greedy(td.q_values(w, nxt), source.uniform(),
                                                cfg.epsilon)
                target = reward + gamma * td.q_values(w, nxt)[next_action]
            td.sarsa_update(w, e, feats, action, target, cfg, gamma)
            feats, action = nxt, next_action
        returns.append(total)
    return np.array(returns), w


def test_compiled_sarsa_agrees_with_the_pure_reference():
    cfg = td.SarsaConfig(alpha=0.2, epsilon=0.1)
    out = one_run(setup_for("sarsa", sarsa=cfg), 11, 2, 0.95)
    ref_returns, ref_w = reference_sarsa(11, 2, cfg, 0.95)
    np.testing.assert_allclose(out["returns"], ref_returns, atol=1e-4)
    np.testing.assert_allclose(out["w"], ref_w.ravel(), atol=1e-9)
    assert np.abs(ref_w).max() > 0.1


def test_compiled_actor_critic_agrees_with_the_pure_reference():
    cfg = td.ActorCriticConfig(critic_alpha=0.2, critic_lambda=0.8, actor_lambda=0.9)
    alpha, gamma, shape = 3e-3, 0.95, VARIANT.policy.shape
    out = one_run(setup_for("actor-critic", ac=cfg, alpha=alpha), 5, 2, gamma)
    source, params = sim.LegacyUniforms(5), VARIANT.params
    theta = np.array([(2.0 * source.uniform() - 1.0) * VARIANT.policy.init_scale
                      for _ in range(shape.n_params)])
    theta0, w = theta.copy(), np.zeros(TILES.n_features)
    z, e, scale = np.zeros_like(theta), np.zeros_like(w), np.array(VARIANT.policy.obs_scale)
    for _ in range(2):
        state, done, e[:], z[:] = sim.start_episode(source, params), False, 0.0, 0.0
        while not done:
            obs, feats = state.observation * scale, td.tile_indices(state.observation, TILES)
            probs, _ = mlp.forward(theta, obs, shape)
            action = mlp.sample_action(probs, source.uniform())
            state, reward, done, success = sim.advance(state, action, source, params)
            nxt = td.tile_indices(state.observation, TILES)
            delta = td.td_error(reward, float(td.q_values(w, feats)),
                                 float(td.q_values(w, nxt)), gamma, success)
            td.critic_update(w, e, feats, delta, cfg, gamma)
            td.actor_update(theta, z, obs, action, delta, alpha, gamma, cfg, shape)
    np.testing.assert_allclose(out["theta"], theta, atol=1e-9)
    np.testing.assert_allclose(out["w"], w, atol=1e-9)
    assert np.abs(theta - theta0).max() > 1e-3 and np.abs(w).max() > 0.1


def test_actor_critic_with_a_frozen_zero_critic_is_the_olpomdp_kernel_bit_for_bit():
    s = setup_for("actor-critic", ac=td.ActorCriticConfig(critic_alpha=0.0))
    out = one_run(s, 7, 300, 0.95)
    returns, steps, successes, theta = runner.one_run(7, 300, VARIANT.params,
                                                      VARIANT.learner, VARIANT.policy)
    assert np.array_equal(out["returns"], returns) and np.array_equal(out["steps"], steps)
    assert np.array_equal(out["theta"], theta)


@pytest.mark.parametrize("learner", ["sarsa", "actor-critic"])
def test_a_short_seeded_run_improves_on_fixed_targets(learner):
    s = setup_for(learner, ac=td.ActorCriticConfig(critic_alpha=0.02), alpha=3e-4)
    targets = fastmodel.common_targets(VARIANT.params, 99, 200)
    episodes = 2000 if learner == "sarsa" else 3000

    def evaluate(out):
        frozen = one_run(s, 1234, len(targets), 0.95, theta=out["theta"], w=out["w"],
                         frozen=True, greedy=learner == "sarsa", targets=targets)
        return float(frozen["returns"].mean())

    before = one_run(s, 3, 0, 0.95)  # the initial weights of the run (no episode)
    trained = one_run(s, 3, episodes, 0.95)
    assert evaluate(trained) > evaluate(before) + 100.0
    short, again = one_run(s, 3, 200, 0.95), one_run(s, 3, 200, 0.95)
    assert np.array_equal(short["returns"], again["returns"])
    assert np.array_equal(short["w"], again["w"])
    assert np.array_equal(short["returns"], trained["returns"][:200])
    other = one_run(s, 4, 200, 0.95)
    assert not np.array_equal(short["returns"], other["returns"])


def test_runs_on_threads_equal_single_runs():
    s = setup_for("sarsa")
    exp, values = run_experiment(s, [0.95, 0.99], 3, 200, seed=5, jobs=2)
    for bi, beta in enumerate((0.95, 0.99)):
        for r in range(3):
            single = one_run(s, runner.run_seed(5, r), 200, beta)
            assert np.array_equal(exp.returns[bi, r], single["returns"])
            assert np.array_equal(values[bi, r], single["w"])


def test_garbi_train_learner_writes_the_olpomdp_outputs(tmp_path, capsys):
    out = tmp_path / "sarsa"
    assert train_main(["--learner", "sarsa", "--runs", "2", "--episodes", "400",
                       "--bin-size", "40", "--eval-episodes", "50", "--jobs", "2",
                       "--quiet", "--out", str(out)]) == 0
    assert (out / "curve.csv").read_text().splitlines()[0] == "beta,episode,mean,std,p10,p90"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["learner_kind"] == "sarsa"
    assert summary["policy"]["evaluation"]["greedy"]["episodes"] == 50
    assert {"returns.npy", "fig8.png", "q.npz"} <= {p.name for p in out.iterdir()}
    from studies.learners import report
    results = Path(__file__).resolve().parents[2] / "docs" / "results"
    assert report.main(["--run", f"sarsa={out}", "--reference", "entropy", "--results",
                        str(results), "--out", str(tmp_path / "report")]) == 0
    table = json.loads((tmp_path / "report" / "learners.json").read_text())["rows"]
    assert [r["set-up"] for r in table].count("sarsa") == 1  # one row per beta
    assert -600 < table[-1]["targets_return"] < 0 and table[-1]["fraction_of_gap_closed"] > 0
    assert (tmp_path / "report" / "learners.png").stat().st_size > 10_000
    ac = tmp_path / "ac"
    assert train_main(["--learner", "actor-critic", "--variant", "open-choices", "--runs", "1",
                       "--episodes", "50", "--eval-episodes", "20", "--quiet",
                       "--out", str(ac)]) == 0
    from garbi_hil.io.policy_file import load_policy
    assert load_policy(ac / "policy.npz").theta.shape == (31,)
    capsys.readouterr()
    assert train_main(["--learner", "actor-critic", "--variant", "entropy", "--runs", "1",
                       "--episodes", "100", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "entropy" in err and len(err.splitlines()) == 1
    assert train_main(["--q-alpha", "0.1", "--runs", "1", "--episodes", "100",
                       "--out", str(tmp_path / "y")]) == 2
    assert "--q-alpha" in capsys.readouterr().err
