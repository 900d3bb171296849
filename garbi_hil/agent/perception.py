"""Onboard perception: find the red sphere in a camera frame and turn it into f_x, f_y.

The pipeline is the paper's "image segmentation" tracker made concrete with OpenCV:

1. HSV threshold for red (the hue wraps around 0, so two bands are OR-ed);
2. morphological opening (removes isolated noise pixels) then closing (fills specular holes);
3. the largest external contour;
4. its minimum enclosing circle. When the blob touches the image border the sphere is cut
   off, and the enclosing circle of the visible part would be too small and pulled inwards;
   then a least-squares circle is fitted to the contour points that are not on the border,
   which recovers the true centre even when it lies outside the image;
5. ``garbi_hil.core.camera.view_from_image`` maps (centre column, radius) to (f_x, f_y).

The lost-target rule is the core's (``garbi_hil.core.camera.view_target``): the target is
lost when its centre is outside the horizontal field of view (|f_y| > 1) or not seen at all.
While it is lost, ``FeatureTracker`` keeps the last detection (or, with
``TaskParams.lost_fx_far``, reports f_x = 1 and keeps f_y), so the Savitzky-Golay
derivatives decay to zero, exactly as ``garbi_hil.core.sim`` measures a lost target.

Derivatives are computed on the frames' own capture timestamps (12.5 Hz) with the core's
``StreamingDerivative``; the 10 Hz controller reads the newest value.

Accuracy (see ``tests/agent/test_agent_perception.py`` and ``tests/agent/test_agent_dive.py``):
on 320x240 JPEG frames, |f_x error| <= ``FX_TOLERANCE`` and |f_y error| <= ``FY_TOLERANCE`` against
the geometric ground truth for every visible, untruncated target between 1 and 10 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from garbi_hil.core.camera import view_from_image
from garbi_hil.core.params import CameraParams, TaskParams
from garbi_hil.core.savgol import StreamingDerivative, derivative_weights

FX_TOLERANCE = 0.03
"""Documented f_x accuracy of the detector on rendered JPEG frames (untruncated target)."""
FY_TOLERANCE = 0.01
"""Documented f_y accuracy of the detector on rendered JPEG frames (untruncated target)."""


@dataclass(frozen=True)
class PerceptionConfig:
    """Thresholds of the red-sphere detector. OpenCV HSV: H in [0, 180), S and V in [0, 255]."""

    hue_low_max: int = 12
    """Red band 1 is hue in [0, hue_low_max]."""
    hue_high_min: int = 168
    """Red band 2 is hue in [hue_high_min, 180) (red wraps around hue 0)."""
    saturation_min: int = 90
    """Minimum saturation: water and grey noise are unsaturated or blue."""
    value_min: int = 35
    """Minimum brightness: keeps the shaded limb of the sphere, drops black."""
    morphology_kernel_px: int = 3
    """Size of the elliptical kernel for opening then closing (0 disables morphology)."""
    min_area_px: float = 12.0
    """Blobs smaller than this are noise, not the target (a 10 m target covers ~60 px)."""
    radius_bias_px: float = 0.25
    """Added to the enclosing-circle radius, which passes through the outermost segmented
    pixel centres, inside the true edge. Calibrated on the emulator's renderer
    (coverage-anti-aliased edge, JPEG q90): 0.25 px gives a mean f_x error of about 0.001
    over 1-10 m (0.5 px gave +0.007, 0 px gave -0.005)."""
    border_margin_px: int = 1
    """Contour points this close to the image border count as cut off by the border."""
    min_arc_points: int = 8
    """Fewest off-border contour points accepted for the truncated-circle fit."""
    roi: bool = True
    """Find the blob on a half-resolution copy first and measure it at full resolution
    in a box around it (about 3x faster per frame; same result)."""
    roi_padding_px: int = 8
    """Margin around the half-resolution blob's box, in full-resolution pixels."""


@dataclass(frozen=True)
class Detection:
    """What one frame says about the target. ``visible`` applies the core's lost rule."""

    found: bool
    """A red blob was segmented."""
    visible: bool
    """Found and its centre lies inside the horizontal field of view."""
    u_px: float = math.nan
    """Centre column, continuous image coordinates (0 = left edge of the first pixel)."""
    v_px: float = math.nan
    radius_px: float = math.nan
    area_px: float = 0.0
    truncated: bool = False
    """The blob touches the image border and the circle was fitted to its free arc."""
    fx: float = math.nan
    fy: float = math.nan

    def to_dict(self) -> dict:
        def num(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v
        return {"found": self.found, "visible": self.visible, "u_px": num(self.u_px),
                "v_px": num(self.v_px), "radius_px": num(self.radius_px),
                "area_px": self.area_px, "truncated": self.truncated,
                "fx": num(self.fx), "fy": num(self.fy)}


NOT_FOUND = Detection(found=False, visible=False)


def red_mask(bgr: np.ndarray, config: PerceptionConfig) -> np.ndarray:
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    low = cv2.inRange(hsv, (0, config.saturation_min, config.value_min),
                      (config.hue_low_max, 255, 255))
    high = cv2.inRange(hsv, (config.hue_high_min, config.saturation_min, config.value_min),
                       (180, 255, 255))
    mask = cv2.bitwise_or(low, high)
    k = config.morphology_kernel_px
    if k > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    return mask


def fit_circle(points: np.ndarray) -> tuple[float, float, float] | None:
    """Algebraic (Kasa) least-squares circle through 2-D points: (cx, cy, r) or None."""
    x, y = points[:, 0].astype(float), points[:, 1].astype(float)
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x * x + y * y)
    try:
        (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy = -d / 2.0, -e / 2.0
    r2 = cx * cx + cy * cy - f
    if not (np.isfinite(r2) and r2 > 0.0):
        return None
    return float(cx), float(cy), float(math.sqrt(r2))


def region_of_interest(bgr: np.ndarray, config: PerceptionConfig) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) around the largest red blob, found on a half-resolution copy.

    Only a speed-up: the measurement itself runs at full resolution inside this box, so
    its accuracy is that of a full-frame pass. The whole frame when nothing is found."""
    height, width = bgr.shape[:2]
    small = cv2.resize(bgr, (width // 2, height // 2), interpolation=cv2.INTER_NEAREST)
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
    mask = cv2.bitwise_or(
        cv2.inRange(hsv, (0, config.saturation_min, config.value_min),
                    (config.hue_low_max, 255, 255)),
        cv2.inRange(hsv, (config.hue_high_min, config.saturation_min, config.value_min),
                    (180, 255, 255)))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return 0, 0, width, height
    x, y, w, h = cv2.boundingRect(max(contours, key=cv2.contourArea))
    pad = config.roi_padding_px
    return (max(0, 2 * x - pad), max(0, 2 * y - pad), min(width, 2 * (x + w) + pad),
            min(height, 2 * (y + h) + pad))


def detect(bgr: np.ndarray, camera: CameraParams, task: TaskParams,
           config: PerceptionConfig | None = None) -> Detection:
    """Segment the red sphere in a BGR frame and measure f_x, f_y."""
    config = config or PerceptionConfig()
    height, width = bgr.shape[:2]
    x0, y0, x1, y1 = region_of_interest(bgr, config) if config.roi else (0, 0, width, height)
    mask = red_mask(bgr[y0:y1, x0:x1], config)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                   offset=(x0, y0))
    if not contours:
        return NOT_FOUND
    contour = max(contours, key=cv2.contourArea)
    area = float(cv2.contourArea(contour))
    if area < config.min_area_px:
        return NOT_FOUND
    (cx, cy), radius = cv2.minEnclosingCircle(contour)
    radius += config.radius_bias_px
    pts = contour.reshape(-1, 2)
    m = config.border_margin_px
    on_border = ((pts[:, 0] <= m) | (pts[:, 0] >= width - 1 - m)
                 | (pts[:, 1] <= m) | (pts[:, 1] >= height - 1 - m))
    truncated = bool(np.any(on_border))
    if truncated:
        free = pts[~on_border]
        fitted = fit_circle(free) if len(free) >= config.min_arc_points else None
        if fitted is not None and fitted[2] < 4.0 * max(width, height):
            cx, cy, radius = fitted[0], fitted[1], fitted[2] + config.radius_bias_px
    # OpenCV pixel (i, j) has its centre at integer coordinates; the camera model measures
    # from the left edge of the image, where pixel i spans [i, i + 1).
    u, v = cx + 0.5, cy + 0.5
    fx, fy = view_from_image(u, radius, camera, task)
    visible = abs(fy) <= 1.0
    return Detection(found=True, visible=visible, u_px=u, v_px=v, radius_px=radius,
                     area_px=area, truncated=truncated, fx=fx, fy=fy)


def decode_jpeg(data: bytes) -> np.ndarray | None:
    """JPEG bytes to a BGR image, or None when the bytes do not decode. Check the header
    first (``garbi_hil.contract.messages.check_jpeg``): this decodes whatever size it says."""
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error:  # some malformed streams raise instead of returning None
        return None


class MemoStreamingDerivative(StreamingDerivative):
    """The core's ``StreamingDerivative`` with its weights memoised.

    The weights depend only on the sample times relative to the newest one; camera frames
    come on a fixed grid, so a handful of spacing patterns recur and the pseudo-inverse is
    computed once per pattern instead of once per frame. Same numbers as the core's."""

    _RESOLUTION_S = 1e-6
    """Relative times are keyed to this resolution (the frame clock is in microseconds)."""

    def __init__(self, window: int, polyorder: int, nominal_dt_s: float):
        super().__init__(window, polyorder, nominal_dt_s)
        self._memo: dict[tuple[int, ...], np.ndarray] = {}

    def push(self, time_s: float, value) -> np.ndarray:
        if self._times and time_s <= self._times[-1]:
            raise ValueError("sample times must increase")
        self._times.append(float(time_s))
        self._values.append(np.asarray(value, dtype=float))
        newest = self._times[-1]
        key = tuple(int(round((t - newest) / self._RESOLUTION_S)) for t in self._times)
        weights = self._memo.get(key)
        if weights is None:
            times = np.fromiter(self._times, dtype=float, count=len(self._times))
            weights = derivative_weights(times, self.polyorder)
            if len(self._memo) < 4096:
                self._memo[key] = weights
        return weights @ np.vstack(self._values)


class FeatureTracker:
    """The observation [f_x, f_y, df_x/dt, df_y/dt] from a stream of timestamped detections.

    ``start`` begins an episode on its first frame; ``update`` adds each later frame. A lost
    target holds the last measured (f_x, f_y), so its derivatives decay to zero; with
    ``task.lost_fx_far`` it reports f_x = 1 (far) instead, as the trainer does."""

    def __init__(self, camera: CameraParams, task: TaskParams):
        self._camera = camera
        self._task = task
        self._sg = MemoStreamingDerivative(task.sg_window, task.sg_polyorder,
                                           1.0 / camera.frame_rate_hz)
        self.fx = 0.0
        self.fy = 0.0
        self.derivative = np.zeros(2)
        self.visible = False
        self.last_time_s: float | None = None

    def _measure(self, detection: Detection) -> None:
        if detection.visible:
            self.fx, self.fy = detection.fx, detection.fy
        elif self._task.lost_fx_far:
            self.fx = 1.0
        self.visible = detection.visible

    def start(self, time_s: float, detection: Detection) -> np.ndarray:
        # An episode that starts with the target lost holds the neutral far-centre view
        # (f_x = 1 "far", f_y = 0) until the first detection, as no detection exists yet.
        if not detection.visible and self.last_time_s is None:
            self.fx, self.fy = 1.0, 0.0
        self._measure(detection)
        self.derivative = self._sg.reset(time_s, (self.fx, self.fy))
        self.last_time_s = time_s
        return self.observation

    def update(self, time_s: float, detection: Detection) -> np.ndarray:
        if self.last_time_s is None:
            return self.start(time_s, detection)
        if time_s <= self.last_time_s:
            return self.observation  # a repeated or out-of-order frame adds nothing
        self._measure(detection)
        self.derivative = self._sg.push(time_s, (self.fx, self.fy))
        self.last_time_s = time_s
        return self.observation

    @property
    def observation(self) -> np.ndarray:
        return np.array([self.fx, self.fy, self.derivative[0], self.derivative[1]])
