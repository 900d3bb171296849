"""The best return any policy can get: an exact planner with the full state and the model.

With no feature noise the task is deterministic: the reward of every step is a function of
the start and of the actions taken so far. So from a given start no policy - whatever it
observes or remembers, stochastic or not - can expect more than the best return over all
action sequences, and the mean of that maximum over a set of starts bounds the mean return
of every policy on those starts.

``solve`` finds that maximum by IDA* (iterative-deepening depth-first branch and bound)
over the 4 actions per step, with the model's own step (``garbi_hil.train.fastmodel``, the
kernel's arithmetic). Its pruning bound is admissible, that is never above the cost still to
pay, because it rests on over-approximations of the reachable set only:

* surge and yaw are decoupled and each is a monotone system of its thrust target (the lag
  and the damped rigid body keep order sub-step by sub-step: d u_{n+1}/d u_n =
  1 - dt (K_l + 2 K_q |u|) / m > 0, checked for the parameters in use), so holding the
  largest or the smallest thrust target bounds the speed and the yaw rate of every action
  sequence from above and below at every sub-step;
* hence the heading change lies between the sums of those yaw-rate bounds, and the camera
  moves at most the sum of dt max(|u_hi|, |u_lo|) (plus the focal offset times the turn);
* so the distance to the target lies within that displacement of today's, and its
  direction within asin(displacement / distance) of today's.

A step can end in success only if some distance in the goal window and some bearing
within +-0.2 of the half field of view are reachable then, and a step certainly costs -20
if every reachable bearing lies in the band. The bound is the cost of the earliest step
at which success is reachable, counting those certain -20 steps, or of the time-out.
Margins of ``EPS`` (1e-7 m or rad) cover rounding. IDA* with an admissible bound returns
the optimum; when a start exceeds its node budget, the last threshold that IDA* proved
(no sequence costs less) is still a valid bound and is reported as such.

    python -m studies.optimum.planner --out docs/results/optimum
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numba as nb
import numpy as np

from garbi_hil.core import sim
from garbi_hil.core import task as task_rules
from garbi_hil.core.camera import goal_distance_window_m, view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.core.vehicle import step as vehicle_step
from garbi_hil.provenance import code_version, environment
from garbi_hil.train import fastmodel, kernel
from garbi_hil.train.fastmodel import EVENT_SUCCESS, N_STATE
from garbi_hil.train.kernel import (
    K_ARM,
    K_CAM_OFFSET,
    K_DT,
    K_HALF_FOV,
    K_INERTIA,
    K_KL,
    K_KQ,
    K_LAG,
    K_MASS,
    K_MAX_STEPS,
    K_NL,
    K_NQ,
    K_NSUB,
)

EPS = 1e-7
"""Margin [m, rad] added on the reachable side of every test of the bound."""
EVAL_SEED = 12345
NODE_LIMIT = 200_000_000
"""Default node budget of ``solve_target`` (the command line uses a smaller one)."""

# Indices into the bound's constant vector.
(B_S_MAX, B_S_MIN, B_D_MAX, B_D_MIN, B_D_NEAR, B_D_FAR, B_SUCC_B, B_EDGE_B, B_C_MIN,
 B_C_EXTRA, B_C_SUCC, B_N) = range(12)

STATUS_SOLVED, STATUS_NODE_LIMIT = 0, 1


def bound_constants(params: GarbiParams, k: np.ndarray) -> np.ndarray:
    """Constants of the admissible bound, with the checks its argument needs."""
    t, v = params.task, params.vehicle
    surge, yaw = kernel.action_arrays(params)
    targets = [fastmodel.thrust_targets(a, k, surge, yaw) for a in range(len(surge))]
    sums = [p + s for p, s in targets]
    diffs = [p - s for p, s in targets]
    near, far = goal_distance_window_m(t)
    costs = {"step": -t.reward_step, "lost": -t.reward_lost, "edge": -t.reward_edge}
    c_min = min(costs.values())
    if c_min < 0.0 or -t.reward_success > c_min:
        raise ValueError("the planner needs non-positive rewards with success the best")
    # Monotone sub-steps up to 10 m/s and 20 rad/s, far beyond what the thrusters reach.
    dt = k[K_DT]
    if not (1.0 - dt * (v.surge_linear_drag + 2 * v.surge_quadratic_drag * 10.0)
            / v.surge_mass_kg > 0.0 and 1.0 - dt * (v.yaw_linear_drag + 2 * v.yaw_quadratic_drag
                                                    * 20.0) / v.yaw_inertia > 0.0):
        raise ValueError("sub-step too long for the monotone comparison the bound relies on")
    b = np.zeros(B_N)
    b[B_S_MAX], b[B_S_MIN] = max(sums), min(sums)
    b[B_D_MAX], b[B_D_MIN] = max(diffs), min(diffs)
    b[B_D_NEAR], b[B_D_FAR] = near, far
    b[B_SUCC_B] = t.success_fy_abs_max * params.camera.half_hfov_rad
    b[B_EDGE_B] = t.edge_fy_abs_min * params.camera.half_hfov_rad
    b[B_C_MIN] = c_min
    b[B_C_EXTRA] = max(0.0, costs["edge"] - c_min)
    b[B_C_SUCC] = -t.reward_success
    return b


@nb.njit(cache=True, nogil=True)
def _hits(lo, hi, half):
    """Does the angle interval [lo, hi] meet (-half, half) modulo 2 pi?"""
    if hi - lo >= 2.0 * math.pi:
        return True
    m = math.floor((lo + math.pi) / (2.0 * math.pi))
    lo -= 2.0 * math.pi * m
    hi -= 2.0 * math.pi * m
    if lo < half and hi > -half:
        return True
    return lo < half + 2.0 * math.pi and hi > 2.0 * math.pi - half


@nb.njit(cache=True, nogil=True)
def _inside_band(lo, hi, inner, outer):
    """Does the whole angle interval [lo, hi] lie in inner < |b| < outer (no wrap)?"""
    if hi - lo >= math.pi:
        return False
    m = math.floor((lo + math.pi) / (2.0 * math.pi))
    lo -= 2.0 * math.pi * m
    hi -= 2.0 * math.pi * m
    return (lo > inner and hi < outer) or (lo > -outer and hi < -inner)


@nb.njit(cache=True, nogil=True)
def _sin_range(lo, hi):
    """(min, max) of sin over the interval [lo, hi] (radians, hi - lo < 2 pi)."""
    two_pi = 2.0 * math.pi
    m = math.floor(lo / two_pi)
    a = lo - two_pi * m
    b = hi - two_pi * m
    s_lo, s_hi = math.sin(lo), math.sin(hi)
    top = max(s_lo, s_hi)
    bottom = min(s_lo, s_hi)
    # interior extremes at pi/2 + 2 pi n (max) and 3 pi/2 + 2 pi n (min)
    for c in (0.5 * math.pi, 2.5 * math.pi):
        if a <= c <= b:
            top = 1.0
    for c in (1.5 * math.pi, 3.5 * math.pi):
        if a <= c <= b:
            bottom = -1.0
    return bottom, top


@nb.njit(cache=True, nogil=True)
def lower_bound(state, tx, ty, steps_done, budget, k, bnd):
    """A lower bound on the cost (minus the return) still to come from ``state`` after
    ``steps_done`` steps. Once it is sure to exceed ``budget`` it returns early with a
    value above ``budget`` that is still a lower bound.

    The bearing b (target direction minus heading) is carried as an interval from step to
    step. Within a step the turn moves it by minus the heading change (between the sums of
    the yaw-rate bounds), and each sub-step's move of signed length l along the heading
    turns the line of sight by an angle of the sign of l sin(b) and of size at most
    asin(|l| |sin b| / d') < |l| |sin b| / (d' sqrt(1 - x^2)), d' the distance after the
    move (at least today's distance minus the travel so far) and x the largest |l| / d'.
    |sin b| and its sign are taken over an envelope of b during the step. With a focal
    offset the camera also moves sideways; the bound then falls back to a line-of-sight
    spread of asin(travel / distance) about today's direction."""
    x, y, c_psi, s_psi = state[0], state[1], state[2], state[3]
    u, r, fp, fs = state[4], state[5], state[6], state[7]
    off = k[K_CAM_OFFSET]
    dx = tx - (x + off * c_psi)
    dy = ty - (y + off * s_psi)
    d0 = math.sqrt(dx * dx + dy * dy)
    b0 = math.atan2(dy, dx) - math.atan2(s_psi, c_psi)
    dt, lag, arm = k[K_DT], k[K_LAG], k[K_ARM]
    g_u, g_r = dt / k[K_MASS], dt / k[K_INERTIA]
    kl, kq, nl, nq = k[K_KL], k[K_KQ], k[K_NL], k[K_NQ]
    s_max, s_min, d_max, d_min = bnd[B_S_MAX], bnd[B_S_MIN], bnd[B_D_MAX], bnd[B_D_MIN]
    near, far = bnd[B_D_NEAR] - EPS, bnd[B_D_FAR] + EPS
    succ_half = bnd[B_SUCC_B] + EPS
    edge_in, edge_out = bnd[B_EDGE_B] + EPS, k[K_HALF_FOV] - EPS
    c_min, c_extra, c_succ = bnd[B_C_MIN], bnd[B_C_EXTRA], bnd[B_C_SUCC]
    n_sub = int(k[K_NSUB])
    remaining = int(k[K_MAX_STEPS]) - steps_done
    f_hi = f_lo = fp + fs
    d_hi = d_lo = fp - fs
    u_hi = u_lo = u
    r_hi = r_lo = r
    psi_hi = psi_lo = 0.0
    b_lo = b_hi = b0
    travel = 0.0
    lost_track = off != 0.0
    certain_edges = 0
    for j in range(1, remaining + 1):
        turn_hi = turn_lo = 0.0  # heading change bounds within this step
        peak_hi = trough_lo = 0.0  # their extreme partial sums (0 included)
        ahead = behind = 0.0  # forward and backward travel bounds within this step
        longest = 0.0
        for _ in range(n_sub):
            f_hi += (s_max - f_hi) * lag
            f_lo += (s_min - f_lo) * lag
            u_hi += g_u * (f_hi - kl * u_hi - kq * u_hi * abs(u_hi))
            u_lo += g_u * (f_lo - kl * u_lo - kq * u_lo * abs(u_lo))
            d_hi += (d_max - d_hi) * lag
            d_lo += (d_min - d_lo) * lag
            r_hi += g_r * (d_hi * arm - nl * r_hi - nq * r_hi * abs(r_hi))
            r_lo += g_r * (d_lo * arm - nl * r_lo - nq * r_lo * abs(r_lo))
            turn_hi += dt * r_hi
            turn_lo += dt * r_lo
            peak_hi = max(peak_hi, turn_hi)
            trough_lo = min(trough_lo, turn_lo)
            ahead += dt * max(u_hi, 0.0)
            behind += dt * max(-u_lo, 0.0)
            length = dt * max(abs(u_hi), abs(u_lo))
            longest = max(longest, length)
            travel += length
        psi_hi += turn_hi
        psi_lo += turn_lo
        if not lost_track:
            nearest = d0 - travel
            if nearest <= 0.0 or 2.0 * longest >= nearest:
                lost_track = True
            else:
                stretch = 1.0 / (nearest * math.sqrt(1.0 - (longest / nearest) ** 2))
                sweep = max(ahead, behind) * stretch + EPS
                env_lo = b_lo - peak_hi - sweep - EPS
                env_hi = b_hi - trough_lo + sweep + EPS
                if env_hi - env_lo >= math.pi:
                    lost_track = True
                else:
                    sin_lo, sin_hi = _sin_range(env_lo, env_hi)
                    s_abs = max(abs(sin_lo), abs(sin_hi))
                    up = ahead * s_abs * stretch + EPS
                    down = behind * s_abs * stretch + EPS
                    if sin_lo >= 0.0:  # forward moves push b up, backward moves down
                        b_lo -= turn_hi + down
                        b_hi -= turn_lo - up
                    elif sin_hi <= 0.0:
                        b_lo -= turn_hi + up
                        b_hi -= turn_lo - down
                    else:
                        b_lo -= turn_hi + max(up, down)
                        b_hi -= turn_lo - max(up, down)
                    b_lo -= EPS
                    b_hi += EPS
        moved = travel + off * max(abs(psi_hi), abs(psi_lo)) + EPS
        if lost_track:
            spread = math.asin(moved / d0) + EPS if moved < d0 else 4.0 * math.pi
            lo = b0 - spread - psi_hi - EPS
            hi = b0 + spread - psi_lo + EPS
        else:
            lo, hi = b_lo, b_hi
        if d0 - moved < far and d0 + moved > near and _hits(lo, hi, succ_half):
            return c_succ + (j - 1) * c_min + certain_edges * c_extra
        if _inside_band(lo, hi, edge_in, edge_out):
            certain_edges += 1
        later = min(c_succ + j * c_min, remaining * c_min) + certain_edges * c_extra
        if later > budget:
            return later
    return remaining * c_min + certain_edges * c_extra


@nb.njit(cache=True, nogil=True)
def _event_cost(state, tx, ty, k):
    fx, fy, visible = fastmodel.view_of(state, tx, ty, k)
    event = fastmodel.classify(fx, fy, visible, k)
    return event, -fastmodel.reward_of(event, k)


@nb.njit(cache=True, nogil=True)
def _dfs(tx, ty, k, act_surge, act_yaw, bnd, limit, node_limit, out_path, out):
    """One IDA* iteration: depth-first from the reset pose for a sequence of cost at most
    ``limit``, stopping at the first; children whose f (cost so far plus the bound) exceeds
    ``limit`` are pruned and the least such f is kept. ``out`` = [cost found (-1 none), its
    length, least pruned f, nodes expanded, 1 if the iteration finished (0: node limit)]."""
    n_act = act_surge.shape[0]
    max_steps = int(k[K_MAX_STEPS])
    states = np.zeros((max_steps + 1, N_STATE))
    children = np.zeros((max_steps + 1, n_act, N_STATE))
    child_cost = np.zeros((max_steps + 1, n_act))
    child_f = np.zeros((max_steps + 1, n_act))
    order = np.zeros((max_steps + 1, n_act), np.int64)
    n_open = np.zeros(max_steps + 1, np.int64)
    ptr = np.zeros(max_steps + 1, np.int64)
    g = np.zeros(max_steps + 1)
    path = np.zeros(max_steps + 1, np.int64)
    states[0, 2] = 1.0
    next_limit = 1e300
    nodes = 0
    depth = 0
    expand = True
    while depth >= 0:
        if expand:
            expand = False
            nodes += 1
            if nodes > node_limit:
                out[0], out[1], out[2], out[3], out[4] = -1.0, 0.0, next_limit, nodes, 0.0
                return
            count = 0
            for a in range(n_act):
                fastmodel.step(states[depth], children[depth, a], a, k, act_surge, act_yaw)
                event, c = _event_cost(children[depth, a], tx, ty, k)
                cost = g[depth] + c
                if event == EVENT_SUCCESS or depth + 1 >= max_steps:
                    if cost <= limit:
                        path[depth] = a
                        for i in range(depth + 1):
                            out_path[i] = path[i]
                        out[0], out[1], out[2], out[3], out[4] = (cost, depth + 1, next_limit,
                                                                  nodes, 1.0)
                        return
                    next_limit = min(next_limit, cost)
                    continue
                f = cost + lower_bound(children[depth, a], tx, ty, depth + 1, limit - cost, k,
                                       bnd)
                if f > limit:
                    next_limit = min(next_limit, f)
                    continue
                child_cost[depth, a] = cost
                child_f[depth, a] = f
                pos = count  # insertion by f; ties keep the action order
                while pos > 0 and child_f[depth, order[depth, pos - 1]] > f:
                    order[depth, pos] = order[depth, pos - 1]
                    pos -= 1
                order[depth, pos] = a
                count += 1
            n_open[depth] = count
            ptr[depth] = 0
        if ptr[depth] < n_open[depth]:
            a = order[depth, ptr[depth]]
            ptr[depth] += 1
            path[depth] = a
            states[depth + 1, :] = children[depth, a]
            g[depth + 1] = child_cost[depth, a]
            depth += 1
            expand = True
        else:
            depth -= 1
    out[0], out[1], out[2], out[3], out[4] = -1.0, 0.0, next_limit, nodes, 1.0


@nb.njit(cache=True, nogil=True)
def solve(tx, ty, k, act_surge, act_yaw, bnd, node_limit, out_actions, out_info):
    """IDA* from the reset pose (origin, heading 0, at rest) to the target (tx, ty).

    The first threshold is the bound at the start; each finished iteration without a
    sequence proves that none costs less than the least pruned f, which becomes the next
    threshold. ``out_actions`` gets an optimal sequence; ``out_info`` = [status, its cost
    (-1 none), proven lower bound on the optimal cost, nodes, iterations, its length].
    With STATUS_NODE_LIMIT no sequence is returned and the proven bound is the threshold of
    the unfinished iteration."""
    out = np.zeros(5)
    threshold = lower_bound(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), tx, ty, 0,
                            1e300, k, bnd)
    nodes = 0
    iterations = 0
    while True:
        iterations += 1
        _dfs(tx, ty, k, act_surge, act_yaw, bnd, threshold, node_limit - nodes, out_actions,
             out)
        nodes += int(out[3])
        if out[0] >= 0.0:
            out_info[0], out_info[1], out_info[2] = STATUS_SOLVED, out[0], out[0]
            out_info[3], out_info[4], out_info[5] = nodes, iterations, out[1]
            return
        if out[4] == 0.0:
            out_info[0], out_info[1], out_info[2] = STATUS_NODE_LIMIT, -1.0, threshold
            out_info[3], out_info[4], out_info[5] = nodes, iterations, 0
            return
        threshold = out[2]


def _kernel_inputs(params: GarbiParams):
    k = fastmodel.constants(params)
    surge, yaw = kernel.action_arrays(params)
    return k, bound_constants(params, k), surge, yaw


def solve_target(target_xy, params: GarbiParams, node_limit: int = NODE_LIMIT) -> dict:
    """IDA* from the reset pose to one target, within ``node_limit`` nodes."""
    k, bnd, surge, yaw = _kernel_inputs(params)
    actions = np.zeros(params.task.max_steps, np.int64)
    info = np.zeros(6)
    t0 = time.perf_counter()
    solve(float(target_xy[0]), float(target_xy[1]), k, surge, yaw, bnd, node_limit, actions,
          info)
    solved = int(info[0]) == STATUS_SOLVED
    return {"solved": solved,
            "best_return": -float(info[1]) if solved else None,
            "return_bound": -float(info[2]),
            "nodes": int(info[3]), "iterations": int(info[4]),
            "actions": actions[: int(info[5])].tolist(),
            "time_s": time.perf_counter() - t0}


def replay_core(target_xy, actions, params: GarbiParams) -> tuple[float, int, bool]:
    """Return, steps and success of an action sequence in the reference core model."""
    source = sim.LegacyUniforms(0)  # unused: no feature noise
    state = sim.place(VehicleState(), tuple(target_xy), params, source)
    total, done, success = 0.0, False, False
    for a in actions:
        if done:
            raise ValueError("the sequence continues after the episode ended")
        state, reward, done, success = sim.advance(state, int(a), source, params)
        total += reward
    return total, state.steps, success and done


def enumerate_best(target_xy, params: GarbiParams) -> float:
    """Brute force: the best return over all 4^n action sequences of the (short) episode,
    with the reference core's vehicle step, camera and reward rules (the reward needs no
    feature history). For tests: exponential in the episode length."""
    task, n_act = params.task, params.actions.n_actions
    target_xy = (float(target_xy[0]), float(target_xy[1]))

    def best(vehicle, steps, total):
        out = -math.inf
        for a in range(n_act):
            nxt = vehicle_step(vehicle, *params.actions.command(a), task.control_period_s,
                               params.vehicle)
            view = view_target(nxt, target_xy, params.camera, task)
            event = task_rules.classify(view.fx, view.fy, view.visible, task)
            value = total + task_rules.reward_for(event, task)
            if event != task_rules.EVENT_SUCCESS and steps + 1 < task.max_steps:
                value = best(nxt, steps + 1, value)
            out = max(out, value)
        return out

    return best(VehicleState(), 0, 0.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000, help="targets [1000]")
    ap.add_argument("--seed", type=int, default=EVAL_SEED, help="target seed [12345]")
    ap.add_argument("--bearing-fraction", type=float, default=1.0,
                    help="TaskParams.reset_bearing_fraction [1 = full FOV]")
    ap.add_argument("--node-limit", type=int, default=1_000_000,
                    help="IDA* nodes per start; past it the proven bound is kept "
                         "[%(default)s]")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("docs/results/optimum"))
    args = ap.parse_args(argv)
    argv_list = sys.argv[1:] if argv is None else list(argv)
    version = code_version()
    base = GarbiParams()
    params = base.replace(task=replace(base.task,
                                       reset_bearing_fraction=args.bearing_fraction))
    targets = fastmodel.common_targets(params, args.seed, args.episodes)
    solve_target(targets[0], params)  # compile

    def work(xy):
        return solve_target(xy, params, args.node_limit)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(work, targets))
    wall = time.perf_counter() - t0
    rows = []
    for e, (xy, res) in enumerate(zip(targets, results, strict=True)):
        bearing = math.atan2(xy[1], xy[0] - params.camera.forward_offset_m)
        row = {"episode": e, "target_x_m": xy[0], "target_y_m": xy[1],
               "bearing_deg": math.degrees(bearing),
               "distance_m": math.hypot(xy[0] - params.camera.forward_offset_m, xy[1]),
               "solved": res["solved"], "return_bound": res["return_bound"],
               "best_return": res["best_return"], "nodes": res["nodes"],
               "iterations": res["iterations"], "time_s": round(res["time_s"], 4),
               "actions": "".join(map(str, res["actions"]))}
        if res["best_return"] is not None:
            ret, _, success = replay_core(xy, res["actions"], params)
            if ret != res["best_return"] or res["best_return"] > res["return_bound"]:
                raise SystemExit(f"target {e}: core replay gives {ret}, planner "
                                 f"{res['best_return']}, bound {res['return_bound']}")
        rows.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.with_suffix(".csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    bounds = np.array([r["return_bound"] for r in rows])
    summary = {
        "targets": len(rows), "solved": int(sum(r["solved"] for r in rows)),
        "mean_return_bound": float(bounds.mean()),
        "mean_return_bound_sem": float(bounds.std(ddof=1) / math.sqrt(len(bounds))),
        "targets_unsolved": [r["episode"] for r in rows if not r["solved"]],
        "nodes_total": int(sum(r["nodes"] for r in rows)),
        "wall_time_s": round(wall, 1)}
    meta = {"command": "python -m studies.optimum.planner " + " ".join(argv_list),
            "argv": argv_list, "code_version": version, "environment": environment(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "config": {"seed": args.seed, "episodes": args.episodes,
                       "node_limit": args.node_limit,
                       "jobs": args.jobs, "eps": EPS,
                       "targets": "fastmodel.common_targets(params, seed, episodes): two "
                                  "uniforms per reset from RandomState(seed)",
                       "params": params.to_dict()},
            "definitions": {
                "return_bound": "proven: no action sequence from this start returns more",
                "best_return": "return of the best sequence found (replayed in the core "
                               "model); equals return_bound when solved",
                "mean_return_bound": "upper bound on the mean return of any policy over "
                                     "these starts"},
            "summary": summary}
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
