"""Camera geometry: where the red sphere appears, and the paper's features f_x and f_y.

f_x is the target's apparent (angular) size mapped linearly so that the size at
``size_max_distance_m`` gives 0 and the size at ``size_min_distance_m`` gives 1, clipped to
[0, 1]. f_y is the horizontal angle from the optical axis to the target centre divided by
the half field of view, positive to starboard. The target is lost when its centre is behind
the camera or outside the horizontal field of view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from garbi_hil.core import portable_math as pm
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.core.vehicle import VehicleState


@dataclass(frozen=True)
class TargetView:
    """What the camera sees of the target at one instant."""

    fx: float
    fy: float
    visible: bool
    distance_m: float
    bearing_rad: float


def camera_position(state: VehicleState, camera: CameraParams) -> tuple[float, float]:
    c, s = pm.cos(state.heading_rad), pm.sin(state.heading_rad)
    return state.x_m + camera.forward_offset_m * c, state.y_m + camera.forward_offset_m * s


def target_in_camera_frame(state: VehicleState, target_xy: tuple[float, float],
                           camera: CameraParams) -> tuple[float, float]:
    """Target centre as (forward, starboard) metres in the camera frame."""
    cx, cy = camera_position(state, camera)
    dx, dy = target_xy[0] - cx, target_xy[1] - cy
    c, s = pm.cos(state.heading_rad), pm.sin(state.heading_rad)
    return dx * c + dy * s, -dx * s + dy * c


def apparent_size_rad(distance_m: float, task: TaskParams) -> float:
    """Full angle subtended by the sphere: 2 asin(R / d), saturating when the camera touches it."""
    radius = task.target_diameter_m / 2.0
    return 2.0 * pm.asin(min(1.0, radius / max(distance_m, 1e-9)))


def fx_from_size(size_rad: float, task: TaskParams) -> float:
    s_max = apparent_size_rad(task.size_max_distance_m, task)
    s_min = apparent_size_rad(task.size_min_distance_m, task)
    fx = (s_max - size_rad) / (s_max - s_min)
    return min(1.0, max(0.0, fx))


def size_from_fx(fx: float, task: TaskParams) -> float:
    s_max = apparent_size_rad(task.size_max_distance_m, task)
    s_min = apparent_size_rad(task.size_min_distance_m, task)
    return s_max - fx * (s_max - s_min)


def distance_from_size(size_rad: float, task: TaskParams) -> float:
    return (task.target_diameter_m / 2.0) / pm.sin(size_rad / 2.0)


def fy_from_bearing(bearing_rad: float, camera: CameraParams) -> float:
    return bearing_rad / camera.half_hfov_rad


def view_target(state: VehicleState, target_xy: tuple[float, float], camera: CameraParams,
                task: TaskParams) -> TargetView:
    forward, starboard = target_in_camera_frame(state, target_xy, camera)
    distance = math.sqrt(forward * forward + starboard * starboard)
    bearing = pm.atan2(starboard, forward)
    visible = forward > 0.0 and abs(bearing) <= camera.half_hfov_rad
    fx = fx_from_size(apparent_size_rad(distance, task), task)
    fy = fy_from_bearing(bearing, camera)
    return TargetView(fx=fx, fy=fy, visible=visible, distance_m=distance, bearing_rad=bearing)


def goal_distance_window_m(task: TaskParams) -> tuple[float, float]:
    """Distances at which f_x lies inside the success window (near, far)."""
    return (distance_from_size(size_from_fx(task.success_fx_min, task), task),
            distance_from_size(size_from_fx(task.success_fx_max, task), task))


def project_to_image(forward_m: float, starboard_m: float, camera: CameraParams,
                     task: TaskParams) -> tuple[float, float, float]:
    """Pixel centre (u right, v down) and radius of the sphere in the pinhole image.

    The target lies in the camera's horizontal plane, so v is the principal row. The radius
    is that of the sphere's tangent cone, f tan(asin(R / d)); ``view_from_image`` inverts
    this pair exactly, which is the model the onboard perception uses."""
    f = camera.focal_length_px
    bearing = pm.atan2(starboard_m, forward_m)
    distance = math.sqrt(forward_m * forward_m + starboard_m * starboard_m)
    half_angle = apparent_size_rad(distance, task) / 2.0
    u = camera.image_width_px / 2.0 + f * pm.tan(bearing)
    v = camera.image_height_px / 2.0
    return u, v, f * pm.tan(half_angle)


def view_from_image(u_px: float, radius_px: float, camera: CameraParams,
                    task: TaskParams) -> tuple[float, float]:
    """f_x and f_y of a detected circle of radius ``radius_px`` centred at column ``u_px``."""
    f = camera.focal_length_px
    bearing = pm.atan((u_px - camera.image_width_px / 2.0) / f)
    size = 2.0 * pm.atan(radius_px / f)
    return fx_from_size(size, task), fy_from_bearing(bearing, camera)
