"""Onboard perception on images synthesised at the core camera model's projection."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from synthetic_frames import render

from garbi_hil.agent import perception
from garbi_hil.core.camera import project_to_image, view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState

PARAMS = GarbiParams()
CAM, TASK = PARAMS.camera, PARAMS.task


def truth(forward: float, starboard: float):
    return view_target(VehicleState(), (forward, starboard), CAM, TASK)


@pytest.mark.timeout(60)
def test_accuracy_meets_documented_tolerance():
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(300):
        d = rng.uniform(TASK.size_max_distance_m, TASK.size_min_distance_m)
        b = rng.uniform(-0.9, 0.9) * CAM.half_hfov_rad
        fwd, stb = d * math.cos(b), d * math.sin(b)
        u, _, r = project_to_image(fwd, stb, CAM, TASK)
        if u - r < 1 or u + r > CAM.image_width_px - 1:
            continue  # untruncated targets only: the documented tolerance's scope
        det = perception.detect(perception.decode_jpeg(render(fwd, stb, rng)), CAM, TASK)
        t = truth(fwd, stb)
        assert det.visible and not det.truncated
        errors.append((det.fx - t.fx, det.fy - t.fy))
    e = np.abs(np.array(errors))
    assert len(e) > 200
    assert e[:, 0].max() <= perception.FX_TOLERANCE
    assert e[:, 1].max() <= perception.FY_TOLERANCE


@pytest.mark.timeout(30)
def test_truncated_target_recovers_centre_and_lost_rule():
    rng = np.random.default_rng(3)
    # Centre inside the FOV but the sphere cut by the right edge: the arc fit finds it.
    d = 1.4
    b = 0.93 * CAM.half_hfov_rad
    fwd, stb = d * math.cos(b), d * math.sin(b)
    u, _, r = project_to_image(fwd, stb, CAM, TASK)
    assert u + r > CAM.image_width_px  # really cut off
    det = perception.detect(perception.decode_jpeg(render(fwd, stb, rng)), CAM, TASK)
    t = truth(fwd, stb)
    assert det.truncated and det.visible
    assert abs(det.fy - t.fy) < 0.03 and abs(det.fx - t.fx) < 0.05
    # Centre just outside the FOV, a part still in the image: lost, as the core's rule says.
    b = 1.06 * CAM.half_hfov_rad
    fwd, stb = d * math.cos(b), d * math.sin(b)
    assert not truth(fwd, stb).visible
    det = perception.detect(perception.decode_jpeg(render(fwd, stb, rng)), CAM, TASK)
    assert det.found and not det.visible and det.fy > 1.0


@pytest.mark.timeout(30)
def test_empty_water_is_not_a_target():
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal((150, 90, 25), 12.0, (240, 320, 3)), 0, 255).astype(np.uint8)
    det = perception.detect(img, CAM, TASK)
    assert not det.found and not det.visible


@pytest.mark.timeout(30)
def test_tracker_holds_lost_target_and_derivatives_decay():
    tracker = perception.FeatureTracker(CAM, TASK)
    dt = 1.0 / CAM.frame_rate_hz
    det = perception.Detection(found=True, visible=True, fx=0.5, fy=0.1)
    obs = tracker.start(0.0, det)
    np.testing.assert_allclose(obs, [0.5, 0.1, 0.0, 0.0])
    # approaching at a constant rate on irregular timestamps: exact derivative
    times = [0.08, 0.15, 0.24, 0.32, 0.41]
    for t in times:
        obs = tracker.update(t, perception.Detection(True, True, fx=0.5 - 0.2 * t, fy=0.1))
    assert obs[2] == pytest.approx(-0.2, abs=1e-9)
    # lost: hold the last view; the derivative reaches 0 within one window
    for k in range(1, TASK.sg_window + 1):
        obs = tracker.update(times[-1] + k * dt, perception.NOT_FOUND)
    assert obs[0] == pytest.approx(0.5 - 0.2 * times[-1])
    assert obs[2] == pytest.approx(0.0, abs=1e-12) and not tracker.visible


def test_tracker_reports_a_lost_target_far_when_the_task_says_so():
    """``TaskParams.lost_fx_far``: while lost, f_x = 1 (no blob: far) and f_y is held, as the
    trainer measures it (``garbi_hil.core.sim``)."""
    far = perception.FeatureTracker(CAM, dataclasses.replace(TASK, lost_fx_far=True))
    held = perception.FeatureTracker(CAM, TASK)
    dt = 1.0 / CAM.frame_rate_hz
    seen = perception.Detection(found=True, visible=True, fx=0.3, fy=-0.2)
    for tracker in (far, held):
        tracker.start(0.0, seen)
        for k in range(1, 3):
            tracker.update(k * dt, seen)
    for k in range(3, 3 + TASK.sg_window):
        obs_far = far.update(k * dt, perception.NOT_FOUND)
        obs_held = held.update(k * dt, perception.NOT_FOUND)
    np.testing.assert_allclose(obs_far[:2], [1.0, -0.2])
    np.testing.assert_allclose(obs_held[:2], [0.3, -0.2])
    assert obs_far[2] == pytest.approx(0.0, abs=1e-12) and not far.visible
    # a new episode that starts lost: the neutral far-centre view in both conventions
    fresh = perception.FeatureTracker(CAM, dataclasses.replace(TASK, lost_fx_far=True))
    np.testing.assert_allclose(fresh.start(0.0, perception.NOT_FOUND)[:2], [1.0, 0.0])
