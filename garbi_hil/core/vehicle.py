"""GARBI's uncoupled 2-DOF dynamics: surge and yaw driven by two horizontal thrusters.

    (m + m_a) u' = tau_u - K_l u - K_q u|u|
    (I + I_a) r' = tau_r - N_l r - N_q r|r|

tau_u is the sum of the port and starboard thrust, tau_r their difference times the lever
arm. Each thruster follows its command through a first-order lag and saturates. Position
integrates the surge speed along the heading (no sway in the 2-DOF model). Angles follow the
NED convention: x north, y east, heading clockwise from north seen from above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from garbi_hil.core import portable_math as pm
from garbi_hil.core.params import VehicleParams


@dataclass(frozen=True)
class VehicleState:
    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0
    surge_mps: float = 0.0
    yaw_rate_rps: float = 0.0
    thrust_port_n: float = 0.0
    thrust_stbd_n: float = 0.0


def clip_unit(value: float) -> float:
    """``value`` clipped to [-1, 1] (a NaN stays NaN)."""
    return -1.0 if value < -1.0 else (1.0 if value > 1.0 else value)


def allocate_thrust(surge_cmd: float, yaw_cmd: float, dead_band: float) -> tuple[float, float]:
    """Port and starboard thrust as fractions of full thrust for a (surge, yaw) command in
    [-1, 1]: port = surge + yaw, starboard = surge - yaw, each clipped to [-1, 1], then
    zero below ``dead_band`` (a fraction; 0 for none). Positive yaw pushes the port side
    forward, turning the nose to starboard. Plain floats in and out, so that the compiled
    trainer runs this very function (``garbi_hil.train.physics``)."""
    port = clip_unit(surge_cmd + yaw_cmd)
    stbd = clip_unit(surge_cmd - yaw_cmd)
    if dead_band > 0.0:
        port = 0.0 if abs(port) < dead_band else port
        stbd = 0.0 if abs(stbd) < dead_band else stbd
    return port, stbd


def thruster_fractions(surge_cmd: float, yaw_cmd: float,
                       params: VehicleParams) -> tuple[float, float]:
    """``allocate_thrust`` with the vehicle's dead band."""
    return allocate_thrust(surge_cmd, yaw_cmd, params.thruster_dead_band)


def wrap_angle(angle_rad: float) -> float:
    """Wrap into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def substeps_per(duration_s: float, params: VehicleParams) -> int:
    return max(1, int(round(duration_s / params.substep_s)))


def substep_constants(params: VehicleParams, dt: float) -> tuple[float, ...]:
    """``substep``'s constants for sub-steps of ``dt`` seconds: (dt, thruster lag factor,
    dt / surge mass, dt / yaw inertia, K_l, K_q, N_l, N_q, lever arm)."""
    lag = 1.0 - pm.exp(-dt / params.thruster_time_constant_s)
    return (dt, lag, dt / params.surge_mass_kg, dt / params.yaw_inertia,
            params.surge_linear_drag, params.surge_quadratic_drag, params.yaw_linear_drag,
            params.yaw_quadratic_drag, params.thruster_lever_arm_m)


def substep(state: tuple[float, ...], port_n: float, stbd_n: float,
            constants: tuple[float, ...], small_turn: bool = False) -> tuple[float, ...]:
    """One integration sub-step on plain floats: ``state`` = (x, y, cos psi, sin psi, u, r,
    f_port, f_stbd) after ``constants[0]`` = dt seconds of thrust targets ``port_n``,
    ``stbd_n`` [N] (``constants`` as ``substep_constants`` makes them).

    The exact discretisation of the thruster lag, then semi-implicit Euler for the rigid
    body: velocities first, then the pose with the new velocities, which stays stable and
    cheap at the 10 ms sub-step. The heading advances by the turn dt r through ``rotate``.
    ``small_turn=True`` takes the Taylor series for every turn: the compiled trainer does
    so in its vectorised loop, checks afterwards that every |dt r| was below
    ``SMALL_TURN_RAD`` and otherwise redoes the period without it, so its results are this
    function's with ``small_turn=False``. This is the one copy of the equations: the core's
    ``step``, the trainer kernel, ``fastmodel`` and the Gymnasium env all run it."""
    x, y, cos_psi, sin_psi, u, r, fp, fs = state
    dt, lag, surge_gain, yaw_gain, kl, kq, nl, nq, arm = constants
    fp += (port_n - fp) * lag
    fs += (stbd_n - fs) * lag
    u += surge_gain * (fp + fs - kl * u - kq * u * abs(u))
    r += yaw_gain * ((fp - fs) * arm - nl * r - nq * r * abs(r))
    cos_psi, sin_psi = rotate(cos_psi, sin_psi, dt * r, small_turn)
    x += dt * u * cos_psi
    y += dt * u * sin_psi
    return x, y, cos_psi, sin_psi, u, r, fp, fs


def step(state: VehicleState, surge_cmd: float, yaw_cmd: float, duration_s: float,
         params: VehicleParams) -> VehicleState:
    """Advance the vehicle by ``duration_s`` holding the command, in fixed ``substep``s."""
    port_frac, stbd_frac = thruster_fractions(surge_cmd, yaw_cmd, params)
    port_target = port_frac * params.thruster_max_force_n
    stbd_target = stbd_frac * params.thruster_max_force_n
    n = substeps_per(duration_s, params)
    dt = duration_s / n
    constants = substep_constants(params, dt)
    psi = state.heading_rad
    st = (state.x_m, state.y_m, pm.cos(psi), pm.sin(psi), state.surge_mps,
          state.yaw_rate_rps, state.thrust_port_n, state.thrust_stbd_n)
    for _ in range(n):
        st = substep(st, port_target, stbd_target, constants)
        psi += dt * st[5]
    x, y, _, _, u, r, fp, fs = st
    return VehicleState(x, y, wrap_angle(psi), u, r, fp, fs)


SMALL_TURN_RAD = 0.05
"""Below this per-sub-step turn, cos and sin come from their Taylor series (error below
1e-13), which keeps the trig out of the trainer's inner loop."""


def _over_720(x: float) -> float:
    return x / 720.0


def _over_5040(x: float) -> float:
    return x / 5040.0


def small_turn_cos_sin(turn: float) -> tuple[float, float]:
    """cos and sin of a turn below ``SMALL_TURN_RAD`` from their Taylor series. (Compiled
    code divides by 720 and 5040 with an exact FMA sequence instead of a division,
    ``garbi_hil.train.intrinsics.div_exact``: the same bits, faster.)"""
    t2 = turn * turn
    c = 1.0 - t2 * (0.5 - t2 * (1.0 / 24.0 - _over_720(t2)))
    s = turn * (1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0 - _over_5040(t2))))
    return c, s


def rotate(cos_a: float, sin_a: float, turn: float,
           small_turn: bool = False) -> tuple[float, float]:
    """(cos, sin) of angle a + turn from those of a; with ``small_turn`` the caller vouches
    that |turn| < SMALL_TURN_RAD (see ``substep``)."""
    if small_turn or abs(turn) < SMALL_TURN_RAD:
        c, s = small_turn_cos_sin(turn)
    else:
        c, s = pm.cos(turn), pm.sin(turn)
    return cos_a * c - sin_a * s, sin_a * c + cos_a * s


def top_speed_mps(params: VehicleParams) -> float:
    """Steady surge speed at full forward thrust on both thrusters."""
    tau = 2.0 * params.thruster_max_force_n
    a, b = params.surge_quadratic_drag, params.surge_linear_drag
    return (-b + math.sqrt(b * b + 4.0 * a * tau)) / (2.0 * a)


def top_yaw_rate_rps(params: VehicleParams) -> float:
    """Steady yaw rate with the thrusters at full opposite thrust."""
    tau = 2.0 * params.thruster_max_force_n * params.thruster_lever_arm_m
    a, b = params.yaw_quadratic_drag, params.yaw_linear_drag
    if a <= 0.0:
        return tau / b if b > 0.0 else math.inf
    return (-b + math.sqrt(b * b + 4.0 * a * tau)) / (2.0 * a)


SPEED_MARGIN = 1.5
"""Speeds up to this multiple of the top speeds count as physical: a start or a state beyond
them cannot be reached with the thrusters and is refused."""
STABLE_STEP_FRACTION = 0.5
"""The sub-step must stay below this fraction of the fastest velocity time constant. The
semi-implicit update of ``u' = (tau - K_l u - K_q u|u|) / m`` decays monotonically while
``dt (K_l + 2 K_q |u|) / m < 1`` and blows up past 2; half of the first bound leaves room."""


def speed_limits(params: VehicleParams) -> tuple[float, float]:
    """(surge [m/s], yaw rate [rad/s]) that states and reset requests may not exceed."""
    surge = top_speed_mps(params) if params.surge_quadratic_drag > 0.0 else (
        2.0 * params.thruster_max_force_n / params.surge_linear_drag
        if params.surge_linear_drag > 0.0 else math.inf)
    return SPEED_MARGIN * surge, SPEED_MARGIN * top_yaw_rate_rps(params)


def integration_problems(params: VehicleParams) -> list[str]:
    """Why ``step`` would not integrate this model stably (empty when it does).

    The velocity time constants are evaluated at the speed limits, where drag is steepest:
    ``m / (K_l + 2 K_q u_max)`` for surge and ``I / (N_l + 2 N_q r_max)`` for yaw."""
    problems = []
    surge_max, yaw_max = speed_limits(params)
    for name, mass, linear, quadratic, speed in (
            ("surge", params.surge_mass_kg, params.surge_linear_drag,
             params.surge_quadratic_drag, surge_max),
            ("yaw", params.yaw_inertia, params.yaw_linear_drag, params.yaw_quadratic_drag,
             yaw_max)):
        if not (math.isfinite(speed) and mass > 0.0):
            problems.append(f"{name}: no drag to bound the speed")
            continue
        rate = (linear + 2.0 * quadratic * speed) / mass
        tau = 1.0 / rate if rate > 0.0 else math.inf
        if params.substep_s > STABLE_STEP_FRACTION * tau:
            problems.append(f"{name} time constant {tau * 1e3:.1f} ms at {speed:.3g} is below "
                            f"{1 / STABLE_STEP_FRACTION:g} x the {params.substep_s * 1e3:g} ms "
                            "sub-step")
    return problems


def is_physical(state: VehicleState, params: VehicleParams, max_position_m: float) -> bool:
    """Finite, within the speed limits and within ``max_position_m`` of the origin."""
    surge_max, yaw_max = speed_limits(params)
    values = (state.x_m, state.y_m, state.heading_rad, state.surge_mps, state.yaw_rate_rps,
              state.thrust_port_n, state.thrust_stbd_n)
    return (all(math.isfinite(v) for v in values) and abs(state.surge_mps) <= surge_max
            and abs(state.yaw_rate_rps) <= yaw_max and abs(state.x_m) <= max_position_m
            and abs(state.y_m) <= max_position_m)
