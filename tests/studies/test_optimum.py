"""The planner's optimum against brute force, its bound against real costs, and its model
step against the core."""

import functools
import math
from dataclasses import replace

import numpy as np
import pytest

from garbi_hil.core import task as task_rules
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.core.vehicle import step as core_step
from garbi_hil.train import fastmodel, kernel
from studies.optimum import planner as optimum

SHORT = GarbiParams().replace(task=replace(GarbiParams().task, episode_duration_s=0.6))
"""Episodes of 6 steps: 4^6 = 4,096 action sequences, few enough to enumerate."""


def target(bearing_deg, distance_m, params=SHORT):
    return task_rules.target_from_polar(VehicleState(), math.radians(bearing_deg), distance_m,
                                        params)


# Starts on both sides of what 6 steps can do: success reachable, success reachable only by
# some sequences, in the -20 band, too far to succeed (time-out), and lost on the way.
SHORT_STARTS = [(3.0, 1.65), (-4.0, 1.62), (6.0, 1.58), (27.0, 1.45), (-26.5, 1.5),
                (10.0, 2.4), (0.0, 1.30), (-12.0, 1.7)]


@functools.cache
def brute_force(bearing, distance):
    return optimum.enumerate_best(target(bearing, distance), SHORT)


@pytest.mark.parametrize("bearing,distance", SHORT_STARTS)
def test_planner_equals_brute_force_on_short_episodes(bearing, distance):
    xy = target(bearing, distance)
    brute = brute_force(bearing, distance)
    result = optimum.solve_target(xy, SHORT)
    assert result["solved"]
    assert result["best_return"] == result["return_bound"] == brute
    replayed, steps, _ = optimum.replay_core(xy, result["actions"], SHORT)
    assert replayed == brute and steps == len(result["actions"])


def test_short_starts_cover_success_timeout_and_edge():
    outcomes = [brute_force(b, d) for b, d in SHORT_STARTS]
    assert any(o > -6 for o in outcomes)  # some succeed inside 6 steps
    assert any(o <= -6 for o in outcomes)  # some cannot
    assert any(o <= -20 for o in outcomes)  # some pay the -20 band


def test_brute_force_is_the_maximum_over_sequences():
    """enumerate_best is at least the return of any sequence, and some sequence attains it."""
    rng = np.random.default_rng(7)
    xy = target(3.0, 1.65)
    best = brute_force(3.0, 1.65)
    returns = [play(xy, rng.integers(0, 4, size=6), SHORT)[0] for _ in range(40)]
    assert best >= max(returns)
    assert best == play(xy, optimum.solve_target(xy, SHORT)["actions"], SHORT)[0]


def play(xy, actions, params):
    """Core-model episode following ``actions`` until it ends: (return, actions used)."""
    from garbi_hil.core import sim
    source = sim.LegacyUniforms(0)
    state, total = sim.place(VehicleState(), tuple(xy), params, source), 0.0
    for n, a in enumerate(actions):
        state, reward, done, _ = sim.advance(state, int(a), source, params)
        total += reward
        if done:
            return total, list(actions[: n + 1])
    return total, list(actions)


FULL = GarbiParams()


def remaining_costs(xy, actions, params):
    """States along a complete episode of ``actions`` and the cost still to pay from each."""
    k = fastmodel.constants(params)
    surge, yaw = kernel.action_arrays(params)
    state, nxt = np.array([0, 0, 1, 0, 0, 0, 0, 0], float), np.zeros(8)
    states, costs = [], []
    for a in actions:
        states.append(state.copy())
        fastmodel.step(state, nxt, a, k, surge, yaw)
        state[:] = nxt
        fx, fy, visible = fastmodel.view_of(state, xy[0], xy[1], k)
        event = fastmodel.classify(fx, fy, visible, k)
        costs.append(-fastmodel.reward_of(event, k))
        if event == fastmodel.EVENT_SUCCESS or len(costs) == params.task.max_steps:
            break
    assert event == fastmodel.EVENT_SUCCESS or len(costs) == params.task.max_steps
    return states, np.cumsum(costs[::-1])[::-1], k


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bound_never_exceeds_the_cost_of_real_episodes(seed):
    """Admissible: at every state of complete episodes (the planner's, random actions, and
    one action held), the bound is at most the cost that episode still pays."""
    rng = np.random.default_rng(seed)
    bnd = optimum.bound_constants(FULL, fastmodel.constants(FULL))
    checked = 0
    for i in range(3):
        xy = task_rules.reset_from_uniforms(rng.random(), rng.random(), FULL)[1]
        plans = [optimum.solve_target(xy, FULL, node_limit=100_000)["actions"],
                 rng.integers(0, 4, size=500), [i] * 500]
        for actions in plans:
            if len(actions) == 0:
                continue
            states, to_go, k = remaining_costs(xy, actions, FULL)
            for t, (state, cost) in enumerate(zip(states, to_go, strict=True)):
                assert optimum.lower_bound(state, xy[0], xy[1], t, 1e300, k, bnd) <= cost
                checked += 1
    assert checked > 700


def test_bound_is_not_trivial():
    """Far from the goal the bound is well above zero, and in the band it counts -20s."""
    k = fastmodel.constants(FULL)
    bnd = optimum.bound_constants(FULL, k)
    rest = np.array([0, 0, 1, 0, 0, 0, 0, 0], float)
    far = target(0.0, 2.5, FULL)
    assert optimum.lower_bound(rest, far[0], far[1], 0, 1e300, k, bnd) >= 8
    edge = target(28.0, 1.4, FULL)
    assert optimum.lower_bound(rest, edge[0], edge[1], 0, 1e300, k, bnd) >= 20


def test_full_episode_optimum_replays_in_the_core_and_beats_the_hand_rule():
    from garbi_hil.core import sim
    from garbi_hil.train.evaluate import hand_rule_action
    for bearing, distance in [(15.0, 2.2), (-20.0, 1.6)]:
        xy = target(bearing, distance, FULL)
        result = optimum.solve_target(xy, FULL)
        assert result["solved"]
        ret, _, success = optimum.replay_core(xy, result["actions"], FULL)
        assert success and ret == result["best_return"]
        source = sim.LegacyUniforms(0)
        state, done, hand = sim.place(VehicleState(), xy, FULL, source), False, 0.0
        while not done:
            state, r, done, _ = sim.advance(state, hand_rule_action(state.observation, FULL),
                                            source, FULL)
            hand += r
        assert result["best_return"] >= hand


def test_model_step_matches_the_core_vehicle():
    params = FULL
    k = fastmodel.constants(params)
    surge, yaw = kernel.action_arrays(params)
    rng = np.random.default_rng(4)
    for _ in range(50):
        psi = rng.uniform(-math.pi, math.pi)
        v = VehicleState(rng.normal(), rng.normal(), psi, rng.uniform(-1, 1),
                         rng.uniform(-0.6, 0.6), rng.uniform(-160, 160), rng.uniform(-160, 160))
        a = int(rng.integers(0, 4))
        ref = core_step(v, *params.actions.command(a), params.task.control_period_s,
                        params.vehicle)
        state = np.array([v.x_m, v.y_m, math.cos(psi), math.sin(psi), v.surge_mps,
                          v.yaw_rate_rps, v.thrust_port_n, v.thrust_stbd_n])
        out = np.zeros(8)
        fastmodel.step(state, out, a, k, surge, yaw)
        assert out[[0, 1, 4, 5, 6, 7]] == pytest.approx(
            [ref.x_m, ref.y_m, ref.surge_mps, ref.yaw_rate_rps, ref.thrust_port_n,
             ref.thrust_stbd_n], abs=1e-12)
        assert math.atan2(out[3], out[2]) == pytest.approx(ref.heading_rad, abs=1e-12)


def test_planner_refuses_feature_noise():
    noisy = GarbiParams().replace(task=replace(GarbiParams().task, feature_noise_std=0.01))
    with pytest.raises(ValueError, match="noise"):
        optimum.solve_target(target(0.0, 2.0, noisy), noisy)


def test_gap_fraction_and_the_bound_guard(tmp_path):
    from studies.optimum import gap
    assert gap.fraction_closed(-590.0, -590.0, -16.0) == 0.0
    assert gap.fraction_closed(-16.0, -590.0, -16.0) == 1.0
    assert gap.fraction_closed(-303.0, -590.0, -16.0) == pytest.approx(0.5)
    # An optimum file whose "bound" a real rollout beats must be refused.
    xy = target(0.0, 1.45, FULL)  # in the goal window: one step of anything succeeds
    path = tmp_path / "optimum.csv"
    path.write_text("episode,target_x_m,target_y_m,return_bound,best_return,solved\n"
                    f"0,{xy[0]},{xy[1]},-5.0,,False\n")
    opt = gap.read_optimum(path)
    assert opt["bound"][0] == -5.0 and not opt["solved"][0] and opt["found"][0] == -math.inf
    with pytest.raises(SystemExit, match="bound is wrong"):
        gap.build_rows(opt, _objective_stub(tmp_path), repeats=1)


def _objective_stub(tmp_path):
    import json
    path = tmp_path / "objective.json"
    path.write_text(json.dumps({"trained": {}}))
    return path
