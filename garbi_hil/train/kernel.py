"""Compiled OLPOMDP training runs: a second implementation of ``garbi_hil.core.training``.

``train_runs`` advances up to ``lanes`` independent seeded runs in lock-step, one
agent-step of every lane at a time: the vehicle sub-steps, the camera geometry, the
Savitzky-Golay window, the 4-3-n policy, its gradient and the OLPOMDP update. Every lane
quantity is a row of ``lanes`` values in one flat vector (structure of arrays), and each
phase of a step is one loop over the lanes with its small inner loops (inputs, hidden
units, actions, window samples, parameters) unrolled, so LLVM vectorises it across runs.

The arithmetic of a lane is that of the single-run kernel it replaced, operation by
operation and in the same order: SIMD across runs reorders nothing within a run, there is
no fastmath, and ``tests/train/test_trainer.py`` checks the results bit for bit (golden hashes,
lanes against single runs, single runs against the pure core). Every transcendental
(exp, tanh, log, atan2, asin, cos, sin, tan) is ``garbi_hil.core.portable_math``'s, the
very functions the pure core calls, built from IEEE basic operations only: no C library,
whose last bits depend on the CPU (issue 16), so a run gives the same bits on every
x86-64 CPU (``tests/core/test_cross_cpu.py``). The vehicle physics is the core's own
``vehicle.allocate_thrust`` and ``vehicle.substep``, compiled (``garbi_hil.train.physics``).
How the values are computed fast:

- the tanh, exp, atan2 and asin of all lanes each run in a loop of their own;
- exp(0) = 1 is not computed: the largest logit's exponential is 1 by definition;
- atan2 and asin run only for lanes where the target can be in view;
- the Taylor series' divisions by 720 and 5040 are exact FMA sequences
  (``intrinsics.div_exact``, with its proof), not divisions;
- the sub-steps take the series for every turn (``substep(..., small_turn=True)``); the
  turn of every sub-step is checked against the series' limit once per period, and a
  period with a larger turn is redone with ``substep`` as the core runs it, exactly.

Each lane has its own Mersenne Twister (``garbi_hil.train.rng``), a re-implementation of
NumPy's legacy ``RandomState`` stream, so a lane consumes exactly the uniforms a single
seeded run would, in the same order as the reference (init weights, then per episode two
reset draws, per step one action draw and, with feature noise, two more).

A lane whose run has done its episodes takes the next run of the batch, so a call can hold
many more runs than lanes; when fewer runs are left than lanes, the busy lanes move to the
front and the loops stop at them.

Constants arrive packed in one float64 vector built by ``pack_constants`` from the core's
dataclasses, so there is one source of truth for every number.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from garbi_hil.core import portable_math as pm
from garbi_hil.core import vehicle
from garbi_hil.core.camera import apparent_size_rad
from garbi_hil.core.olpomdp import OlpomdpConfig
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.core.savgol import uniform_weights
from garbi_hil.core.vehicle import SMALL_TURN_RAD, substeps_per
from garbi_hil.train import physics, portable  # noqa: F401 (core functions, compiled)
from garbi_hil.train.intrinsics import (  # noqa: F401 (div_exact, INV_*: re-exported)
    INV_720,
    INV_5040,
    div_exact,
    prefer_wide_vectors,
)
from garbi_hil.train.rng import MT_N, gaussian_pair, mt_seed, mt_temper, mt_twist, mt_uniform

# Indices into the packed constant vector.
(K_MASS, K_KL, K_KQ, K_INERTIA, K_NL, K_NQ, K_FMAX, K_ARM, K_LAG, K_DEADBAND, K_DT, K_NSUB,
 K_HALF_FOV, K_CAM_OFFSET, K_RADIUS, K_SIZE_MAX, K_SIZE_MIN, K_PERIOD, K_MAX_STEPS,
 K_SUCC_FY, K_SUCC_FX_MIN, K_SUCC_FX_MAX, K_EDGE_FY, K_R_SUCCESS, K_R_STEP, K_R_EDGE,
 K_R_LOST, K_RESET_BEARING, K_RESET_DMIN, K_RESET_DMAX, K_NOISE, K_ALPHA, K_BETA,
 K_RESET_TRACE, K_BASELINE_RATE, K_INIT_SCALE, K_GREEDY, K_LOST_FAR, K_ENTROPY,
 K_N_CONST) = range(40)

N_INPUTS, N_HIDDEN = 4, 3


def pack_constants(params: GarbiParams, learner: OlpomdpConfig | None,
                   policy: PolicyConfig, greedy: bool = False) -> np.ndarray:
    """Constants for ``train_run``. ``learner=None`` freezes the weights (evaluation)."""
    if (policy.shape.n_inputs, policy.shape.n_hidden) != (N_INPUTS, N_HIDDEN):
        raise ValueError("the compiled kernel implements the paper's 4-3-n network only")
    v, c, t = params.vehicle, params.camera, params.task
    n_sub = substeps_per(t.control_period_s, v)
    k = np.zeros(K_N_CONST)
    k[K_MASS], k[K_KL], k[K_KQ] = v.surge_mass_kg, v.surge_linear_drag, v.surge_quadratic_drag
    k[K_INERTIA], k[K_NL], k[K_NQ] = v.yaw_inertia, v.yaw_linear_drag, v.yaw_quadratic_drag
    k[K_FMAX], k[K_ARM], k[K_DEADBAND] = (v.thruster_max_force_n, v.thruster_lever_arm_m,
                                          v.thruster_dead_band)
    k[K_DT] = t.control_period_s / n_sub
    k[K_NSUB] = n_sub
    k[K_LAG] = 1.0 - pm.exp(-k[K_DT] / v.thruster_time_constant_s)
    k[K_HALF_FOV], k[K_CAM_OFFSET] = c.half_hfov_rad, c.forward_offset_m
    k[K_RADIUS] = t.target_diameter_m / 2.0
    k[K_SIZE_MAX] = apparent_size_rad(t.size_max_distance_m, t)
    k[K_SIZE_MIN] = apparent_size_rad(t.size_min_distance_m, t)
    k[K_PERIOD], k[K_MAX_STEPS] = t.control_period_s, t.max_steps
    k[K_SUCC_FY], k[K_SUCC_FX_MIN], k[K_SUCC_FX_MAX] = (t.success_fy_abs_max, t.success_fx_min,
                                                        t.success_fx_max)
    k[K_EDGE_FY] = t.edge_fy_abs_min
    k[K_R_SUCCESS], k[K_R_STEP], k[K_R_EDGE], k[K_R_LOST] = (t.reward_success, t.reward_step,
                                                            t.reward_edge, t.reward_lost)
    k[K_RESET_BEARING] = t.reset_bearing_fraction
    k[K_RESET_DMIN], k[K_RESET_DMAX] = t.reset_distance_min_m, t.reset_distance_max_m
    k[K_NOISE] = t.feature_noise_std
    k[K_LOST_FAR] = 1.0 if t.lost_fx_far else 0.0
    if learner is not None:
        k[K_ALPHA], k[K_BETA] = learner.alpha, learner.beta
        k[K_RESET_TRACE] = 1.0 if learner.reset_trace_each_episode else 0.0
        k[K_BASELINE_RATE] = learner.baseline_rate
        k[K_ENTROPY] = learner.entropy_weight
    k[K_INIT_SCALE] = policy.init_scale
    k[K_GREEDY] = 1.0 if greedy else 0.0
    return k


def action_arrays(params: GarbiParams) -> tuple[np.ndarray, np.ndarray]:
    return (np.array(params.actions.surge, dtype=np.float64),
            np.array(params.actions.yaw, dtype=np.float64))


def sg_weights(params: GarbiParams) -> np.ndarray:
    t = params.task
    return uniform_weights(t.sg_window, t.sg_polyorder, t.control_period_s)


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def substep_constants(k):
    """``vehicle.substep``'s constants (``vehicle.substep_constants``) from a packed vector."""
    dt = k[K_DT]
    return (dt, k[K_LAG], dt / k[K_MASS], dt / k[K_INERTIA], k[K_KL], k[K_KQ], k[K_NL],
            k[K_NQ], k[K_ARM])


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _view(x, y, c_psi, s_psi, tx, ty, k):
    """(fx, fy, visible) of the target seen from pose (x, y, heading as cos/sin)."""
    cx = x + k[K_CAM_OFFSET] * c_psi
    cy = y + k[K_CAM_OFFSET] * s_psi
    dx, dy = tx - cx, ty - cy
    fwd = dx * c_psi + dy * s_psi
    stb = -dx * s_psi + dy * c_psi
    dist = math.sqrt(fwd * fwd + stb * stb)
    bearing = pm.atan2(stb, fwd)
    visible = fwd > 0.0 and abs(bearing) <= k[K_HALF_FOV]
    ratio = k[K_RADIUS] / max(dist, 1e-9)
    size = 2.0 * pm.asin(min(1.0, ratio))
    fx = (k[K_SIZE_MAX] - size) / (k[K_SIZE_MAX] - k[K_SIZE_MIN])
    fx = min(1.0, max(0.0, fx))
    return fx, bearing / k[K_HALF_FOV], visible


# --- the lane state: rows of ``lanes`` values in one flat float64 vector ---------------------
# Value ``lane`` of row ``row`` is ``S[row * L + lane]``. Keeping every lane quantity in one
# vector at constant offsets lets LLVM prove that the rows do not overlap, so the loops
# over lanes vectorise without run-time alias checks. Indices are cast to unsigned
# (``_u``): NumPy-style wrap-around of negative indices applies to signed indices only, and
# its select would hide the affine address pattern from the loop vectoriser. Each lane
# loop does a whole phase with its inner loops (inputs, hidden units, actions, window
# samples, parameters) of fixed length, unrolled inside it; library calls (tanh's expm1,
# exp, atan2, asin, log) have loops of their own.
_u = np.uint64

(R_X, R_Y, R_U, R_R, R_FP, R_FS, R_CP, R_SP,
 R_X0, R_Y0, R_U0, R_R0, R_FP0, R_FS0, R_CP0, R_SP0,
 R_TX, R_TY, R_FX, R_FY, R_DFX, R_DFY, R_PORT, R_STBD, R_MAX_R, R_BIG, R_FWD, R_STB, R_NEED,
 R_VIS,
 R_DRAW, R_ACT, R_STEPS, R_SUCC, R_DONE, R_REW, R_TOTAL, R_BASE, R_ALPHA, R_BETA, R_RATE,
 R_ENT_STEP, R_RESET_TRACE, R_STEP_SIZE, R_TOP, R_TOP_AT, R_ENT, R_OBS) = range(48)
R_PRE = R_OBS + N_INPUTS          # hidden pre-activations
R_HID = R_PRE + N_HIDDEN          # tanh(pre)
R_DH = R_HID + N_HIDDEN           # back-propagated deltas of the hidden units
R_DH_E = R_DH + N_HIDDEN          # the same for the entropy gradient
R_FIXED = R_DH_E + N_HIDDEN
# Integer per-lane state: the batch slot of the lane's run (-1: idle) and its episode.
I_SLOT, I_EPISODE, I_N = 0, 1, 2


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _layout(lanes, n_out, window):
    """Offsets (in values) of the variable-size row blocks, and the total length."""
    n_par = N_HIDDEN * N_INPUTS + N_HIDDEN + n_out * N_HIDDEN + n_out
    o_probs = R_FIXED * lanes
    o_delta = o_probs + n_out * lanes
    o_logp = o_delta + n_out * lanes
    o_expd = o_logp + n_out * lanes
    o_bfx = o_expd + n_out * lanes
    o_bfy = o_bfx + window * lanes
    o_theta = o_bfy + window * lanes
    o_z = o_theta + n_par * lanes
    total = o_z + n_par * lanes
    return n_par, o_probs, o_delta, o_logp, o_expd, o_bfx, o_bfy, o_theta, o_z, total


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _start_episode(S, mt, pos, lane, lanes, window, n_par, o_bfx, o_bfy, o_z, k, sgw):
    """Reset: robot at the origin at rest, target inside the field of view."""
    L = lanes
    u_b = mt_uniform(mt, pos, lane)
    u_d = mt_uniform(mt, pos, lane)
    bearing0 = (2.0 * u_b - 1.0) * k[K_RESET_BEARING] * k[K_HALF_FOV]
    dist0 = k[K_RESET_DMIN] + u_d * (k[K_RESET_DMAX] - k[K_RESET_DMIN])
    tx = k[K_CAM_OFFSET] + dist0 * pm.cos(bearing0)
    ty = dist0 * pm.sin(bearing0)
    for row in (R_X, R_Y, R_U, R_R, R_FP, R_FS, R_SP, R_TOTAL, R_STEPS, R_SUCC, R_DONE):
        S[_u(row * L + lane)] = 0.0
    S[_u(R_CP * L + lane)] = 1.0
    S[_u(R_TX * L + lane)] = tx
    S[_u(R_TY * L + lane)] = ty
    fx, fy, visible = _view(0.0, 0.0, 1.0, 0.0, tx, ty, k)
    if visible and k[K_NOISE] > 0.0:
        n1, n2 = gaussian_pair(mt, pos, lane)
        fx += k[K_NOISE] * n1
        fy += k[K_NOISE] * n2
    dfx = 0.0
    dfy = 0.0
    for j in range(window):
        S[_u(o_bfx + j * L + lane)] = fx
        S[_u(o_bfy + j * L + lane)] = fy
        dfx += sgw[j] * fx
        dfy += sgw[j] * fy
    S[_u(R_FX * L + lane)] = fx
    S[_u(R_FY * L + lane)] = fy
    S[_u(R_DFX * L + lane)] = dfx
    S[_u(R_DFY * L + lane)] = dfy
    if S[_u(R_RESET_TRACE * L + lane)] != 0.0:
        for i in range(n_par):
            S[_u(o_z + i * L + lane)] = 0.0


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _start_run(S, mt, pos, lane, lanes, n_par, o_theta, o_z, seed, kr, theta0, keep_theta):
    """A lane takes a new run: seed its generator, then the initial weights (or the given
    ones), a zero trace and baseline, and the run's learner constants."""
    L = lanes
    mt_seed(mt, pos, lane, seed)
    for i in range(n_par):
        if keep_theta:
            theta = theta0[i]
        else:
            theta = (2.0 * mt_uniform(mt, pos, lane) - 1.0) * kr[K_INIT_SCALE]
        S[_u(o_theta + i * L + lane)] = theta
        S[_u(o_z + i * L + lane)] = 0.0
    S[_u(R_BASE * L + lane)] = 0.0
    S[_u(R_ALPHA * L + lane)] = kr[K_ALPHA]
    S[_u(R_BETA * L + lane)] = kr[K_BETA]
    S[_u(R_RATE * L + lane)] = kr[K_BASELINE_RATE]
    S[_u(R_ENT_STEP * L + lane)] = kr[K_ALPHA] * kr[K_ENTROPY]
    S[_u(R_RESET_TRACE * L + lane)] = kr[K_RESET_TRACE]


_PHYS_ROWS = (R_X, R_Y, R_CP, R_SP, R_U, R_R, R_FP, R_FS)
"""The rows of ``vehicle.substep``'s state tuple, in its order."""


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _physics_period(S, L, n_lanes, n_sub, phys):
    """One control period of every lane: ``n_sub`` of the core's ``vehicle.substep`` with
    the thrust targets of rows R_PORT, R_STBD, taking the Taylor series for every turn
    (``small_turn=True``, no branch, so the loop over lanes vectorises). Five sub-steps
    per pass over the lanes keep the state in registers between them. R_MAX_R collects max
    |r| over the sub-steps' starts; with the final r it bounds every |turn| = dt |r|
    (exactly: dt > 0 and rounding is monotonic), and a lane where one may have reached
    SMALL_TURN_RAD is redone from its saved start by ``_exact_period``."""
    for chunk in range(n_sub // 5 + n_sub % 5):
        five = chunk < n_sub // 5
        for lane in range(n_lanes):
            st = (S[_u(R_X * L + lane)], S[_u(R_Y * L + lane)], S[_u(R_CP * L + lane)],
                  S[_u(R_SP * L + lane)], S[_u(R_U * L + lane)], S[_u(R_R * L + lane)],
                  S[_u(R_FP * L + lane)], S[_u(R_FS * L + lane)])
            port = S[_u(R_PORT * L + lane)]
            stbd = S[_u(R_STBD * L + lane)]
            max_r = S[_u(R_MAX_R * L + lane)] if chunk > 0 else 0.0
            if chunk == 0:  # keep the start of the period, for an exact redo
                for row in range(8):
                    S[_u((_PHYS_ROWS[row] + R_X0 - R_X) * L + lane)] = st[row]
            if five:
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
            else:
                max_r = max(max_r, abs(st[5]))
                st = vehicle.substep(st, port, stbd, phys, True)
            for row in range(8):
                S[_u(_PHYS_ROWS[row] * L + lane)] = st[row]
            S[_u(R_MAX_R * L + lane)] = max_r
    n_big = 0
    dt = phys[0]
    for lane in range(n_lanes):
        r = S[_u(R_R * L + lane)]
        max_r = max(S[_u(R_MAX_R * L + lane)], abs(r))
        big = not dt * max_r < SMALL_TURN_RAD or r != r  # r != r: NaN, never missed
        S[_u(R_BIG * L + lane)] = 1.0 if big else 0.0
        n_big += 1 if big else 0
    if n_big > 0:  # a lane may have turned too fast for the series: redo it exactly
        for lane in range(n_lanes):
            if S[_u(R_BIG * L + lane)] != 0.0:
                _exact_period(S, lane, L, n_sub, phys)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _exact_period(S, lane, lanes, n_sub, phys):
    """One control period of one lane from its saved start state: the core's
    ``vehicle.substep`` as the pure core runs it, with cos and sin wherever the turn is too
    large for the series. Scalar, for the rare lane that turned that fast."""
    L = lanes
    st = (S[_u(R_X0 * L + lane)], S[_u(R_Y0 * L + lane)], S[_u(R_CP0 * L + lane)],
          S[_u(R_SP0 * L + lane)], S[_u(R_U0 * L + lane)], S[_u(R_R0 * L + lane)],
          S[_u(R_FP0 * L + lane)], S[_u(R_FS0 * L + lane)])
    port = S[_u(R_PORT * L + lane)]
    stbd = S[_u(R_STBD * L + lane)]
    for _ in range(n_sub):
        st = vehicle.substep(st, port, stbd, phys, False)
    for row in range(8):
        S[_u(_PHYS_ROWS[row] * L + lane)] = st[row]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _move_lane(S, state, mt, pos, lanes, src, dst):
    """Copy everything of lane ``src`` (state rows, run and episode, generator) to ``dst``."""
    L = lanes
    for row in range(S.shape[0] // L):
        S[_u(row * L + dst)] = S[_u(row * L + src)]
    for row in range(I_N):
        state[row * L + dst] = state[row * L + src]
    for i in range(MT_N):
        mt[dst * MT_N + i] = mt[src * MT_N + i]
    pos[dst] = pos[src]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def train_runs(lane_tag, run_ids, seeds, n_episodes, ks, act_surge, act_yaw, sg_tuple,
               obs_scale, out_returns, out_steps, out_success, thetas, keep_theta, progress):
    """The seeded OLPOMDP runs ``run_ids`` (rows of the per-run arrays), ``lanes`` at a time.

    Run g uses ``seeds[g]`` and the constants ``ks[g]``; rows of ``ks`` may differ only in
    the learner's constants (alpha, beta, baseline rate, entropy weight, trace reset) and
    the initial weight scale, and all or none must have alpha = 0 (frozen weights) and
    entropy weight > 0 (``check_batch`` enforces this). Writes per-episode returns, steps
    and success flags into row g of the ``out_*`` arrays and the final parameters into
    ``thetas[g]``; with ``keep_theta`` the run starts from ``thetas[g]`` instead of
    drawing initial weights. ``progress[0]`` counts finished episodes and ``progress[1]``
    finished runs, for a caller watching from another thread.

    The sizes are compile-time constants: they come as the lengths of tuples, which are
    part of the argument types, so each combination compiles (and caches) its own
    specialisation. ``lane_tag`` is ``(lanes,) * lanes``: its length is the row stride L,
    known to the compiler, and its value the initial bound of the lane loops, a run-time
    value (a loop with a fixed trip count of L is fully unrolled by LLVM before its loop
    vectoriser runs, and numba keeps the SLP vectoriser off, so it would stay scalar); the
    bound shrinks as lanes run out of work. The action table
    ``act_surge``, ``act_yaw`` and the Savitzky-Golay weights ``sg_tuple`` are tuples of
    floats."""
    prefer_wide_vectors()
    L = len(lane_tag)
    n_lanes = lane_tag[0]
    if n_lanes != L:
        raise ValueError("lane_tag must be (lanes,) * lanes")
    n_out = len(act_surge)
    window = len(sg_tuple)
    n_runs = run_ids.shape[0]
    if n_runs == 0:
        return
    sgw = np.zeros(window)
    for j in range(window):
        sgw[j] = sg_tuple[j]
    k = ks[run_ids[0]]
    (n_par, o_probs, o_delta, o_logp, o_expd, o_bfx, o_bfy, o_theta, o_z,
     n_state) = _layout(L, n_out, window)
    S = np.zeros(n_state)
    state = np.zeros(I_N * L, np.int64)
    mt = np.zeros(L * MT_N, np.uint32)
    pos = np.zeros(L, np.int64)
    o_b1 = N_HIDDEN * N_INPUTS
    o_w2 = o_b1 + N_HIDDEN
    o_b2 = o_w2 + n_out * N_HIDDEN

    greedy = k[K_GREEDY] != 0.0
    learn = k[K_ALPHA] != 0.0
    entropy = k[K_ENTROPY] > 0.0
    n_sub = int(k[K_NSUB])
    phys = substep_constants(k)
    max_steps = k[K_MAX_STEPS]
    noise = k[K_NOISE]
    lost_far = k[K_LOST_FAR] != 0.0
    cam, half_fov, radius = k[K_CAM_OFFSET], k[K_HALF_FOV], k[K_RADIUS]
    size_max, size_min = k[K_SIZE_MAX], k[K_SIZE_MIN]
    succ_fy, succ_fx_min, succ_fx_max = k[K_SUCC_FY], k[K_SUCC_FX_MIN], k[K_SUCC_FX_MAX]
    edge_fy = k[K_EDGE_FY]
    r_success, r_step, r_edge, r_lost = k[K_R_SUCCESS], k[K_R_STEP], k[K_R_EDGE], k[K_R_LOST]
    sc0, sc1, sc2, sc3 = obs_scale[0], obs_scale[1], obs_scale[2], obs_scale[3]
    # atan2 only where the target can be in view: a bearing beyond the half FOV shows as
    # |stb| > fwd tan(half FOV); the 1e-6 relative margin is ~4e-7 rad, far more than
    # atan2's last-bit error, so a lane skipped here is certainly not visible.
    tan_gate = pm.tan(half_fov) * (1.0 + 1e-6) if half_fov < 1.5 else math.inf
    dead_band, fmax = k[K_DEADBAND], k[K_FMAX]

    # Every lane starts "done" with no run: the bookkeeping pass below loads the runs.
    next_slot = 0
    n_done = L
    for lane in range(n_lanes):
        S[_u(R_DONE * L + lane)] = 1.0
        state[I_SLOT * L + lane] = -2
    while True:
        # --- bookkeeping: finished episodes, finished runs, new runs, resets (scalar) ---
        if n_done > 0:  # only when some lane finished an episode
            active = 0
            for lane in range(n_lanes):
                if S[_u(R_DONE * L + lane)] != 0.0:
                    slot = state[I_SLOT * L + lane]
                    if slot >= 0:
                        g = run_ids[slot]
                        ep = state[I_EPISODE * L + lane]
                        out_returns[g, ep] = S[_u(R_TOTAL * L + lane)]
                        out_steps[g, ep] = int(S[_u(R_STEPS * L + lane)])
                        out_success[g, ep] = S[_u(R_SUCC * L + lane)] != 0.0
                        progress[0] += 1
                        state[I_EPISODE * L + lane] = ep + 1
                        if ep + 1 == n_episodes:
                            slot = -2
                    while slot == -2:
                        old = state[I_SLOT * L + lane]
                        if old >= 0:  # the run in this lane is complete
                            g = run_ids[old]
                            for i in range(n_par):
                                thetas[g, i] = S[_u(o_theta + i * L + lane)]
                            progress[1] += 1
                            state[I_SLOT * L + lane] = -1
                        if next_slot < n_runs:
                            slot = next_slot
                            next_slot += 1
                            g = run_ids[slot]
                            _start_run(S, mt, pos, lane, L, n_par, o_theta, o_z, seeds[g], ks[g],
                                       thetas[g], keep_theta)
                            state[I_SLOT * L + lane] = slot
                            state[I_EPISODE * L + lane] = 0
                            if n_episodes == 0:
                                slot = -2
                        else:
                            slot = -1
                            state[I_SLOT * L + lane] = -1
                    _start_episode(S, mt, pos, lane, L, window, n_par, o_bfx, o_bfy, o_z, k, sgw)
                if state[I_SLOT * L + lane] >= 0:
                    active += 1
            if active == 0:
                break
            if active < n_lanes:  # lanes without work left: move the busy ones to the front
                busy = 0
                for lane in range(n_lanes):
                    if state[I_SLOT * L + lane] >= 0:
                        if lane != busy:
                            _move_lane(S, state, mt, pos, L, lane, busy)
                        busy += 1
                n_lanes = busy

        # --- (a) observe y_t; (b) the hidden layer's pre-activations ---
        for lane in range(n_lanes):
            S[_u(R_OBS * L + lane)] = S[_u(R_FX * L + lane)] * sc0
            S[_u((R_OBS + 1) * L + lane)] = S[_u(R_FY * L + lane)] * sc1
            S[_u((R_OBS + 2) * L + lane)] = S[_u(R_DFX * L + lane)] * sc2
            S[_u((R_OBS + 3) * L + lane)] = S[_u(R_DFY * L + lane)] * sc3
            for h in range(N_HIDDEN):
                acc = S[_u(o_theta + (o_b1 + h) * L + lane)]
                for i in range(N_INPUTS):
                    acc += (S[_u(o_theta + (h * N_INPUTS + i) * L + lane)]
                            * S[_u((R_OBS + i) * L + lane)])
                S[_u((R_PRE + h) * L + lane)] = acc
        # tanh (portable_math's, from its expm1) in a loop of its own
        for h in range(N_HIDDEN):
            for lane in range(n_lanes):
                j = h * L + lane
                S[_u(R_HID * L + j)] = pm.tanh(S[_u(R_PRE * L + j)])
        # --- output layer: logits, the (first) largest one, and the others' distances ---
        n_untopped = 0
        for lane in range(n_lanes):
            top = -1e300
            top_at = -1.0
            for a in range(n_out):
                acc = S[_u(o_theta + (o_b2 + a) * L + lane)]
                for h in range(N_HIDDEN):
                    acc += (S[_u(o_theta + (o_w2 + a * N_HIDDEN + h) * L + lane)]
                            * S[_u((R_HID + h) * L + lane)])
                S[_u(o_probs + a * L + lane)] = acc
                if acc > top:
                    top = acc
                    top_at = a
            S[_u(R_TOP * L + lane)] = top
            S[_u(R_TOP_AT * L + lane)] = top_at
            n_untopped += 1 if top_at < 0.0 else 0
            for m in range(n_out - 1):  # logit - top of the other actions, in order
                a = m + (1 if m >= top_at else 0)
                d = S[_u(o_probs + 0 * L + lane)] - top
                for b in range(1, n_out):
                    d = S[_u(o_probs + b * L + lane)] - top if a == b else d
                S[_u(o_expd + m * L + lane)] = d
        # exp(logit - top): exactly 1 at the top (exp(0) = 1), the library's exp for the
        # others, in one flat loop of calls.
        for m in range(n_out - 1):
            for lane in range(n_lanes):
                j = m * L + lane
                S[_u(o_expd + j)] = pm.exp(S[_u(o_expd + j)])
        if n_untopped > 0:  # no logit above -1e300 (NaNs or -inf only): exp of every one
            for lane in range(n_lanes):
                if S[_u(R_TOP_AT * L + lane)] < 0.0:
                    top = S[_u(R_TOP * L + lane)]
                    for a in range(n_out):
                        S[_u(o_probs + a * L + lane)] = pm.exp(S[_u(o_probs + a * L + lane)]
                                                              - top)
        # The exponentials in action order, their sum, and the probabilities.
        for lane in range(n_lanes):
            top_at = S[_u(R_TOP_AT * L + lane)]
            norm = 0.0
            for a in range(n_out):
                # Loads without conditions (rows fixed by a), then selects: vectorises.
                e_all = S[_u(o_probs + a * L + lane)]
                e_below = S[_u(o_expd + min(a, n_out - 2) * L + lane)]
                e_above = S[_u(o_expd + max(a - 1, 0) * L + lane)]
                e = e_below if a < top_at else e_above
                e = 1.0 if a == top_at else e
                e = e_all if top_at < 0.0 else e
                S[_u(o_probs + a * L + lane)] = e
                norm += e
            for a in range(n_out):
                S[_u(o_probs + a * L + lane)] /= norm
        # One uniform per lane (mt_uniform, written out so that the loop vectorises).
        n_twist = 0
        for lane in range(n_lanes):
            n_twist += 1 if pos[_u(lane)] >= MT_N else 0
        if n_twist > 0:
            for lane in range(n_lanes):
                if pos[lane] >= MT_N:
                    mt_twist(mt, lane * MT_N)
                    pos[lane] = 0
        for lane in range(n_lanes):
            at_word = pos[_u(lane)]
            word = lane * MT_N + at_word
            hi = mt_temper(mt[_u(word)]) >> 5
            lo = mt_temper(mt[_u(word + 1)]) >> 6
            pos[_u(lane)] = at_word + 2
            S[_u(R_DRAW * L + lane)] = (hi * 67108864.0 + lo) / 9007199254740992.0
        # Sample u_t and set the thrust targets.
        if greedy:
            for lane in range(n_lanes):
                action = n_out - 1
                best = S[_u(o_probs + (n_out - 1) * L + lane)]
                for a in range(n_out):
                    p = S[_u(o_probs + a * L + lane)]
                    if p > best or (p == best and a < action):
                        action = a
                        best = p
                S[_u(R_ACT * L + lane)] = action
        else:
            for lane in range(n_lanes):
                draw = S[_u(R_DRAW * L + lane)]
                cumulative = 0.0
                action = n_out - 1.0
                found = 0.0
                for a in range(n_out):
                    cumulative += S[_u(o_probs + a * L + lane)]
                    hit = found == 0.0 and draw < cumulative
                    action = a if hit else action
                    found = 1.0 if hit else found
                S[_u(R_ACT * L + lane)] = action
        for lane in range(n_lanes):
            action = S[_u(R_ACT * L + lane)]
            port = 0.0
            stbd = 0.0
            for a in range(n_out):  # tuple items: constants in registers, not memory
                if action == a:
                    port, stbd = vehicle.allocate_thrust(act_surge[a], act_yaw[a], dead_band)
            S[_u(R_PORT * L + lane)] = port * fmax
            S[_u(R_STBD * L + lane)] = stbd * fmax
        # --- the move: one control period of the core's physics ---
        _physics_period(S, L, n_lanes, n_sub, phys)
        # --- (c) observe r(i_{t+1}): what the camera sees after the move ---
        n_need = 0
        for lane in range(n_lanes):
            c_psi = S[_u(R_CP * L + lane)]
            s_psi = S[_u(R_SP * L + lane)]
            cx = S[_u(R_X * L + lane)] + cam * c_psi
            cy = S[_u(R_Y * L + lane)] + cam * s_psi
            dx = S[_u(R_TX * L + lane)] - cx
            dy = S[_u(R_TY * L + lane)] - cy
            fwd = dx * c_psi + dy * s_psi
            stb = -dx * s_psi + dy * c_psi
            S[_u(R_FWD * L + lane)] = fwd
            S[_u(R_STB * L + lane)] = stb
            need = fwd > 0.0 and abs(stb) <= fwd * tan_gate
            S[_u(R_NEED * L + lane)] = 1.0 if need else 0.0
            S[_u(R_VIS * L + lane)] = 0.0
            n_need += 1 if need else 0
        if n_need > 0:
            for lane in range(n_lanes):
                if S[_u(R_NEED * L + lane)] != 0.0:
                    fwd = S[_u(R_FWD * L + lane)]
                    stb = S[_u(R_STB * L + lane)]
                    bearing = pm.atan2(stb, fwd)
                    if abs(bearing) <= half_fov:
                        dist = math.sqrt(fwd * fwd + stb * stb)
                        ratio = radius / max(dist, 1e-9)
                        size = 2.0 * pm.asin(min(1.0, ratio))
                        fx = (size_max - size) / (size_max - size_min)
                        fx = min(1.0, max(0.0, fx))
                        fy = bearing / half_fov
                        if noise > 0.0:
                            n1, n2 = gaussian_pair(mt, pos, lane)
                            fx += noise * n1
                            fy += noise * n2
                        S[_u(R_FX * L + lane)] = fx
                        S[_u(R_FY * L + lane)] = fy
                        S[_u(R_VIS * L + lane)] = 1.0
        # The window (oldest first) and its derivative, the reward, the end of the episode.
        n_done = 0
        for lane in range(n_lanes):
            visible = S[_u(R_VIS * L + lane)] != 0.0
            if lost_far and not visible:
                S[_u(R_FX * L + lane)] = 1.0
            fx = S[_u(R_FX * L + lane)]
            fy = S[_u(R_FY * L + lane)]
            dfx = 0.0
            dfy = 0.0
            for j in range(window - 1):
                bx = S[_u(o_bfx + (j + 1) * L + lane)]
                by = S[_u(o_bfy + (j + 1) * L + lane)]
                S[_u(o_bfx + j * L + lane)] = bx
                S[_u(o_bfy + j * L + lane)] = by
                dfx += sg_tuple[j] * bx
                dfy += sg_tuple[j] * by
            w = sg_tuple[window - 1]
            S[_u(o_bfx + (window - 1) * L + lane)] = fx
            S[_u(o_bfy + (window - 1) * L + lane)] = fy
            S[_u(R_DFX * L + lane)] = dfx + w * fx
            S[_u(R_DFY * L + lane)] = dfy + w * fy
            success = S[_u(R_SUCC * L + lane)] != 0.0
            if not visible:
                reward = r_lost
            elif abs(fy) < succ_fy and succ_fx_min < fx < succ_fx_max:
                reward = r_success
                success = True
            elif abs(fy) > edge_fy:
                reward = r_edge
            else:
                reward = r_step
            S[_u(R_SUCC * L + lane)] = 1.0 if success else 0.0
            S[_u(R_REW * L + lane)] = reward
            S[_u(R_TOTAL * L + lane)] += reward
            steps = S[_u(R_STEPS * L + lane)] + 1.0
            S[_u(R_STEPS * L + lane)] = steps
            done = success or steps >= max_steps
            S[_u(R_DONE * L + lane)] = 1.0 if done else 0.0
            n_done += 1 if done else 0
        if not learn:  # frozen policy: evaluation only
            continue
        # --- (d) z <- beta z + grad log mu_u(theta, y_t)   (paper eqs. 3-7) ---
        if entropy:
            for lane in range(n_lanes):
                _output_and_hidden_deltas(S, L, lane, n_out, o_probs, o_delta, o_theta)
            # Entropy term (beyond the paper): dH/do_j = -p_j (log p_j + H).
            for a in range(n_out):
                for lane in range(n_lanes):
                    j = a * L + lane
                    S[_u(o_logp + j)] = pm.log(max(S[_u(o_probs + j)], 1e-300))
            _learn_with_entropy(S, L, n_lanes, n_out, o_probs, o_delta, o_logp, o_theta, o_z)
        else:
            for lane in range(n_lanes):
                _output_and_hidden_deltas(S, L, lane, n_out, o_probs, o_delta, o_theta)
                # (e) theta <- theta + alpha (r - b) z, each gradient entry made where used.
                beta = S[_u(R_BETA * L + lane)]
                step = S[_u(R_STEP_SIZE * L + lane)]
                for h in range(N_HIDDEN):
                    dh = S[_u((R_DH + h) * L + lane)]
                    for i in range(N_INPUTS):
                        o = (h * N_INPUTS + i) * L + lane
                        z = beta * S[_u(o_z + o)] + dh * S[_u((R_OBS + i) * L + lane)]
                        S[_u(o_z + o)] = z
                        S[_u(o_theta + o)] += step * z
                    o = (o_b1 + h) * L + lane
                    z = beta * S[_u(o_z + o)] + dh
                    S[_u(o_z + o)] = z
                    S[_u(o_theta + o)] += step * z
                for a in range(n_out):
                    delta = S[_u(o_delta + a * L + lane)]
                    for h in range(N_HIDDEN):
                        o = (o_w2 + a * N_HIDDEN + h) * L + lane
                        z = beta * S[_u(o_z + o)] + delta * S[_u((R_HID + h) * L + lane)]
                        S[_u(o_z + o)] = z
                        S[_u(o_theta + o)] += step * z
                    o = (o_b2 + a) * L + lane
                    z = beta * S[_u(o_z + o)] + delta
                    S[_u(o_z + o)] = z
                    S[_u(o_theta + o)] += step * z
        for lane in range(n_lanes):
            S[_u(R_BASE * L + lane)] += S[_u(R_RATE * L + lane)] * (S[_u(R_REW * L + lane)]
                                                                    - S[_u(R_BASE * L + lane)])


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _output_and_hidden_deltas(S, L, lane, n_out, o_probs, o_delta, o_theta):
    """For one lane: the output deltas d log mu_u / d o_j = 1[j = u] - p_j, the hidden
    units' deltas from the weights before this step's update (linear outputs, tanh hidden
    units), and the step size alpha (r - b). Called inside the lane loops."""
    o_w2 = N_HIDDEN * N_INPUTS + N_HIDDEN
    action = S[_u(R_ACT * L + lane)]
    for a in range(n_out):
        delta = -S[_u(o_probs + a * L + lane)]
        if action == a:
            delta += 1.0
        S[_u(o_delta + a * L + lane)] = delta
    for h in range(N_HIDDEN):
        back = 0.0
        for a in range(n_out):
            back += (S[_u(o_theta + (o_w2 + a * N_HIDDEN + h) * L + lane)]
                     * S[_u(o_delta + a * L + lane)])
        hidden = S[_u((R_HID + h) * L + lane)]
        S[_u((R_DH + h) * L + lane)] = (1.0 - hidden * hidden) * back
    S[_u(R_STEP_SIZE * L + lane)] = (S[_u(R_ALPHA * L + lane)]
                                     * (S[_u(R_REW * L + lane)] - S[_u(R_BASE * L + lane)]))


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _learn_with_entropy(S, L, n_lanes, n_out, o_probs, o_delta, o_logp, o_theta, o_z):
    """(e) with the entropy gradient: theta <- theta + alpha (r - b) z + alpha kappa g_H,
    g_H from the output deltas -p_j (log p_j + H) back-propagated like those of log mu."""
    o_b1 = N_HIDDEN * N_INPUTS
    o_w2 = o_b1 + N_HIDDEN
    o_b2 = o_w2 + n_out * N_HIDDEN
    for lane in range(n_lanes):
        ent = 0.0
        for a in range(n_out):
            ent -= S[_u(o_probs + a * L + lane)] * S[_u(o_logp + a * L + lane)]
        for a in range(n_out):
            # delta_e overwrites log p, no longer needed
            S[_u(o_logp + a * L + lane)] = (-S[_u(o_probs + a * L + lane)]
                                            * (S[_u(o_logp + a * L + lane)] + ent))
        for h in range(N_HIDDEN):
            back = 0.0
            for a in range(n_out):
                back += (S[_u(o_theta + (o_w2 + a * N_HIDDEN + h) * L + lane)]
                         * S[_u(o_logp + a * L + lane)])
            hidden = S[_u((R_HID + h) * L + lane)]
            S[_u((R_DH_E + h) * L + lane)] = (1.0 - hidden * hidden) * back
        beta = S[_u(R_BETA * L + lane)]
        step = S[_u(R_STEP_SIZE * L + lane)]
        ent_step = S[_u(R_ENT_STEP * L + lane)]
        for h in range(N_HIDDEN):
            dh = S[_u((R_DH + h) * L + lane)]
            dh_e = S[_u((R_DH_E + h) * L + lane)]
            for i in range(N_INPUTS):
                o = (h * N_INPUTS + i) * L + lane
                obs = S[_u((R_OBS + i) * L + lane)]
                z = beta * S[_u(o_z + o)] + dh * obs
                S[_u(o_z + o)] = z
                S[_u(o_theta + o)] = S[_u(o_theta + o)] + step * z + ent_step * (dh_e * obs)
            o = (o_b1 + h) * L + lane
            z = beta * S[_u(o_z + o)] + dh
            S[_u(o_z + o)] = z
            S[_u(o_theta + o)] = S[_u(o_theta + o)] + step * z + ent_step * dh_e
        for a in range(n_out):
            delta = S[_u(o_delta + a * L + lane)]
            delta_e = S[_u(o_logp + a * L + lane)]
            for h in range(N_HIDDEN):
                o = (o_w2 + a * N_HIDDEN + h) * L + lane
                hidden = S[_u((R_HID + h) * L + lane)]
                z = beta * S[_u(o_z + o)] + delta * hidden
                S[_u(o_z + o)] = z
                S[_u(o_theta + o)] = (S[_u(o_theta + o)] + step * z
                                      + ent_step * (delta_e * hidden))
            o = (o_b2 + a) * L + lane
            z = beta * S[_u(o_z + o)] + delta
            S[_u(o_z + o)] = z
            S[_u(o_theta + o)] = S[_u(o_theta + o)] + step * z + ent_step * delta_e


# Learner constants a batch's runs may differ in; every other constant is shared.
PER_RUN = (K_ALPHA, K_BETA, K_BASELINE_RATE, K_ENTROPY, K_RESET_TRACE, K_INIT_SCALE)
LANES = 32
"""Lanes per kernel call: four 512-bit (or eight 256-bit) vectors of doubles. Measured
against 8, 16 and 64 with bench/kernel_speed.py --lanes; lanes left without runs drop out
of the loops, so small batches do not pay for them."""


def check_batch(ks: np.ndarray) -> None:
    """Raise ValueError if the rows of ``ks`` cannot share one ``train_runs`` call."""
    ks = np.asarray(ks, dtype=float)
    if ks.ndim != 2 or ks.shape[1] != K_N_CONST:
        raise ValueError("constants must be rows of pack_constants vectors")
    shared = np.ones(K_N_CONST, dtype=bool)
    shared[list(PER_RUN)] = False
    if not (ks[:, shared] == ks[0, shared]).all():
        raise ValueError("runs in one batch may differ only in the learner's constants")
    for col, name in ((K_ALPHA, "alpha = 0"), (K_ENTROPY, "entropy weight > 0")):
        flags = ks[:, col] > 0.0 if col == K_ENTROPY else ks[:, col] == 0.0
        if flags.any() != flags.all():
            raise ValueError(f"runs in one batch must all or none have {name}")


def lanes_for(n_runs: int) -> int:
    """Lane count for a call: always LANES (one compiled specialisation); lanes without a
    run drop out of the loops once the batch has fewer runs left than lanes."""
    return LANES


def run_batch(run_ids, seeds, n_episodes: int, ks, act_surge, act_yaw, sgw, obs_scale,
              out_returns, out_steps, out_success, thetas, keep_theta: bool = False,
              progress=None, lanes: int | None = None) -> None:
    """``train_runs`` with the compile-time sizes filled in and the batch checked."""
    run_ids = np.ascontiguousarray(run_ids, dtype=np.int64)
    ks = np.ascontiguousarray(ks, dtype=np.float64)
    check_batch(ks[run_ids] if run_ids.size else ks[:1])
    if progress is None:
        progress = np.zeros(2, np.int64)
    n_lanes = lanes or lanes_for(run_ids.size)
    lane_tag = (n_lanes,) * n_lanes
    train_runs(lane_tag, run_ids, np.ascontiguousarray(seeds, dtype=np.int64), n_episodes, ks,
               _float_tuple(act_surge), _float_tuple(act_yaw), _float_tuple(sgw),
               np.ascontiguousarray(obs_scale, dtype=np.float64), out_returns, out_steps,
               out_success, thetas, bool(keep_theta), progress)


def _float_tuple(values) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(values, dtype=np.float64).ravel())
