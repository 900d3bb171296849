"""Camera frames synthesised at the core camera model's projection, for perception tests
and the in-process fakes: blue noisy water and a shaded red sphere."""

from __future__ import annotations

import cv2
import numpy as np

from garbi_hil.core.camera import project_to_image
from garbi_hil.core.params import GarbiParams

PARAMS = GarbiParams()
CAM, TASK = PARAMS.camera, PARAMS.task


def render(forward: float, starboard: float, rng: np.random.Generator,
           quality: int = 85) -> bytes:
    """Blue noisy water and a shaded, anti-aliased red sphere where the core projects it."""
    w, h = CAM.image_width_px, CAM.image_height_px
    img = np.empty((h, w, 3), np.float32)
    img[:] = (150, 90, 25)
    img += rng.normal(0.0, 6.0, img.shape).astype(np.float32)
    u, v, r = project_to_image(forward, starboard, CAM, TASK)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) + 0.5  # pixel i covers [i, i + 1)
    dist = np.hypot(xx - u, yy - v)
    coverage = np.clip(r - dist + 0.5, 0.0, 1.0)[..., None]
    shade = (0.4 + 0.6 * np.sqrt(np.clip(1.0 - (dist / r) ** 2, 0.0, 1.0)))[..., None]
    sphere = shade * np.array((30, 30, 215), np.float32)
    img = img + coverage * (sphere - img)
    ok, jpg = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return jpg.tobytes()


