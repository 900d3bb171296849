"""Model mismatch for transfer tests: the emulator's "true" vehicle and camera differ from
the nominal model the policy was trained on.

A mismatch is a preset name, a comma-separated list of presets (applied left to right,
later fields win), or a JSON file whose keys are :class:`Mismatch` fields, for example
``{"mass_scale": 1.3, "dead_band": 0.05, "frame_drop_prob": 0.1}``. It changes only what
the emulator simulates; the analytic f_x, f_y in ``sim/state`` still come from the core
camera geometry.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from garbi_hil.core.params import GarbiParams


@dataclass(frozen=True)
class Mismatch:
    """Differences between the emulated vehicle and the nominal core model."""

    mass_scale: float = 1.0
    """Multiplies surge mass (m + m_a) and yaw inertia (I + I_a)."""
    drag_scale: float = 1.0
    """Multiplies all four damping coefficients (K_l, K_q, N_l, N_q)."""
    thrust_scale: float = 1.0
    """Multiplies the saturation force of each horizontal thruster."""
    dead_band: float = 0.0
    """Thruster dead band as a fraction of full command (``VehicleParams.thruster_dead_band``)."""
    camera_noise_std: float = 0.0
    """Extra Gaussian sensor noise on every pixel, in 8-bit grey levels."""
    frame_drop_prob: float = 0.0
    """Probability that a captured frame is never published (its sequence number is used)."""
    camera_latency_s: float = 0.0
    """Frames are published this long (simulated time) after capture, stamped with the true
    capture time, like a slow video pipeline."""
    command_latency_s: float = 0.0
    """MANUAL_CONTROL takes effect this long later, rounded to whole control periods."""

    def __post_init__(self) -> None:
        for name in ("mass_scale", "drag_scale", "thrust_scale"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"mismatch {name} must be a positive number, got {value!r}")
        checks = {
            "dead_band": (0.0, 1.0),
            "camera_noise_std": (0.0, 128.0),
            "frame_drop_prob": (0.0, 1.0),
            "camera_latency_s": (0.0, 10.0),
            "command_latency_s": (0.0, 10.0),
        }
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"mismatch {name} must lie in [{lo}, {hi}], got {value!r}")

    def apply(self, params: GarbiParams) -> GarbiParams:
        """The emulated ("true") parameters: ``params`` with this mismatch applied."""
        v = params.vehicle
        vehicle = replace(
            v,
            surge_mass_kg=v.surge_mass_kg * self.mass_scale,
            yaw_inertia=v.yaw_inertia * self.mass_scale,
            surge_linear_drag=v.surge_linear_drag * self.drag_scale,
            surge_quadratic_drag=v.surge_quadratic_drag * self.drag_scale,
            yaw_linear_drag=v.yaw_linear_drag * self.drag_scale,
            yaw_quadratic_drag=v.yaw_quadratic_drag * self.drag_scale,
            thruster_max_force_n=v.thruster_max_force_n * self.thrust_scale,
            thruster_dead_band=max(v.thruster_dead_band, self.dead_band),
        )
        return params.replace(vehicle=vehicle)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def is_nominal(self) -> bool:
        return self == Mismatch()


PRESETS: dict[str, dict[str, float]] = {
    "none": {},
    "heavy": {"mass_scale": 1.3},
    "light": {"mass_scale": 0.8},
    "weak-thrusters": {"thrust_scale": 0.7},
    "draggy": {"drag_scale": 1.5},
    "dead-band": {"dead_band": 0.1},
    "camera-noise": {"camera_noise_std": 12.0},
    "frame-drops": {"frame_drop_prob": 0.1},
    "latency-100ms": {"camera_latency_s": 0.1},
    "command-latency-100ms": {"command_latency_s": 0.1},
}
"""Named mismatches. ``latency-100ms`` delays the camera pipeline (as a BlueOS video link
does); ``command-latency-100ms`` delays the thrusters by one control period."""


def from_dict(data: dict[str, Any], base: Mismatch | None = None) -> Mismatch:
    known = {f.name for f in fields(Mismatch)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown mismatch fields {sorted(unknown)}; known: {sorted(known)}")
    values = {}
    for key, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"mismatch {key} must be a number, got {value!r}")
        values[key] = float(value)
    return replace(base or Mismatch(), **values)


def load(spec: str | None) -> Mismatch:
    """A mismatch from a preset name, comma-separated presets, or a JSON file path."""
    if spec is None or spec == "":
        return Mismatch()
    path = Path(spec)
    if spec not in PRESETS and (path.suffix == ".json" or path.exists()):
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise ValueError(f"cannot read mismatch file {spec}: {exc.strerror}") from exc
        except json.JSONDecodeError as exc:
            raise ValueError(f"mismatch file {spec} is not valid JSON: {exc.msg}") from exc
        if not isinstance(data, dict):
            raise ValueError(f"mismatch file {spec} must hold a JSON object")
        return from_dict(data)
    result = Mismatch()
    for name in (part.strip() for part in spec.split(",")):
        if name not in PRESETS:
            raise ValueError(f"unknown mismatch preset {name!r}; presets: "
                             f"{', '.join(sorted(PRESETS))}, or a JSON file")
        result = from_dict(PRESETS[name], result)
    return result
