"""The target-reaching episode as plain functions: the fast trainer's reference model.

One control step is: observe y_t -> the caller picks u_t -> hold (surge, yaw) for one
control period -> the camera sees the target -> reward r(i_{t+1}). The observation is
[f_x, f_y, df_x/dt, df_y/dt]. While the target is lost, the tracker keeps reporting its
last detection, so the derivatives decay to zero over the Savitzky-Golay window (docs/task.md).

Random numbers come from a ``UniformSource`` one at a time, in a fixed order, so that the
compiled kernel (``garbi_hil.train.kernel``) reproduces a run draw for draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from garbi_hil.core import portable_math as pm
from garbi_hil.core import task as task_rules
from garbi_hil.core.camera import TargetView, view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.savgol import StreamingDerivative
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.core.vehicle import step as vehicle_step


class UniformSource(Protocol):
    def uniform(self) -> float: ...


class LegacyUniforms:
    """Uniforms from NumPy's legacy Mersenne Twister, the generator the numba kernel uses."""

    def __init__(self, seed: int):
        self._rng = np.random.RandomState(seed)

    def uniform(self) -> float:
        return float(self._rng.random_sample())


def gaussian_pair(source: UniformSource) -> tuple[float, float]:
    """Two standard normals from two uniforms (Box-Muller)."""
    u1 = 1.0 - source.uniform()
    u2 = source.uniform()
    radius = math.sqrt(-2.0 * pm.log(u1))
    return radius * pm.cos(2.0 * math.pi * u2), radius * pm.sin(2.0 * math.pi * u2)


@dataclass
class EpisodeState:
    vehicle: VehicleState
    target_xy: tuple[float, float]
    view: TargetView
    measured_fx: float
    measured_fy: float
    derivative: np.ndarray
    tracker: StreamingDerivative = field(repr=False)
    steps: int = 0

    @property
    def time_s(self) -> float:
        return self.tracker.nominal_dt_s * self.steps

    @property
    def observation(self) -> np.ndarray:
        return np.array([self.measured_fx, self.measured_fy,
                         self.derivative[0], self.derivative[1]])


def _measure(view: TargetView, held_fx: float, held_fy: float, source: UniformSource,
             params: GarbiParams) -> tuple[float, float]:
    if not view.visible:
        return (1.0 if params.task.lost_fx_far else held_fx), held_fy
    fx, fy = view.fx, view.fy
    if params.task.feature_noise_std > 0.0:
        n_x, n_y = gaussian_pair(source)
        fx += params.task.feature_noise_std * n_x
        fy += params.task.feature_noise_std * n_y
    return fx, fy


def start_episode(source: UniformSource, params: GarbiParams) -> EpisodeState:
    vehicle, target = task_rules.reset_from_uniforms(source.uniform(), source.uniform(), params)
    return place(vehicle, target, params, source)


def place(vehicle: VehicleState, target_xy: tuple[float, float], params: GarbiParams,
          source: UniformSource) -> EpisodeState:
    """An episode starting from a given robot state and target position."""
    view = view_target(vehicle, target_xy, params.camera, params.task)
    fx, fy = _measure(view, view.fx, view.fy, source, params)
    tracker = StreamingDerivative(params.task.sg_window, params.task.sg_polyorder,
                                  params.task.control_period_s)
    derivative = tracker.reset(0.0, (fx, fy))
    return EpisodeState(vehicle, target_xy, view, fx, fy, derivative, tracker)


def advance(state: EpisodeState, action: int, source: UniformSource,
            params: GarbiParams) -> tuple[EpisodeState, float, bool, bool]:
    """Apply ``action`` for one control period. Returns (state, reward, done, success)."""
    task = params.task
    surge, yaw = params.actions.command(action)
    vehicle = vehicle_step(state.vehicle, surge, yaw, task.control_period_s, params.vehicle)
    view = view_target(vehicle, state.target_xy, params.camera, task)
    fx, fy = _measure(view, state.measured_fx, state.measured_fy, source, params)
    steps = state.steps + 1
    derivative = state.tracker.push(steps * task.control_period_s, (fx, fy))
    event = task_rules.classify(fx, fy, view.visible, task)
    reward = task_rules.reward_for(event, task)
    success = event == task_rules.EVENT_SUCCESS
    done = success or task_rules.is_timeout(steps, task)
    new_state = EpisodeState(vehicle, state.target_xy, view, fx, fy, derivative,
                             state.tracker, steps)
    return new_state, reward, done, success
