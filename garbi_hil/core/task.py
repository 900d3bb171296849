"""Rules of the target-reaching task: reward, success, time-out and reset distribution."""

from __future__ import annotations

from garbi_hil.core import portable_math as pm
from garbi_hil.core.camera import camera_position
from garbi_hil.core.params import GarbiParams, TaskParams
from garbi_hil.core.vehicle import VehicleState

EVENT_SUCCESS, EVENT_EDGE, EVENT_STEP, EVENT_LOST = 0, 1, 2, 3


def classify(fx: float, fy: float, visible: bool, task: TaskParams) -> int:
    """Which reward case applies to a (measured) view. Success wins over everything."""
    if not visible:
        return EVENT_LOST
    if abs(fy) < task.success_fy_abs_max and task.success_fx_min < fx < task.success_fx_max:
        return EVENT_SUCCESS
    if abs(fy) > task.edge_fy_abs_min:
        return EVENT_EDGE
    return EVENT_STEP


def reward_for(event: int, task: TaskParams) -> float:
    return (task.reward_success, task.reward_edge, task.reward_step, task.reward_lost)[event]


def reward(fx: float, fy: float, visible: bool, task: TaskParams) -> float:
    return reward_for(classify(fx, fy, visible, task), task)


def is_timeout(steps_taken: int, task: TaskParams) -> bool:
    return steps_taken >= task.max_steps


def target_from_polar(robot: VehicleState, bearing_rad: float, distance_m: float,
                      params: GarbiParams) -> tuple[float, float]:
    """Target placed at (bearing, distance) from the camera's focal point."""
    cx, cy = camera_position(robot, params.camera)
    heading = robot.heading_rad + bearing_rad
    return cx + distance_m * pm.cos(heading), cy + distance_m * pm.sin(heading)


def reset_from_uniforms(u_bearing: float, u_distance: float,
                        params: GarbiParams) -> tuple[VehicleState, tuple[float, float]]:
    """Robot at the origin, heading 0 and at rest; target at a uniform bearing inside the
    field of view and a uniform distance, drawn from two uniform numbers in [0, 1)."""
    task = params.task
    half = task.reset_bearing_fraction * params.camera.half_hfov_rad
    bearing = (2.0 * u_bearing - 1.0) * half
    distance = task.reset_distance_min_m + u_distance * (
        task.reset_distance_max_m - task.reset_distance_min_m)
    robot = VehicleState()
    return robot, target_from_polar(robot, bearing, distance, params)
