"""Every physical, optical and task constant of the GARBI target-reaching problem.

Values the paper fixes are marked *paper*; values it leaves open are marked *docs/task.md*
(``docs/task.md``) with the reason for the choice. The trainer, the emulator and the
agent all read these dataclasses, so a change here changes all of them at once.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from garbi_hil.core import portable_math


@dataclass(frozen=True)
class VehicleParams:
    """Uncoupled 2-DOF (surge, yaw) model of GARBI with two horizontal thrusters."""

    surge_mass_kg: float = 250.0
    """m + m_a, rigid-body plus added mass in surge [kg]. docs/task.md: GARBI weighs 170 kg."""
    surge_linear_drag: float = 30.0
    """K_l, linear surge damping [N s/m]. docs/task.md: with K_q gives ~1.5 m/s at full thrust."""
    surge_quadratic_drag: float = 120.0
    """K_q, quadratic surge damping [N s^2/m^2]."""
    yaw_inertia: float = 50.0
    """I + I_a, yaw inertia plus added inertia [kg m^2]. docs/task.md (no published value)."""
    yaw_linear_drag: float = 20.0
    """N_l, linear yaw damping [N m s]."""
    yaw_quadratic_drag: float = 40.0
    """N_q, quadratic yaw damping [N m s^2]."""
    thruster_max_force_n: float = 165.0
    """Saturation of each horizontal thruster, forward or reverse [N]."""
    thruster_lever_arm_m: float = 0.35
    """Lateral distance of each horizontal thruster from the centre line [m]."""
    thruster_time_constant_s: float = 0.15
    """First-order lag from commanded to delivered thrust [s]."""
    thruster_dead_band: float = 0.0
    """Commands with |value| below this fraction give no thrust (0 = ideal). Used by the
    emulator's mismatch presets; the nominal model has none."""
    substep_s: float = 0.01
    """Fixed integration sub-step inside each control step [s]. docs/task.md: stable for the
    0.15 s thruster lag and ~1 s hydrodynamic time constants."""


@dataclass(frozen=True)
class CameraParams:
    """Forward camera of GARBI: the geometry that turns a target position into f_x, f_y."""

    horizontal_fov_deg: float = 57.0
    """Full horizontal field of view [deg]. *paper*."""
    vertical_fov_deg: float = 43.0
    """Full vertical field of view [deg]. *paper*."""
    frame_rate_hz: float = 12.5
    """Camera frame rate [Hz]. *paper*."""
    forward_offset_m: float = 0.0
    """Focal point ahead of the rotation centre [m]. The paper models the camera frame as a
    pure translation of the robot frame without giving it; 0 keeps its Fig. 4 geometry."""
    image_width_px: int = 320
    """Rendered image width [px]. docs/task.md."""
    image_height_px: int = 240
    """Rendered image height [px]. docs/task.md."""

    @property
    def half_hfov_rad(self) -> float:
        return math.radians(self.horizontal_fov_deg) / 2.0

    @property
    def focal_length_px(self) -> float:
        """Pinhole focal length implied by the horizontal FOV and image width [px]."""
        return (self.image_width_px / 2.0) / portable_math.tan(self.half_hfov_rad)


@dataclass(frozen=True)
class TaskParams:
    """Target, features, reward and episode rules of the target-reaching task."""

    target_diameter_m: float = 0.30
    """Diameter of the red sphere [m]. docs/task.md: needed for the apparent size."""
    size_max_distance_m: float = 1.0
    """Distance at which the apparent size is largest, mapped to f_x = 0 [m]. docs/task.md."""
    size_min_distance_m: float = 10.0
    """Distance at which the apparent size is smallest, mapped to f_x = 1 [m]. docs/task.md."""
    control_period_s: float = 0.1
    """Sample time of the controller [s]. *paper*."""
    episode_duration_s: float = 50.0
    """An episode without success ends after this long [s]. *paper*."""
    success_fy_abs_max: float = 0.2
    """Success needs |f_y| below this. *paper*."""
    success_fx_min: float = 0.2
    """Success needs f_x above this. *paper*."""
    success_fx_max: float = 0.4
    """Success needs f_x below this. *paper*."""
    edge_fy_abs_min: float = 0.9
    """|f_y| above this is 'almost out of the image'. *paper*."""
    reward_success: float = 0.0
    """*paper*."""
    reward_step: float = -1.0
    """Every ordinary step. *paper*, read as docs/task.md explains."""
    reward_edge: float = -20.0
    """Target almost out of the image. *paper*."""
    reward_lost: float = -1.0
    """Target not visible. *paper* ("-1 if it definitively loses the target")."""
    reset_bearing_fraction: float = 1.0
    """Initial target bearing is uniform in +-(this x half FOV). docs/task.md: 'inside the FOV'."""
    reset_distance_min_m: float = 1.3
    """Initial target distance lower bound [m]. docs/task.md calibration notes."""
    reset_distance_max_m: float = 2.5
    """Initial target distance upper bound [m]. docs/task.md calibration notes."""
    lost_fx_far: bool = False
    """While the target is lost, report f_x = 1 (no blob: apparent size 0, clipped to the
    far end) instead of holding the last f_x. f_y is held either way. docs/task.md default:
    hold both."""
    sg_window: int = 5
    """Savitzky-Golay window in samples. docs/task.md (the paper gives none)."""
    sg_polyorder: int = 1
    """Savitzky-Golay polynomial order. *paper*: 'first order'."""
    feature_noise_std: float = 0.0
    """Std of Gaussian noise added to measured f_x and f_y in the fast trainer (0 = exact)."""

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_duration_s / self.control_period_s))


@dataclass(frozen=True)
class ActionTable:
    """The 4 combined surge/yaw actions of paper Fig. 6, as fractions of full command.

    docs/task.md reading: forward/backward x left/right. Positive yaw turns the nose to starboard
    (NED convention, as ArduSub's MANUAL_CONTROL.r).
    """

    surge: tuple[float, ...] = (0.5, 0.5, -0.5, -0.5)
    yaw: tuple[float, ...] = (0.3, -0.3, 0.3, -0.3)

    def __post_init__(self) -> None:
        if len(self.surge) != len(self.yaw) or not self.surge:
            raise ValueError("action table needs equal, non-empty surge and yaw tuples")
        for v in (*self.surge, *self.yaw):
            if not (-1.0 <= v <= 1.0) or not math.isfinite(v):
                raise ValueError(f"action command {v} outside [-1, 1]")

    @property
    def n_actions(self) -> int:
        return len(self.surge)

    def command(self, action: int) -> tuple[float, float]:
        return self.surge[action], self.yaw[action]


@dataclass(frozen=True)
class GarbiParams:
    """One bundle of everything the model, camera and task need."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    camera: CameraParams = field(default_factory=CameraParams)
    task: TaskParams = field(default_factory=TaskParams)
    actions: ActionTable = field(default_factory=ActionTable)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GarbiParams:
        def build(kind, values):
            known = {f.name for f in fields(kind)}
            unknown = set(values) - known
            if unknown:
                raise ValueError(f"unknown {kind.__name__} fields: {sorted(unknown)}")
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
            return kind(**values)

        return cls(
            vehicle=build(VehicleParams, data.get("vehicle", {})),
            camera=build(CameraParams, data.get("camera", {})),
            task=build(TaskParams, data.get("task", {})),
            actions=build(ActionTable, data.get("actions", {})),
        )

    def replace(self, **sections: Any) -> GarbiParams:
        return replace(self, **sections)
