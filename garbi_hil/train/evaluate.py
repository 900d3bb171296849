"""Evaluate a frozen policy in the fast simulator: statistics and Fig. 9 trajectories."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from garbi_hil.core import sim, task
from garbi_hil.core.camera import goal_distance_window_m
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.core.training import evaluate_episode
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.io.policy_file import Policy
from garbi_hil.stats import summarise
from garbi_hil.train.runner import one_run

FIG9_TARGETS: tuple[tuple[float, float], ...] = (
    (-24.0, 2.4), (-12.0, 1.4), (0.0, 2.5), (12.0, 1.8),
    (24.0, 2.2), (-20.0, 1.6), (20.0, 1.3), (0.0, 1.0),
)
"""Deterministic (bearing deg, distance m) targets for the trajectory plot, spanning the
field of view, both sides of the goal window, and one target too close to start with."""


def policy_config(policy: Policy) -> PolicyConfig:
    return PolicyConfig(shape=policy.shape, obs_scale=tuple(policy.obs_scale))


def params_for(policy: Policy, params: GarbiParams | None = None) -> GarbiParams:
    return replace(params or GarbiParams(), actions=policy.actions)


def evaluate_policy(policy: Policy, episodes: int = 1000, seed: int = 12345,
                    greedy: bool = False, params: GarbiParams | None = None) -> dict:
    """Success rate, mean return and mean steps over ``episodes`` random resets (kernel)."""
    params = params_for(policy, params)
    returns, steps, successes, _ = one_run(seed, episodes, params, None, policy_config(policy),
                                           theta=policy.theta, greedy=greedy)
    result = summarise(returns.astype(np.float64), steps.astype(np.int64), successes)
    result.update({"seed": seed, "greedy": greedy})
    return result


def fixed_target_episode(policy: Policy, bearing_deg: float, distance_m: float, seed: int,
                         greedy: bool = False, params: GarbiParams | None = None):
    """One episode to a given target with the reference core; returns (return, steps,
    success, trajectory rows [x, y, heading, fx, fy, action], target_xy)."""
    params = params_for(policy, params)
    robot = VehicleState()
    target = task.target_from_polar(robot, math.radians(bearing_deg), distance_m, params)
    source = sim.LegacyUniforms(seed)
    start = sim.place(robot, target, params, source)
    ret, n, success, rows = evaluate_episode(policy.theta, start, source, params,
                                             policy_config(policy), greedy)
    return ret, n, success, rows, target


def fig9_episodes(policy: Policy, seed: int = 9, greedy: bool = False,
                  targets=FIG9_TARGETS, label_prefix: str = "") -> list[dict]:
    out = []
    for i, (bearing, distance) in enumerate(targets):
        ret, n, success, rows, target = fixed_target_episode(policy, bearing, distance,
                                                             seed + i, greedy)
        out.append({"xy": rows[:, :2], "target": target, "return": ret, "steps": n,
                    "success": success,
                    "label": f"{label_prefix}{bearing:+.0f}°, {distance:.1f} m: "
                             f"{n} steps{'' if success else ' (no success)'}"})
    return out


def goal_window(params: GarbiParams | None = None) -> tuple[float, float]:
    return goal_distance_window_m((params or GarbiParams()).task)


def hand_rule_action(observation: np.ndarray, params: GarbiParams) -> int:
    """docs/task.md's hand-written baseline: turn toward the target, go forward while f_x > 0.3,
    otherwise back up. Picks the action of the table whose signs match."""
    forward = observation[0] > 0.3
    right = observation[1] > 0.0
    for action in range(params.actions.n_actions):
        surge, yaw = params.actions.command(action)
        if (surge > 0) == forward and (yaw > 0) == right:
            return action
    raise ValueError("the action table has no (surge, yaw) sign pair for the hand rule")


def evaluate_hand_rule(episodes: int = 1000, seed: int = 12345,
                       params: GarbiParams | None = None) -> dict:
    """The hand-written rule in the reference core: the level a simple controller reaches."""
    params = params or GarbiParams()
    source = sim.LegacyUniforms(seed)
    returns = np.zeros(episodes)
    steps = np.zeros(episodes, dtype=np.int64)
    successes = np.zeros(episodes, dtype=bool)
    for episode in range(episodes):
        state, done, success, total = sim.start_episode(source, params), False, False, 0.0
        while not done:
            source.uniform()  # keep the stream aligned with the policy evaluations
            action = hand_rule_action(state.observation, params)
            state, reward, done, success = sim.advance(state, action, source, params)
            total += reward
        returns[episode], steps[episode], successes[episode] = total, state.steps, success
    result = summarise(returns, steps, successes)
    result.update({"seed": seed, "greedy": True, "policy": "docs/task.md hand-written rule"})
    return result


def hand_rule_network(gain: float = 20.0, sharpness: float = 10.0) -> Policy:
    """The hand-written rule as weights of the 4-3-4 network, so that the agent can fly it
    over the link like any policy file: hidden unit 0 says "far" (f_x > 0.3), unit 1 "target
    to starboard"; the output layer picks (+surge | -surge) x (+yaw | -yaw) from their signs.
    With these gains the softmax is nearly deterministic."""
    from garbi_hil.core import policy as mlp

    k, g = gain, sharpness
    w1, b1 = np.zeros((3, 4)), np.zeros(3)
    w1[0, 0], b1[0] = k, -0.3 * k      # h0 > 0: far -> forward
    w1[1, 1] = k                        # h1 > 0: target to starboard -> yaw +
    w2 = np.zeros((4, 3))
    w2[:, 0] = [g, g, -g, -g]           # actions: (+s,+y) (+s,-y) (-s,+y) (-s,-y)
    w2[:, 1] = [g, -g, g, -g]
    shape = mlp.PolicyShape()
    theta = mlp.pack({"w1": w1, "b1": b1, "w2": w2, "b2": np.zeros(4)}, shape)
    return Policy(theta=theta, shape=shape,
                  metadata={"origin": "hand-written rule (garbi_hil.train.evaluate)"})
