"""The environment's compiled step: one control period of N lanes in one numba call.

The physics, camera, reward case and reset geometry are ``garbi_hil.train.fastmodel``'s
(``step``, ``view_of``, ``classify``, ``reward_of``, ``reset_target``), which carry the
training kernel's arithmetic; this module only adds what an environment keeps between
calls: the Savitzky-Golay window of each lane, its step count, and Gymnasium's next-step
autoreset. The single environment is the batch of one.

A lane's memory is one float64 row (``lane_memory``), so that a step is a call with three
arguments (numba's dispatch costs about 0.1 us per argument, more than the step's own
arithmetic once it has a dozen):

- ``[M_STATE:+8]``: ``[x, y, cos psi, sin psi, u, r, f_port, f_stbd]`` (fastmodel's layout);
- ``[M_TARGET:+2]``: target x, y [m];
- ``[M_STEPS]``: control steps taken in the episode;
- ``[M_OBS:+4]``: the observation;
- ``[M_NEXT:+8]``: scratch for the next state;
- ``[M_WINDOW:+2W]``: the last W measured f_x, then the last W f_y, oldest first.

The constants are one vector too (``pack_constants``): the kernel's constants, the action
table, the Savitzky-Golay weights and the observation scale.

The observation is ``[f_x, f_y, df_x/dt, df_y/dt] * obs_scale``, the derivatives being the
window's dot product with the uniform Savitzky-Golay weights, summed in the kernel's order.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from garbi_hil.core.params import GarbiParams
from garbi_hil.train import fastmodel, kernel
from garbi_hil.train.kernel import K_LOST_FAR, K_MAX_STEPS, K_N_CONST

# Per-lane outcome codes of ``batch_step`` (besides the reward).
RUNNING, TERMINATED, TRUNCATED, WAS_RESET = 0, 1, 2, 3

M_STATE, M_TARGET, M_STEPS, M_OBS, M_NEXT, M_WINDOW = 0, 8, 10, 11, 15, 23
C_HEADER = 2  # const[0] = number of actions, const[1] = window length


def pack_constants(params: GarbiParams, obs_scale) -> np.ndarray:
    surge, yaw = kernel.action_arrays(params)
    sgw = kernel.sg_weights(params)
    head = np.array([len(surge), len(sgw)], dtype=np.float64)
    return np.concatenate([head, fastmodel.constants(params), surge, yaw, sgw,
                           np.asarray(obs_scale, dtype=np.float64)])


def lane_memory(n: int, params: GarbiParams) -> np.ndarray:
    """Zeroed memory for ``n`` lanes."""
    return np.zeros((n, M_WINDOW + 2 * params.task.sg_window))


@nb.njit(cache=True, nogil=True, inline="always")
def _unpack(const):
    n_act = int(const[0])
    w = int(const[1])
    a = C_HEADER + K_N_CONST
    k = const[C_HEADER:a]
    surge = const[a:a + n_act]
    yaw = const[a + n_act:a + 2 * n_act]
    sgw = const[a + 2 * n_act:a + 2 * n_act + w]
    scale = const[a + 2 * n_act + w:a + 2 * n_act + w + 4]
    return k, surge, yaw, sgw, scale


@nb.njit(cache=True, nogil=True)
def _write_obs(mem, sgw, scale):
    w = sgw.shape[0]
    dfx = 0.0
    dfy = 0.0
    for j in range(w):
        dfx += sgw[j] * mem[M_WINDOW + j]
        dfy += sgw[j] * mem[M_WINDOW + w + j]
    mem[M_OBS] = mem[M_WINDOW + w - 1] * scale[0]
    mem[M_OBS + 1] = mem[M_WINDOW + 2 * w - 1] * scale[1]
    mem[M_OBS + 2] = dfx * scale[2]
    mem[M_OBS + 3] = dfy * scale[3]


@nb.njit(cache=True, nogil=True)
def reset_lane(mem, tx, ty, const):
    """Robot at the origin, heading 0, at rest, thrusters idle; target at (tx, ty). The
    window is filled with the first view, so the derivatives start at (about) zero."""
    k, _, _, sgw, scale = _unpack(const)
    w = sgw.shape[0]
    for i in range(8):
        mem[M_STATE + i] = 0.0
    mem[M_STATE + 2] = 1.0
    mem[M_TARGET] = tx
    mem[M_TARGET + 1] = ty
    mem[M_STEPS] = 0.0
    fx, fy, visible = fastmodel.view_of(mem[M_STATE:M_STATE + 8], tx, ty, k)
    if not visible and k[K_LOST_FAR] != 0.0:
        fx = 1.0  # the core's rule for a start outside the view (a reset bearing > FOV)
    for j in range(w):
        mem[M_WINDOW + j] = fx
        mem[M_WINDOW + w + j] = fy
    _write_obs(mem, sgw, scale)


@nb.njit(cache=True, nogil=True)
def step_lane(mem, action, const):
    """One control period holding ``action``; returns the reward event."""
    k, surge, yaw, sgw, scale = _unpack(const)
    w = sgw.shape[0]
    state = mem[M_STATE:M_STATE + 8]
    nxt = mem[M_NEXT:M_NEXT + 8]
    fastmodel.step(state, nxt, action, k, surge, yaw)
    state[:] = nxt
    mem[M_STEPS] += 1.0
    fx = mem[M_WINDOW + w - 1]
    fy = mem[M_WINDOW + 2 * w - 1]
    vfx, vfy, visible = fastmodel.view_of(state, mem[M_TARGET], mem[M_TARGET + 1], k)
    if visible:
        fx, fy = vfx, vfy
    elif k[K_LOST_FAR] != 0.0:
        fx = 1.0
    # While lost the tracker repeats its last detection, so the derivatives decay to 0.
    for j in range(w - 1):
        mem[M_WINDOW + j] = mem[M_WINDOW + j + 1]
        mem[M_WINDOW + w + j] = mem[M_WINDOW + w + j + 1]
    mem[M_WINDOW + w - 1] = fx
    mem[M_WINDOW + 2 * w - 1] = fy
    _write_obs(mem, sgw, scale)
    return fastmodel.classify(fx, fy, visible, k)


@nb.njit(cache=True, nogil=True)
def batch_step(actions, mem, const, pending, reset_xy, obs, rewards, outcome):
    """Every lane's step, with next-step autoreset: a lane whose episode ended on the
    previous call (``pending``) ignores its action and restarts at ``reset_xy[lane]``
    (reward 0, outcome WAS_RESET); any other lane takes its step. ``pending`` is updated
    for the next call and ``obs`` gets every lane's observation. Returns the number of
    lanes that reset, whose ``reset_xy`` rows the caller must refill."""
    k = const[C_HEADER:C_HEADER + K_N_CONST]
    max_steps = k[K_MAX_STEPS]
    n_reset = 0
    for lane in range(actions.shape[0]):
        row = mem[lane]
        if pending[lane]:
            reset_lane(row, reset_xy[lane, 0], reset_xy[lane, 1], const)
            pending[lane] = False
            rewards[lane] = 0.0
            outcome[lane] = WAS_RESET
            n_reset += 1
        else:
            event = step_lane(row, actions[lane], const)
            rewards[lane] = fastmodel.reward_of(event, k)
            if event == fastmodel.EVENT_SUCCESS:
                outcome[lane] = TERMINATED
                pending[lane] = True
            elif row[M_STEPS] >= max_steps:
                outcome[lane] = TRUNCATED
                pending[lane] = True
            else:
                outcome[lane] = RUNNING
        for i in range(4):
            obs[lane, i] = row[M_OBS + i]
    return n_reset


@nb.njit(cache=True, nogil=True)
def reset_targets(uniforms, const, out):
    """Target positions of resets from rows of (u_bearing, u_distance)."""
    k = const[C_HEADER:C_HEADER + K_N_CONST]
    for i in range(uniforms.shape[0]):
        out[i, 0], out[i, 1] = fastmodel.reset_target(uniforms[i, 0], uniforms[i, 1], k)


@nb.njit(cache=True, nogil=True)
def _dense_argmax(x, w1, b1, w2, b2, w3, b3, relu):
    """Argmax (first of equals) of a 2-hidden-layer MLP, tanh or ReLU hidden units."""
    h1 = w1 @ x + b1
    h2 = np.empty(w2.shape[0])
    for i in range(h1.shape[0]):
        h1[i] = max(h1[i], 0.0) if relu else np.tanh(h1[i])
    h2[:] = w2 @ h1 + b2
    for i in range(h2.shape[0]):
        h2[i] = max(h2[i], 0.0) if relu else np.tanh(h2[i])
    out = w3 @ h2 + b3
    best = 0
    for a in range(1, out.shape[0]):
        if out[a] > out[best]:
            best = a
    return best


@nb.njit(cache=True, nogil=True)
def dense_greedy_episodes(seed, w1, b1, w2, b2, w3, b3, relu, const, returns, steps_out,
                          successes):
    """``GarbiTargetReachingEnv(reset_stream="garbi-eval")`` episodes of a deterministic
    MLP policy, in one call: the env's loop (two draws per reset, one per step) with the
    same lane functions. ``tests/gym/test_gym.py`` checks it against the env episode for
    episode; it exists because the Python loop costs ~10 s per 1,000-episode evaluation."""
    np.random.seed(seed)  # noqa: NPY002 (numba: legacy generator only)
    k = const[C_HEADER:C_HEADER + K_N_CONST]
    mem = np.zeros(M_WINDOW + 2 * int(const[1]))
    max_steps = k[K_MAX_STEPS]
    for e in range(returns.shape[0]):
        u_b = np.random.random()  # noqa: NPY002
        u_d = np.random.random()  # noqa: NPY002
        tx, ty = fastmodel.reset_target(u_b, u_d, k)
        reset_lane(mem, tx, ty, const)
        total = 0.0
        successes[e] = False
        while True:
            np.random.random()  # noqa: NPY002 (garbi-eval's action draw, unused)
            action = _dense_argmax(mem[M_OBS:M_OBS + 4], w1, b1, w2, b2, w3, b3, relu)
            event = step_lane(mem, action, const)
            total += fastmodel.reward_of(event, k)
            if event == fastmodel.EVENT_SUCCESS:
                successes[e] = True
                break
            if mem[M_STEPS] >= max_steps:
                break
        returns[e] = total
        steps_out[e] = int(mem[M_STEPS])
