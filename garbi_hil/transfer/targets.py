"""The target positions of a transfer test, shared by every setting.

Target ``i`` of the seeded set is exactly where the emulator's ``sim/reset`` would put it
for ``{"seed": seed + i}``: the first two uniforms of ``LegacyUniforms(seed + i)`` through
``garbi_hil.core.task.reset_from_uniforms``. The HIL settings nevertheless send each target
as world coordinates (``{"target": {"x_m", "y_m"}}``), so every setting starts from the
same numbers whatever the emulator's own reset distribution is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from garbi_hil.core import task
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.sim import LegacyUniforms
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.train.evaluate import FIG9_TARGETS


@dataclass(frozen=True)
class Target:
    index: int
    """Position in the plan: the agent's episode number in a HIL run."""
    x_m: float
    y_m: float
    bearing_deg: float
    """From the camera's focal point at the start pose (robot at the origin, heading 0)."""
    distance_m: float
    kind: str
    """"seeded" (counts in the statistics) or "fig9" (the deterministic plot targets)."""

    @property
    def xy(self) -> tuple[float, float]:
        return self.x_m, self.y_m

    def reset_request(self) -> dict:
        return {"target": {"x_m": self.x_m, "y_m": self.y_m}}


def _polar(index: int, bearing_rad: float, distance_m: float, kind: str,
           params: GarbiParams) -> Target:
    x, y = task.target_from_polar(VehicleState(), bearing_rad, distance_m, params)
    return Target(index, x, y, math.degrees(bearing_rad), distance_m, kind)


def seeded_targets(n: int, seed: int, params: GarbiParams, first_index: int = 0) -> list[Target]:
    """``n`` targets from the task's reset distribution; target i from seed ``seed + i``."""
    out = []
    for i in range(n):
        source = LegacyUniforms(seed + i)
        u_bearing, u_distance = source.uniform(), source.uniform()
        _, xy = task.reset_from_uniforms(u_bearing, u_distance, params)
        cam_bearing, cam_distance = _from_camera(xy, params)
        out.append(Target(first_index + i, xy[0], xy[1], math.degrees(cam_bearing),
                          cam_distance, "seeded"))
    return out


def fig9_targets(params: GarbiParams, first_index: int = 0,
                 targets=FIG9_TARGETS) -> list[Target]:
    """The deterministic (bearing, distance) targets of garbi-eval's Fig. 9 plot."""
    return [_polar(first_index + i, math.radians(b), d, "fig9", params)
            for i, (b, d) in enumerate(targets)]


def _from_camera(xy: tuple[float, float], params: GarbiParams) -> tuple[float, float]:
    offset = params.camera.forward_offset_m
    dx, dy = xy[0] - offset, xy[1]
    return math.atan2(dy, dx), math.hypot(dx, dy)


def plan(n_seeded: int, seed: int, params: GarbiParams, with_fig9: bool = True) -> list[Target]:
    """The episode plan of every setting: the Fig. 9 targets first (so the plot exists even
    when a run is cut short by the time limit), then the seeded set."""
    fig9 = fig9_targets(params) if with_fig9 else []
    return fig9 + seeded_targets(n_seeded, seed, params, first_index=len(fig9))
