"""A real camera's intrinsics for the agent (``--camera-intrinsics``).

A real camera answers no ``camera/info`` query: its intrinsics come from a JSON file or
``fx=..,fy=..,cx=..,cy=..`` (:func:`load_intrinsics`), else GARBI's camera model (None).
No I/O beyond reading that file; the frame sources are in ``garbi_hil.agent.camera_source``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from garbi_hil.agent.errors import StartupError
from garbi_hil.contract.messages import MAX_IMAGE_SIDE_PX, MIN_IMAGE_SIDE_PX
from garbi_hil.core.params import CameraParams


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a real camera [px]; ``width``/``height``: the size they were
    calibrated at (None: any, the frame size comes from the stream)."""

    fx: float
    fy: float
    cx: float | None = None
    """None: the image centre."""
    cy: float | None = None
    width: int | None = None
    height: int | None = None
    origin: str = ""

    def camera(self, base: CameraParams, width: int, height: int) -> CameraParams:
        """The core's camera model for a frame of this size: its field of view from fx."""
        from dataclasses import replace
        hfov = math.degrees(2.0 * math.atan(width / 2.0 / self.fx))
        vfov = math.degrees(2.0 * math.atan(height / 2.0 / self.fy))
        return replace(base, image_width_px=width, image_height_px=height,
                       horizontal_fov_deg=hfov, vertical_fov_deg=vfov)

    def centre_shift(self, width: int) -> float:
        """How far the principal point lies right of the image centre [px]."""
        return 0.0 if self.cx is None else self.cx - width / 2.0

    def describe(self) -> str:
        where = f"{self.cx:g}, {self.cy:g}" if self.cx is not None and self.cy is not None \
            else "the image centre"
        size = f" at {self.width}x{self.height}" if self.width else ""
        return (f"intrinsics from {self.origin}: fx {self.fx:g}, fy {self.fy:g} px, "
                f"principal point {where}{size}")


def default_intrinsics_text(camera: CameraParams) -> str:
    return (f"intrinsics: GARBI's camera model (horizontal FOV {camera.horizontal_fov_deg:g} "
            "deg, square pixels, principal point at the image centre)")


INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def load_intrinsics(text: str | None) -> Intrinsics | None:
    """``--camera-intrinsics``: a JSON file or ``fx=..,fy=..[,cx=..,cy=..]``; None: GARBI's
    model. StartupError (exit 2) on anything else."""
    if text is None:
        return None
    if "=" in text and not Path(text).exists():
        values: dict[str, Any] = {}
        for item in text.split(","):
            key, sep, value = item.partition("=")
            try:
                values[key.strip()] = float(value)
            except ValueError:
                raise StartupError(f"--camera-intrinsics: bad value in {item!r}") from None
            if not sep:
                raise StartupError(f"--camera-intrinsics: expected KEY=VALUE, got {item!r}")
        origin = "--camera-intrinsics"
    else:
        try:
            values = json.loads(Path(text).read_text())
        except OSError as exc:
            raise StartupError(f"cannot read --camera-intrinsics {text}: {exc.strerror}") \
                from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise StartupError(f"--camera-intrinsics {text} is not JSON: {exc}") from None
        if not isinstance(values, dict):
            raise StartupError(f"--camera-intrinsics {text} must hold a JSON object")
        origin = text
    unknown = set(values) - set(INTRINSIC_KEYS)
    if unknown:
        raise StartupError(f"--camera-intrinsics: unknown keys {sorted(unknown)} (known: "
                           f"{', '.join(INTRINSIC_KEYS)})")

    def number(key: str, required: bool) -> float | None:
        value = values.get(key)
        if value is None:
            if required:
                raise StartupError(f"--camera-intrinsics: {key} is missing")
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or not 0 < value < 1e6:
            raise StartupError(f"--camera-intrinsics: {key} must be a positive number")
        return float(value)

    fx, fy = number("fx", True), number("fy", True)
    cx, cy = number("cx", False), number("cy", False)
    w, h = number("width", False), number("height", False)
    if (w is None) != (h is None):
        raise StartupError("--camera-intrinsics: give both width and height, or neither")
    for side in (w, h):
        if side is not None and not (side.is_integer()
                                     and MIN_IMAGE_SIDE_PX <= side <= MAX_IMAGE_SIDE_PX):
            raise StartupError("--camera-intrinsics: width and height must be whole pixels "
                               f"in [{MIN_IMAGE_SIDE_PX}, {MAX_IMAGE_SIDE_PX}]")
    return Intrinsics(fx, fy, cx, cy, int(w) if w else None, int(h) if h else None, origin)
