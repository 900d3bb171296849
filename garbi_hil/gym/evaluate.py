"""``garbi-eval``'s evaluation of any policy, through the Gymnasium environment.

``garbi-eval`` runs 1,000 consecutive episodes of one legacy random stream seeded 12345,
two uniforms per reset and one per step (the action draw). The environment's
``reset_stream="garbi-eval"`` draws the same numbers in the same order, so a policy from
anywhere (SB3, CleanRL, a hand rule) meets exactly the targets a 4-3-4 policy would meet
under ``garbi-eval`` with the same actions; ``tests/gym/test_gym.py`` checks this against
``garbi_hil.train.evaluate.evaluate_policy`` for the shipped policy, sampled and greedy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from garbi_hil.core.params import GarbiParams
from garbi_hil.gym.env import GarbiTargetReachingEnv
from garbi_hil.stats import summarise

EVAL_EPISODES = 1000
EVAL_SEED = 12345
"""garbi-eval's defaults (garbi_hil.train.evaluate_cli)."""


def evaluate(act: Callable[[np.ndarray, float], int], episodes: int = EVAL_EPISODES,
             seed: int = EVAL_SEED, params: GarbiParams | None = None,
             obs_scale=(1.0, 1.0, 1.0, 1.0)) -> dict:
    """Statistics of ``episodes`` episodes as garbi-eval reports them. ``act(obs, u)``
    gets the observation and the stream's uniform for this step (a deterministic policy
    ignores it; a sampling one draws its action from it by inverse CDF, as garbi-eval)."""
    env = GarbiTargetReachingEnv(params, obs_scale, reset_stream="garbi-eval")
    returns = np.zeros(episodes)
    steps = np.zeros(episodes, dtype=np.int64)
    successes = np.zeros(episodes, dtype=bool)
    obs, info = env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            obs, info = env.reset()
        total = 0.0
        while True:
            obs, reward, terminated, truncated, info = env.step(act(obs, info["action_uniform"]))
            total += reward
            if terminated or truncated:
                break
        returns[episode], steps[episode], successes[episode] = total, info["steps"], terminated
    result = summarise(returns, steps, successes)
    result.update({"seed": seed, "protocol": "garbi-eval stream (2 draws per reset, 1 per step)"})
    return result


def evaluate_dense(layers, relu: bool, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED,
                   params: GarbiParams | None = None, obs_scale=(1.0, 1.0, 1.0, 1.0)) -> dict:
    """``evaluate`` of the argmax of a 2-hidden-layer MLP (``layers`` = [(W, b)] x 3, the
    shape of SB3's default policies), compiled: the same episodes, ~20x faster."""
    from garbi_hil.gym import compiled
    params = params or GarbiParams()
    (w1, b1), (w2, b2), (w3, b3) = [(np.ascontiguousarray(w, dtype=np.float64),
                                     np.ascontiguousarray(b, dtype=np.float64))
                                    for w, b in layers]
    returns = np.zeros(episodes)
    steps = np.zeros(episodes, dtype=np.int64)
    successes = np.zeros(episodes, dtype=np.bool_)
    compiled.dense_greedy_episodes(seed, w1, b1, w2, b2, w3, b3, relu,
                                   compiled.pack_constants(params, obs_scale), returns, steps,
                                   successes)
    result = summarise(returns, steps, successes)
    result.update({"seed": seed, "protocol": "garbi-eval stream (2 draws per reset, 1 per step)"})
    return result
