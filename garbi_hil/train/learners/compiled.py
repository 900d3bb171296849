"""Compiled pieces the learners share: the episode (reset, one control period, features,
reward), tile coding, sparse replacing traces and the 4-3-n policy network.

The physics and the camera are ``garbi_hil.train.fastmodel``'s (``step``, ``view_of``,
``classify``, ``reward_of``, ``reset_target``, on ``kernel.pack_constants``); the
Savitzky-Golay window is updated in the kernel's order. ``tests/train/test_learners.py`` checks
tile indices against ``garbi_hil.core.td`` and the policy gradient against finite
differences and against the kernel (bit for bit).

An episode lives in one float64 vector ``E``: the state (8 values, ``fastmodel``'s layout),
the target x, y, the features f_x, f_y, df_x/dt, df_y/dt, then the window of f_x and of f_y.

numba's cache (``cache=True``) checks only the calling function's own source file, so
``garbi_hil.train.numba_cache`` keeps one cache folder per version of the compiled code:
an edit to ``fastmodel`` or ``kernel`` recompiles these loops too.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from garbi_hil.train import fastmodel
from garbi_hil.train.fastmodel import (
    EVENT_SUCCESS,
    N_STATE,
    classify,
    policy_forward,
    reset_target,
    reward_of,
    step,
    view_of,
)
from garbi_hil.train.kernel import K_LOST_FAR, K_MAX_STEPS, N_HIDDEN, N_INPUTS

E_TX, E_TY = N_STATE, N_STATE + 1
E_OBS = N_STATE + 2
E_BUF = E_OBS + 4
__all__ = ["EVENT_SUCCESS", "fastmodel", "policy_forward"]


def env_size(window: int) -> int:
    return E_BUF + 2 * window


@nb.njit(cache=True, nogil=True)
def env_reset(E, tx, ty, k, sgw):
    """Robot at the origin at rest, heading 0, target at (tx, ty); the window is filled with
    the first view, so the derivatives start at zero (as the kernel)."""
    window = sgw.shape[0]
    E[:N_STATE] = 0.0
    E[2] = 1.0
    E[E_TX], E[E_TY] = tx, ty
    fx, fy, _ = view_of(E, tx, ty, k)
    dfx = 0.0
    dfy = 0.0
    for j in range(window):
        E[E_BUF + j] = fx
        E[E_BUF + window + j] = fy
        dfx += sgw[j] * fx
        dfy += sgw[j] * fy
    E[E_OBS], E[E_OBS + 1], E[E_OBS + 2], E[E_OBS + 3] = fx, fy, dfx, dfy


@nb.njit(cache=True, nogil=True)
def env_reset_drawn(E, episode, targets, k, sgw):
    """Reset to ``targets[episode]`` if targets are given, else to two fresh uniforms."""
    if targets.shape[0] > 0:
        env_reset(E, targets[episode, 0], targets[episode, 1], k, sgw)
    else:
        u_b = np.random.random()  # noqa: NPY002 (numba: legacy generator only)
        u_d = np.random.random()  # noqa: NPY002
        tx, ty = reset_target(u_b, u_d, k)
        env_reset(E, tx, ty, k, sgw)


@nb.njit(cache=True, nogil=True)
def env_advance(E, nxt, action, k, act_surge, act_yaw, sgw):
    """One control period holding ``action``; returns (reward, event). The features hold
    their last values while the target is out of view (f_x = 1 with ``lost_fx_far``)."""
    window = sgw.shape[0]
    step(E, nxt, action, k, act_surge, act_yaw)
    E[:N_STATE] = nxt[:N_STATE]
    tx, ty = E[E_TX], E[E_TY]
    vfx, vfy, visible = view_of(E, tx, ty, k)
    fx, fy = E[E_OBS], E[E_OBS + 1]
    if visible:
        fx, fy = vfx, vfy
    elif k[K_LOST_FAR] != 0.0:
        fx = 1.0
    dfx = 0.0
    dfy = 0.0
    bx, by = E_BUF, E_BUF + window
    for j in range(window - 1):
        E[bx + j] = E[bx + j + 1]
        E[by + j] = E[by + j + 1]
        dfx += sgw[j] * E[bx + j]
        dfy += sgw[j] * E[by + j]
    E[bx + window - 1] = fx
    E[by + window - 1] = fy
    dfx += sgw[window - 1] * fx
    dfy += sgw[window - 1] * fy
    E[E_OBS], E[E_OBS + 1], E[E_OBS + 2], E[E_OBS + 3] = fx, fy, dfx, dfy
    event = classify(fx, fy, visible, k)
    return reward_of(event, k), event


@nb.njit(cache=True, nogil=True)
def max_steps_of(k):
    return int(k[K_MAX_STEPS])


# --- tile coding (garbi_hil.core.td.tile_indices) -----------------------------------------

@nb.njit(cache=True, nogil=True)
def tile_indices(E, low, high, bins, out):
    """The active feature of each grid for the features in ``E`` into ``out``."""
    tilings = out.shape[0]
    per_tiling = 1
    for d in range(4):
        per_tiling *= bins[d] + 1
    for t in range(tilings):
        index = 0
        for d in range(4):
            span = high[d] - low[d]
            x = min(1.0, max(0.0, (E[E_OBS + d] - low[d]) / span)) * bins[d]
            offset = ((t * (2 * d + 1)) % tilings + 0.5) / tilings
            index = index * (bins[d] + 1) + int(math.floor(x + offset))
        out[t] = t * per_tiling + index


@nb.njit(cache=True, nogil=True)
def linear_value(w, feats, stride, column):
    """sum over grids of w[feat * stride + column] (Q(y, a) or V(y))."""
    acc = 0.0
    for t in range(feats.shape[0]):
        acc += w[feats[t] * stride + column]
    return acc


# --- sparse replacing traces --------------------------------------------------------------
# e is dense; ``active[:n]`` lists exactly the entries with e != 0, so decaying and
# applying the trace cost O(n), not O(len(e)).

@nb.njit(cache=True, nogil=True)
def trace_clear(e, active, n):
    for j in range(n):
        e[active[j]] = 0.0
    return 0


@nb.njit(cache=True, nogil=True)
def trace_decay(e, active, n, factor, cut):
    """e <- factor e, entries below ``cut`` dropped; returns the new count."""
    j = 0
    while j < n:
        i = active[j]
        v = e[i] * factor
        if v < cut:
            e[i] = 0.0
            n -= 1
            active[j] = active[n]
        else:
            e[i] = v
            j += 1
    return n


@nb.njit(cache=True, nogil=True)
def trace_replace(e, active, n, index):
    """e[index] = 1 (a replacing trace); returns the new count."""
    if e[index] == 0.0:
        active[n] = index
        n += 1
    e[index] = 1.0
    return n


@nb.njit(cache=True, nogil=True)
def trace_apply(w, e, active, n, step_size):
    """w <- w + step_size e."""
    for j in range(n):
        i = active[j]
        w[i] += step_size * e[i]


# --- the policy network (the kernel's 4-3-n MLP and softmax, same arithmetic) -------------

@nb.njit(cache=True, nogil=True)
def sample(probs, draw):
    """Inverse-CDF draw (the last action if rounding leaves the draw above the sum)."""
    n_out = probs.shape[0]
    cumulative = 0.0
    for a in range(n_out):
        cumulative += probs[a]
        if draw < cumulative:
            return a
    return n_out - 1


@nb.njit(cache=True, nogil=True)
def most_probable(probs):
    best = 0
    for a in range(1, probs.shape[0]):
        if probs[a] > probs[best]:
            best = a
    return best


@nb.njit(cache=True, nogil=True)
def grad_log_policy(theta, obs, hidden, probs, action, grad):
    """d log mu_action / d theta (paper eqs. 3-7) from the forward pass's values."""
    n_out = probs.shape[0]
    o_b1 = N_HIDDEN * N_INPUTS
    o_w2 = o_b1 + N_HIDDEN
    o_b2 = o_w2 + n_out * N_HIDDEN
    for a in range(n_out):
        delta = -probs[a]
        if action == a:
            delta += 1.0
        for h in range(N_HIDDEN):
            grad[o_w2 + a * N_HIDDEN + h] = delta * hidden[h]
        grad[o_b2 + a] = delta
    for h in range(N_HIDDEN):
        back = 0.0
        for a in range(n_out):
            back += theta[o_w2 + a * N_HIDDEN + h] * grad[o_b2 + a]
        dh = (1.0 - hidden[h] * hidden[h]) * back
        for i in range(N_INPUTS):
            grad[h * N_INPUTS + i] = dh * obs[i]
        grad[o_b1 + h] = dh
