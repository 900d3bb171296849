"""GarbiTargetReaching-v0: Gymnasium's checker, seeding, the compiled env against the pure
core step for step, the vector env against single envs, garbi-eval's evaluation through the
env, and bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import garbi_hil.gym as garbi_gym
from garbi_hil.core import policy as mlp
from garbi_hil.core import sim
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.gym.evaluate import evaluate, evaluate_dense
from garbi_hil.gym.reference import CoreTargetReachingEnv
from garbi_hil.io.policy_file import load_policy, shipped_policy_path
from garbi_hil.train.evaluate import evaluate_policy, hand_rule_action, params_for

PARAMS = GarbiParams()


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("make", [lambda: gym.make(garbi_gym.ENV_ID).unwrapped,
                                  CoreTargetReachingEnv])
def test_passes_gymnasiums_env_checker(make):
    env = make()
    check_env(env, skip_render_check=True)
    assert env.action_space == gym.spaces.Discrete(4)
    assert env.observation_space.shape == (4,)


def test_the_id_also_makes_the_vector_env():
    envs = gym.make_vec(garbi_gym.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, garbi_gym.GarbiTargetReachingVectorEnv)
    obs, _ = envs.reset(seed=1)
    assert obs.shape == (3, 4) and envs.observation_space.contains(obs)


def episode(env, seed, policy):
    obs, info = env.reset(seed=seed)
    rows, start = [(obs, 0.0, False, False)], info
    while True:
        obs, r, term, trunc, info = env.step(policy(obs, len(rows)))
        rows.append((obs, r, term, trunc))
        if term or trunc:
            return rows, start


def random_policy(seed):
    actions = np.random.default_rng(seed).integers(0, 4, 500)
    return lambda obs, t: int(actions[t - 1])


def test_seeding_is_deterministic_and_seeds_differ():
    env = garbi_gym.GarbiTargetReachingEnv()
    a, _ = episode(env, 7, random_policy(0))
    b, _ = episode(env, 7, random_policy(0))
    assert len(a) == len(b) and all(np.array_equal(x[0], y[0]) and x[1:] == y[1:]
                                    for x, y in zip(a, b, strict=True))
    starts = {tuple(env.reset(seed=s)[0]) for s in range(5)}
    assert len(starts) == 5


def core_episode(target_xy, actions):
    """The pure core from the same start: (obs, reward, success, done) after each step."""
    state = sim.place(VehicleState(), target_xy, PARAMS, sim.LegacyUniforms(0))
    rows = [(state.observation, 0.0, False, False)]
    for a in actions:
        state, reward, done, success = sim.advance(state, a, sim.LegacyUniforms(0), PARAMS)
        rows.append((state.observation, reward, success, done))
        if done:
            break
    return rows


@pytest.mark.parametrize("seed, kind", [(0, "random"), (1, "random"), (2, "hand"),
                                        (3, "hand"), (4, "hand"), (5, "circle")])
def test_rewards_and_transitions_match_the_pure_core_step_for_step(seed, kind):
    env = garbi_gym.GarbiTargetReachingEnv()
    if kind == "hand":
        policy = lambda obs, t: hand_rule_action(obs, PARAMS)  # noqa: E731
    elif kind == "circle":
        policy = lambda obs, t: 1  # noqa: E731
    else:
        policy = random_policy(seed)
    actions = []
    rows, info = episode(env, seed, lambda obs, t: actions.append(policy(obs, t)) or actions[-1])
    ref = core_episode(info["target_xy"], actions)
    assert len(ref) == len(rows)
    for (obs, r, term, trunc), (c_obs, c_r, c_success, c_done) in zip(rows, ref, strict=True):
        np.testing.assert_allclose(obs, c_obs, rtol=0, atol=1e-9)
        assert (r, term, term or trunc) == (c_r, c_success, c_done)
    if kind == "hand":
        assert rows[-1][2] and rows[-1][1] == 0.0  # success terminates, reward 0
    else:
        assert len(rows) == 501 and rows[-1][3] and not rows[-1][2]  # time-out truncates


def test_the_reference_env_gives_the_same_episodes():
    fast, core = garbi_gym.GarbiTargetReachingEnv(), CoreTargetReachingEnv()
    for seed in range(3):
        a, _ = episode(fast, seed, random_policy(seed))
        b, _ = episode(core, seed, random_policy(seed))
        assert [x[1:] for x in a] == [x[1:] for x in b]
        np.testing.assert_allclose([x[0] for x in a], [x[0] for x in b], atol=1e-9)


def test_vector_env_agrees_with_single_envs_through_autoresets():
    n = 4
    vec = garbi_gym.GarbiTargetReachingVectorEnv(n)
    sync = gym.vector.SyncVectorEnv([garbi_gym.GarbiTargetReachingEnv for _ in range(n)])
    o_v, _ = vec.reset(seed=10)
    o_s, _ = sync.reset(seed=10)
    np.testing.assert_array_equal(o_v, o_s)
    rng = np.random.default_rng(3)
    resets = 0
    for _ in range(700):
        # a hand rule with random steps mixed in: some lanes succeed, some time out
        acts = np.array([hand_rule_action(o, PARAMS) for o in o_v])
        acts = np.where(rng.random(n) < 0.3, rng.integers(0, 4, n), acts)
        o_v, r_v, te_v, tr_v, _ = vec.step(acts)
        o_s, r_s, te_s, tr_s, _ = sync.step(acts)
        np.testing.assert_array_equal(o_v, o_s)
        for a, b in ((r_v, r_s), (te_v, te_s), (tr_v, tr_s)):
            np.testing.assert_array_equal(a, b)
        resets += int(np.sum(te_v | tr_v))
    assert resets > 4


def shipped_act(policy, greedy):
    def act(obs, u):
        probs, _ = mlp.forward(policy.theta, obs, policy.shape)
        return mlp.greedy_action(probs) if greedy else mlp.sample_action(probs, u)
    return act


@pytest.mark.parametrize("greedy", [False, True])
def test_the_garbi_eval_stream_reproduces_garbi_eval(greedy):
    policy = load_policy(shipped_policy_path())
    ours = evaluate(shipped_act(policy, greedy), episodes=150, obs_scale=policy.obs_scale,
                    params=params_for(policy))
    theirs = evaluate_policy(policy, episodes=150, greedy=greedy)
    for key in ("mean_return", "mean_steps", "successes"):
        assert ours[key] == pytest.approx(theirs[key], rel=1e-12, abs=1e-9), key


def test_compiled_dense_evaluation_equals_the_env_loop():
    rng = np.random.default_rng(5)
    for relu in (False, True):
        layers = [(rng.normal(size=(8, 4)), rng.normal(size=8)),
                  (rng.normal(size=(8, 8)), rng.normal(size=8)),
                  (rng.normal(size=(4, 8)), rng.normal(size=4))]

        def act(obs, _u, layers=layers, relu=relu):
            x = obs
            for i, (w, b) in enumerate(layers):
                x = w @ x + b
                x = x if i == 2 else (np.maximum(x, 0.0) if relu else np.tanh(x))
            return int(np.argmax(x))
        assert evaluate(act, episodes=12) == evaluate_dense(layers, relu, episodes=12)


def test_bad_actions_and_order_are_clear_errors():
    env = garbi_gym.GarbiTargetReachingEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (4, -1, 1.5, "1", None):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    env.step(np.int64(2))
    env.step(np.array(3))
    vec = garbi_gym.GarbiTargetReachingVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        vec.step(np.zeros(2, np.int64))
    vec.reset(seed=0)
    for bad in (np.zeros(3, np.int64), np.array([0, 4]), np.array([0.0, 1.0])):
        with pytest.raises(ValueError, match="actions"):
            vec.step(bad)
    with pytest.raises(ValueError, match="feature_noise_std"):
        garbi_gym.GarbiTargetReachingEnv(
            PARAMS.replace(task=PARAMS.task.__class__(feature_noise_std=0.1)))
    with pytest.raises(ValueError, match="obs_scale"):
        garbi_gym.GarbiTargetReachingEnv(obs_scale=(1, 1, 0, 1))
