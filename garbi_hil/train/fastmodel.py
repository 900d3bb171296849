"""The task model as small compiled functions, for the objective measurements and the planner.

``garbi_hil.train.kernel`` keeps the whole training loop in one function for speed, so its
steps cannot be called on their own. This module provides one control step, the reward
event and a frozen-policy rollout that records every reward, with the kernel's arithmetic:
the same constants (``kernel.pack_constants``), the same camera function (``kernel._view``),
the core's own thrust allocation and sub-step (``garbi_hil.core.vehicle.allocate_thrust``
and ``substep``, compiled through ``garbi_hil.train.physics``), and the same operation
order in the policy. ``tests/studies/test_objective.py`` checks that rollouts
reproduce the kernel's frozen evaluation episode for episode, and that ``step`` agrees with
``garbi_hil.core.vehicle.step``.

A state is a float64 vector ``[x, y, cos psi, sin psi, u, r, f_port, f_stbd]`` (the
kernel carries the heading as its cosine and sine).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from garbi_hil.core import portable_math as pm
from garbi_hil.core import task as task_rules
from garbi_hil.core import vehicle
from garbi_hil.core.params import GarbiParams
from garbi_hil.train import kernel, physics  # noqa: F401 (physics: core functions, compiled)
from garbi_hil.train.kernel import (
    K_CAM_OFFSET,
    K_DEADBAND,
    K_EDGE_FY,
    K_FMAX,
    K_HALF_FOV,
    K_LOST_FAR,
    K_MAX_STEPS,
    K_NSUB,
    K_R_EDGE,
    K_R_LOST,
    K_R_STEP,
    K_R_SUCCESS,
    K_RESET_BEARING,
    K_RESET_DMAX,
    K_RESET_DMIN,
    K_SUCC_FX_MAX,
    K_SUCC_FX_MIN,
    K_SUCC_FY,
    N_HIDDEN,
    N_INPUTS,
    _view,
)

EVENT_SUCCESS, EVENT_EDGE, EVENT_STEP, EVENT_LOST = (
    task_rules.EVENT_SUCCESS, task_rules.EVENT_EDGE, task_rules.EVENT_STEP,
    task_rules.EVENT_LOST)
MODE_SAMPLE, MODE_GREEDY, MODE_FIXED = 0, 1, 2
N_STATE = 8


def common_targets(params: GarbiParams, seed: int, n: int) -> np.ndarray:
    """``n`` targets of the reset distribution, two uniforms each from the legacy generator
    seeded ``seed`` (``garbi_hil.core.task.reset_from_uniforms``). Unlike garbi-eval's
    resets, which share their stream with the actions, they do not depend on a policy."""
    source = np.random.RandomState(seed)
    out = np.zeros((n, 2))
    for e in range(n):
        _, out[e] = task_rules.reset_from_uniforms(source.random_sample(),
                                                   source.random_sample(), params)
    return out


def constants(params: GarbiParams) -> np.ndarray:
    """The kernel's constant vector for a frozen model (no learner)."""
    from garbi_hil.core.policy import PolicyConfig
    if params.task.feature_noise_std != 0.0:
        raise ValueError("the exact model needs feature_noise_std = 0 (no feature noise)")
    return kernel.pack_constants(params, None, PolicyConfig())


@nb.njit(cache=True, nogil=True)
def _clip_unit(x):
    """The core's ``vehicle.clip_unit``, compiled on its own: the smallest cached function,
    which ``tests/train/test_numba_cache.py`` compiles to find where the cache went."""
    return vehicle.clip_unit(x)


@nb.njit(cache=True, nogil=True)
def thrust_targets(action, k, act_surge, act_yaw):
    """Port and starboard thrust the action commands [N]: the core's allocation."""
    port, stbd = vehicle.allocate_thrust(act_surge[action], act_yaw[action], k[K_DEADBAND])
    return port * k[K_FMAX], stbd * k[K_FMAX]


@nb.njit(cache=True, nogil=True)
def step(state, out, action, k, act_surge, act_yaw):
    """One control period holding ``action``: ``out`` gets the state after it."""
    port, stbd = thrust_targets(action, k, act_surge, act_yaw)
    phys = kernel.substep_constants(k)
    st = (state[0], state[1], state[2], state[3], state[4], state[5], state[6], state[7])
    for _ in range(int(k[K_NSUB])):
        st = vehicle.substep(st, port, stbd, phys, False)
    for i in range(N_STATE):
        out[i] = st[i]


@nb.njit(cache=True, nogil=True)
def classify(fx, fy, visible, k):
    """The kernel's reward case for a view (success wins)."""
    if not visible:
        return EVENT_LOST
    if abs(fy) < k[K_SUCC_FY] and k[K_SUCC_FX_MIN] < fx < k[K_SUCC_FX_MAX]:
        return EVENT_SUCCESS
    if abs(fy) > k[K_EDGE_FY]:
        return EVENT_EDGE
    return EVENT_STEP


@nb.njit(cache=True, nogil=True)
def reward_of(event, k):
    if event == EVENT_SUCCESS:
        return k[K_R_SUCCESS]
    if event == EVENT_EDGE:
        return k[K_R_EDGE]
    if event == EVENT_STEP:
        return k[K_R_STEP]
    return k[K_R_LOST]


@nb.njit(cache=True, nogil=True)
def view_of(state, tx, ty, k):
    return _view(state[0], state[1], state[2], state[3], tx, ty, k)


@nb.njit(cache=True, nogil=True)
def reset_target(u_bearing, u_distance, k):
    """Target position of a reset from its two uniforms (robot at the origin, heading 0)."""
    bearing0 = (2.0 * u_bearing - 1.0) * k[K_RESET_BEARING] * k[K_HALF_FOV]
    dist0 = k[K_RESET_DMIN] + u_distance * (k[K_RESET_DMAX] - k[K_RESET_DMIN])
    return k[K_CAM_OFFSET] + dist0 * pm.cos(bearing0), dist0 * pm.sin(bearing0)


@nb.njit(cache=True, nogil=True)
def policy_forward(theta, obs, hidden, probs):
    """Hidden activations and action probabilities of the 4-3-4 network for a scaled
    observation, in the kernel's operation order."""
    n_out = probs.shape[0]
    o_b1 = N_HIDDEN * N_INPUTS
    o_w2 = o_b1 + N_HIDDEN
    o_b2 = o_w2 + n_out * N_HIDDEN
    for h in range(N_HIDDEN):
        acc = theta[o_b1 + h]
        for i in range(N_INPUTS):
            acc += theta[h * N_INPUTS + i] * obs[i]
        hidden[h] = pm.tanh(acc)
    top = -1e300
    for a in range(n_out):
        acc = theta[o_b2 + a]
        for h in range(N_HIDDEN):
            acc += theta[o_w2 + a * N_HIDDEN + h] * hidden[h]
        probs[a] = acc
        if acc > top:
            top = acc
    norm = 0.0
    for a in range(n_out):
        probs[a] = pm.exp(probs[a] - top)
        norm += probs[a]
    for a in range(n_out):
        probs[a] /= norm


@nb.njit(cache=True, nogil=True)
def rollouts(seed, n_episodes, k, act_surge, act_yaw, sgw, obs_scale, theta, mode,
             fixed_action, targets, out_rewards, out_offsets):
    """A frozen policy over ``n_episodes`` consecutive resets of the stream ``seed``,
    drawing the random numbers exactly as the kernel's evaluation does (two per reset, one
    per step). With a non-empty ``targets`` (rows of target x, y) episode e goes to
    ``targets[e]`` instead and the stream only draws the actions. ``mode``: sample from the
    network, take its most probable action, or hold ``fixed_action`` (the draw is still
    made). Rewards go into ``out_rewards`` episode after episode; episode e occupies
    ``out_offsets[e]:out_offsets[e + 1]``. Returns the number of successes."""
    np.random.seed(seed)  # noqa: NPY002 (numba: legacy generator only)
    n_out = act_surge.shape[0]
    window = sgw.shape[0]
    buf_fx = np.zeros(window)
    buf_fy = np.zeros(window)
    obs = np.zeros(N_INPUTS)
    hidden = np.zeros(N_HIDDEN)
    probs = np.zeros(n_out)
    state = np.zeros(N_STATE)
    nxt = np.zeros(N_STATE)
    max_steps = int(k[K_MAX_STEPS])
    lost_far = k[K_LOST_FAR] != 0.0
    pos = 0
    n_success = 0
    out_offsets[0] = 0
    for episode in range(n_episodes):
        if targets.shape[0] > 0:
            tx, ty = targets[episode, 0], targets[episode, 1]
        else:
            u_b = np.random.random()  # noqa: NPY002
            u_d = np.random.random()  # noqa: NPY002
            tx, ty = reset_target(u_b, u_d, k)
        state[:] = 0.0
        state[2] = 1.0
        fx, fy, visible = view_of(state, tx, ty, k)
        for j in range(window):
            buf_fx[j] = fx
            buf_fy[j] = fy
        dfx = 0.0
        dfy = 0.0
        for j in range(window):
            dfx += sgw[j] * buf_fx[j]
            dfy += sgw[j] * buf_fy[j]
        steps = 0
        while True:
            obs[0] = fx * obs_scale[0]
            obs[1] = fy * obs_scale[1]
            obs[2] = dfx * obs_scale[2]
            obs[3] = dfy * obs_scale[3]
            policy_forward(theta, obs, hidden, probs)
            draw = np.random.random()  # noqa: NPY002
            action = n_out - 1
            if mode == MODE_FIXED:
                action = fixed_action
            elif mode == MODE_GREEDY:
                for a in range(n_out):
                    if probs[a] > probs[action] or (probs[a] == probs[action] and a < action):
                        action = a
            else:
                cumulative = 0.0
                for a in range(n_out):
                    cumulative += probs[a]
                    if draw < cumulative:
                        action = a
                        break
            step(state, nxt, action, k, act_surge, act_yaw)
            state[:] = nxt
            steps += 1
            vfx, vfy, visible = view_of(state, tx, ty, k)
            if visible:
                fx, fy = vfx, vfy
            elif lost_far:
                fx = 1.0
            dfx = 0.0
            dfy = 0.0
            for j in range(window - 1):
                buf_fx[j] = buf_fx[j + 1]
                buf_fy[j] = buf_fy[j + 1]
                dfx += sgw[j] * buf_fx[j]
                dfy += sgw[j] * buf_fy[j]
            buf_fx[window - 1] = fx
            buf_fy[window - 1] = fy
            dfx += sgw[window - 1] * fx
            dfy += sgw[window - 1] * fy
            event = classify(fx, fy, visible, k)
            out_rewards[pos] = reward_of(event, k)
            pos += 1
            if event == EVENT_SUCCESS:
                n_success += 1
                break
            if steps >= max_steps:
                break
        out_offsets[episode + 1] = pos
    return n_success


def run_rollouts(params: GarbiParams, obs_scale, theta: np.ndarray | None, seed: int,
                 episodes: int, mode: int = MODE_SAMPLE, fixed_action: int = 0,
                 targets: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(rewards, offsets) of ``episodes`` consecutive episodes; see ``rollouts``."""
    if targets is None:
        targets = np.zeros((0, 2))
    elif targets.shape != (episodes, 2):
        raise ValueError(f"targets has shape {targets.shape}, expected ({episodes}, 2)")
    k = constants(params)
    surge, yaw = kernel.action_arrays(params)
    n_params = 4 * 3 + 3 + len(surge) * 3 + len(surge)
    theta = np.zeros(n_params) if theta is None else np.asarray(theta, dtype=np.float64)
    if theta.shape != (n_params,):
        raise ValueError(f"theta has shape {theta.shape}, expected ({n_params},)")
    rewards = np.zeros(episodes * params.task.max_steps)
    offsets = np.zeros(episodes + 1, np.int64)
    rollouts(seed, episodes, k, surge, yaw, kernel.sg_weights(params),
             np.asarray(obs_scale, dtype=np.float64), theta, mode, fixed_action,
             np.ascontiguousarray(targets, dtype=np.float64), rewards, offsets)
    return rewards[: offsets[-1]].copy(), offsets
