"""The trainer's compiled physics is the core's: ``garbi_hil.core.vehicle.substep`` and
``allocate_thrust`` compiled, against the same functions run by CPython, bit for bit.

The kernel's vectorised period (``kernel._physics_period``) takes the Taylor series for
every turn and redoes a lane whose turn may have been too large with ``_exact_period``;
random states with yaw rates on both sides of the series' limit exercise both.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from garbi_hil.core import vehicle
from garbi_hil.core.params import GarbiParams, VehicleParams
from garbi_hil.core.policy import PolicyConfig
from garbi_hil.train import fastmodel, kernel

LANES = 8


@nb.njit(error_model="numpy")
def _period_of_lanes(S, L, n_lanes, n_sub, phys):
    kernel._physics_period(S, L, n_lanes, n_sub, phys)


def _core_period(state, port, stbd, constants, n_sub):
    for _ in range(n_sub):
        state = vehicle.substep(state, port, stbd, constants)
    return state


def _random_states(rng, n, params: VehicleParams, yaw_rate_max):
    surge_max, _ = vehicle.speed_limits(params)
    heading = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([
        rng.uniform(-20.0, 20.0, n), rng.uniform(-20.0, 20.0, n), np.cos(heading),
        np.sin(heading), rng.uniform(-surge_max, surge_max, n),
        rng.uniform(-yaw_rate_max, yaw_rate_max, n),
        rng.uniform(-1.0, 1.0, n) * params.thruster_max_force_n,
        rng.uniform(-1.0, 1.0, n) * params.thruster_max_force_n])


def _bits(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).view(np.int64)


@pytest.mark.parametrize("yaw_rate_max", [1.0, 8.0])
def test_the_kernels_period_is_the_core_substep_bit_for_bit(yaw_rate_max):
    """Lanes of random states and thrust targets through the kernel's period equal the
    core's ``substep`` loop in CPython. Up to 1 rad/s every turn of a 10 ms sub-step is
    within the series' limit of 0.05 rad; up to 8 rad/s some lanes turn past it and go
    through the exact redo."""
    params = GarbiParams()
    k = kernel.pack_constants(params, None, PolicyConfig())
    n_sub = int(k[kernel.K_NSUB])
    phys = kernel.substep_constants(k)
    assert phys == vehicle.substep_constants(params.vehicle, k[kernel.K_DT])
    rng = np.random.default_rng(18)
    redone = 0
    for _ in range(40):
        states = _random_states(rng, LANES, params.vehicle, yaw_rate_max)
        targets = rng.uniform(-1.0, 1.0, (LANES, 2)) * params.vehicle.thruster_max_force_n
        layout = kernel._layout(LANES, 4, params.task.sg_window)
        S = np.zeros(layout[-1])
        for row, column in zip(kernel._PHYS_ROWS, range(8), strict=True):
            S[row * LANES:(row + 1) * LANES] = states[:, column]
        S[kernel.R_PORT * LANES:(kernel.R_PORT + 1) * LANES] = targets[:, 0]
        S[kernel.R_STBD * LANES:(kernel.R_STBD + 1) * LANES] = targets[:, 1]
        _period_of_lanes(S, LANES, LANES, n_sub, phys)
        redone += int(S[kernel.R_BIG * LANES:(kernel.R_BIG + 1) * LANES].sum())
        for lane in range(LANES):
            want = _core_period(tuple(states[lane]), targets[lane, 0], targets[lane, 1],
                                phys, n_sub)
            got = [S[row * LANES + lane] for row in kernel._PHYS_ROWS]
            assert np.array_equal(_bits(got), _bits(want)), (lane, got, want)
    assert (redone > 0) == (yaw_rate_max > 5.0)  # the redo ran where, and only where, needed


def test_fastmodel_step_is_the_core_step_bit_for_bit():
    """``fastmodel.step`` (the Gymnasium env's physics) against ``vehicle.step`` from random
    states, every action of the table, with a dead band."""
    params = GarbiParams(vehicle=VehicleParams(thruster_dead_band=0.15))
    k = fastmodel.constants(params)
    surge, yaw = kernel.action_arrays(params)
    rng = np.random.default_rng(7)
    out = np.zeros(fastmodel.N_STATE)
    for row in _random_states(rng, 200, params.vehicle, 8.0):
        heading = float(rng.uniform(-np.pi, np.pi))
        row[2], row[3] = vehicle.pm.cos(heading), vehicle.pm.sin(heading)
        start = vehicle.VehicleState(row[0], row[1], heading, row[4], row[5], row[6], row[7])
        for a in range(len(surge)):
            fastmodel.step(row, out, a, k, surge, yaw)
            want = vehicle.step(start, surge[a], yaw[a], params.task.control_period_s,
                                params.vehicle)
            assert np.array_equal(_bits(out[[0, 1, 4, 5, 6, 7]]), _bits(
                [want.x_m, want.y_m, want.surge_mps, want.yaw_rate_rps, want.thrust_port_n,
                 want.thrust_stbd_n]))


@nb.njit
def _compiled_allocation(commands, dead_band, out):
    for i in range(commands.shape[0]):
        out[i, 0], out[i, 1] = vehicle.allocate_thrust(commands[i, 0], commands[i, 1],
                                                       dead_band)


@pytest.mark.parametrize("dead_band", [0.0, 0.2])
def test_compiled_allocation_is_the_cores(dead_band):
    rng = np.random.default_rng(3)
    commands = np.concatenate([rng.uniform(-1.5, 1.5, (500, 2)),
                               [[1.0, 1.0], [-1.0, 1.0], [0.1, 0.1], [0.0, -0.0],
                                [np.nan, 0.0], [np.inf, -np.inf]]])
    out = np.zeros_like(commands)
    _compiled_allocation(commands, dead_band, out)
    want = [vehicle.allocate_thrust(s, y, dead_band) for s, y in commands]
    assert np.array_equal(_bits(out), _bits(want))
