"""Pure pieces of the emulator: renderer vs core camera geometry, the simulated clock,
mismatch presets, the failsafe state machine and the parameter table."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from firmware_emulator import mismatch
from firmware_emulator.failsafe import ArmingState, FailsafeConfig
from firmware_emulator.parameters import ParamRow, ParamTable
from firmware_emulator.renderer import Renderer, RenderOptions, red_mask, segment_red_sphere
from firmware_emulator.vehicle_sim import VehicleSim
from garbi_hil.core.camera import view_from_image, view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.task import target_from_polar
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.core.vehicle import step as core_step

P = GarbiParams()

FX_TOL = 0.03
"""|f_x(segmented) - f_x(analytic)|: about 1.2 px of radius (df_x/dr = 0.025 per px)."""
FY_TOL = 0.01
"""|f_y(segmented) - f_y(analytic)|: about 1.5 px of centre (df_y/du = 0.0068 per px)."""


def through_jpeg(renderer, state, target):
    data = renderer.render_jpeg(state, target)
    assert data[:2] == b"\xff\xd8"
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


@pytest.mark.parametrize("options", [RenderOptions(), RenderOptions(noise_std=8.0),
                                     RenderOptions(blur_sigma_px=0.8, light_gain=0.8)])
def test_segmentation_recovers_the_analytic_features(options):
    """A reference tracker (HSV threshold, largest contour, minEnclosingCircle, then
    core.view_from_image) on the JPEG matches core.view_target within FX_TOL, FY_TOL for a
    fully visible target anywhere from 1 m to 10 m."""
    renderer = Renderer(P.camera, P.task, options, seed=3)
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(60):
        robot = VehicleState(x_m=rng.uniform(-3, 3), y_m=rng.uniform(-3, 3),
                             heading_rad=rng.uniform(-math.pi, math.pi))
        distance = rng.uniform(1.0, 10.0)
        bearing = rng.uniform(-0.8, 0.8) * P.camera.half_hfov_rad  # disc fully inside
        target = target_from_polar(robot, bearing, distance, P)
        u, r = segment_red_sphere(through_jpeg(renderer, robot, target))
        fx, fy = view_from_image(u, r, P.camera, P.task)
        view = view_target(robot, target, P.camera, P.task)
        errors.append((fx - view.fx, fy - view.fy))
    errors = np.abs(np.array(errors))
    assert errors[:, 0].max() < FX_TOL, errors[:, 0].max()
    assert errors[:, 1].max() < FY_TOL, errors[:, 1].max()


def test_sphere_at_the_edge_is_cut_and_behind_is_invisible():
    renderer = Renderer(P.camera, P.task, seed=1)
    robot = VehicleState()
    # centre just inside the right edge: the disc is cut at the last column
    bearing = math.atan((P.camera.image_width_px / 2 - 5) / P.camera.focal_length_px)
    mask = red_mask(renderer.render(robot, target_from_polar(robot, bearing, 1.5, P)))
    cols = np.nonzero(mask.any(axis=0))[0]
    assert cols.max() == P.camera.image_width_px - 1
    rows = np.nonzero(mask.any(axis=1))[0]
    assert rows.size > cols.size  # taller than wide: part of it is outside
    # behind the camera, or outside the field of view: no red at all
    for b in (math.pi, 1.2):
        assert not red_mask(renderer.render(robot, target_from_polar(robot, b, 2.0, P))).any()


def test_render_is_deterministic_and_options_change_the_image():
    robot = VehicleState()
    target = target_from_polar(robot, 0.1, 2.0, P)
    a = Renderer(P.camera, P.task, seed=4)
    b = Renderer(P.camera, P.task, seed=4)
    assert [a.render_jpeg(robot, target) for _ in range(3)] == [
        b.render_jpeg(robot, target) for _ in range(3)]
    plain = Renderer(P.camera, P.task, RenderOptions(noise_std=0.0), seed=4).render(robot, target)
    murky = Renderer(P.camera, P.task, RenderOptions(noise_std=0.0, turbidity_per_m=1.0),
                     seed=4).render(robot, target)
    u = int(160 + P.camera.focal_length_px * math.tan(0.1))
    assert murky[120, u, 2] < plain[120, u, 2]  # the red fades into the water
    assert red_mask(plain).sum() > 0
    # vignetting: corners darker than the centre of the water
    assert plain[2, 2].astype(int).sum() < plain[120, 20].astype(int).sum()


def test_vehicle_sim_clock_camera_schedule_and_partial_states():
    sim = VehicleSim(P, seed=0)
    first = sim.captures_until(sim.time_us)
    assert [c.time_us for c in first] == [0]
    sim.latch(0.5, 0.3)
    times = []
    for _ in range(10):
        caps = sim.captures_until(sim.time_us + sim.period_us)
        before = sim.vehicle
        for c in caps:
            expected = core_step(before, 0.5, 0.3, (c.time_us - sim.time_us) / 1e6, P.vehicle)
            assert c.vehicle == expected
        sim.step()
        times += [c.time_us for c in caps]
    assert times == [80_000 * k for k in range(1, 13)]  # 12.5 Hz over 1 s
    # the committed trajectory is exactly core.vehicle.step, period after period
    ref = VehicleState()
    for _ in range(10):
        ref = core_step(ref, 0.5, 0.3, 0.1, P.vehicle)
    assert sim.vehicle == ref
    assert sim.time_us == 1_000_000 and sim.step_count == 10
    # a reset restarts the camera phase at the reset instant
    sim.place(VehicleState(), (2.0, 0.0))
    assert [c.time_us for c in sim.captures_until(sim.time_us)] == [1_000_000]
    assert sim.next_capture_us() == 1_080_000 and sim.reset_count == 1
    assert sim.truth()["episode_step"] == 0


def test_mismatch_presets_files_and_command_latency(tmp_path):
    heavy = mismatch.load("heavy")
    assert heavy.apply(P).vehicle.surge_mass_kg == pytest.approx(1.3 * P.vehicle.surge_mass_kg)
    assert heavy.apply(P).vehicle.yaw_inertia == pytest.approx(1.3 * P.vehicle.yaw_inertia)
    weak = mismatch.load("weak-thrusters,dead-band")
    assert weak.apply(P).vehicle.thruster_max_force_n == pytest.approx(0.7 * 165.0)
    assert weak.apply(P).vehicle.thruster_dead_band == 0.1
    assert mismatch.load("camera-noise").camera_noise_std > 0
    assert mismatch.load("latency-100ms").camera_latency_s == 0.1
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"drag_scale": 2.0, "frame_drop_prob": 0.25}))
    both = mismatch.load(str(path))
    assert (both.drag_scale, both.frame_drop_prob) == (2.0, 0.25)
    path.write_text(json.dumps({"mass": 2.0}))
    for bad in ("nope", str(path), str(tmp_path / "missing.json")):
        with pytest.raises(ValueError):
            mismatch.load(bad)
    with pytest.raises(ValueError):
        mismatch.Mismatch(frame_drop_prob=1.5)
    # one period of command latency: the command acts one step later
    sim = VehicleSim(P, mismatch.load("command-latency-100ms"), seed=0)
    sim.latch(1.0, 0.0)
    sim.step()
    assert sim.vehicle.surge_mps == 0.0
    sim.latch(1.0, 0.0)
    sim.step()
    assert sim.vehicle.surge_mps > 0.0
    # frame drops are drawn from the seed
    drops = [c.dropped for c in _captures(VehicleSim(P, mismatch.load("frame-drops"), 3))]
    again = [c.dropped for c in _captures(VehicleSim(P, mismatch.load("frame-drops"), 3))]
    assert drops == again and 0 < sum(drops) < len(drops)


def _captures(sim, n=100):
    out = []
    for _ in range(n):
        out += sim.captures_until(sim.time_us + sim.period_us)
        sim.step()
    return out


def test_failsafe_state_machine_with_explicit_times():
    s = ArmingState(FailsafeConfig())
    assert s.config.pilot_timeout_s == 3.0  # ArduSub's FS_PILOT_TIMEOUT
    assert s.arm(0.0) == (True, "") and s.status == "active"
    assert s.update(2.9) == [] and s.thrust_enabled
    events = s.update(3.01)
    assert [e.text for e in events] == ["Lost manual control, thrusters neutral"]
    assert s.armed and not s.thrust_enabled and s.status == "critical"
    assert s.update(4.0) == []  # reported once
    s.on_gcs_heartbeat(4.0)  # a heartbeat does not feed the pilot-input failsafe
    assert s.pilot_failsafe
    assert s.on_pilot_input(4.1)[0].text == "Manual control regained" and s.thrust_enabled
    # GCS: only after a heartbeat was seen; disarms after the timeout
    s.on_pilot_input(8.5)
    assert s.update(8.95) == []  # last GCS heartbeat at 4.0 s, timeout 5 s
    s.on_pilot_input(8.96)  # pilot input does not feed the GCS failsafe
    assert [e.text for e in s.update(9.01)] == ["GCS failsafe: no GCS heartbeat, disarming"]
    assert not s.armed and s.status == "critical"
    assert s.prearm_failure(9.2) == s.arm(9.2)[1] and "GCS" in s.prearm_failure(9.2)
    ok, reason = s.arm(9.2)
    assert not ok and "GCS" in reason
    s.on_gcs_heartbeat(10.0)
    assert s.prearm_failure(10.0) == ""
    assert s.arm(10.0)[0]
    never = ArmingState(FailsafeConfig(pilot_action=0))
    never.arm(0.0)
    assert never.update(100.0) == [] and never.armed  # no GCS seen: no GCS failsafe


class DictStore:
    """A ParamStore over a dict, refusing values of 7 from anyone but system 9."""

    def __init__(self):
        self.values = {"a": 1.0, "b": 3}

    def get(self, row):
        return self.values[row.attr]

    def check(self, row, value, source):
        return "seven is special" if value == 7.0 and source != 9 else ""

    def put(self, row, value):
        self.values[row.attr] = value


def test_param_table_limits_types_and_read_only():
    store = DictStore()
    table = ParamTable([ParamRow("A", "g", "a", 0.0, 10.0),
                        ParamRow("B", "g", "b", integer=True, writable=False)], store)
    assert table.set("A", 2.5) == (0, "") and store.values["a"] == 2.5
    assert table.set("A", 0.1)[1] == "" and table.value(0) == pytest.approx(0.1)
    assert table.value(0) == store.values["a"]  # stored as float32: reads back exactly
    for value in (11.0, float("nan"), float("inf"), 1e39, True):
        assert table.set("A", value)[1]
    assert table.set("A", 7.0) == (0, "seven is special") and store.values["a"] != 7.0
    assert table.set("A", 7.0, source=9) == (0, "") and store.values["a"] == 7.0
    assert table.set("B", 4)[1] == "B is read-only"
    assert table.set("C", 1)[0] is None
    assert table.rows[1].param_type == 6 and table.rows[0].param_type == 9


@pytest.mark.parametrize("options", [RenderOptions(noise_std=0.0), RenderOptions(noise_std=7.5),
                                     RenderOptions(light_gain=0.7, blur_sigma_px=0.6),
                                     RenderOptions(turbidity_per_m=0.4, noise_std=1.0)])
def test_changing_options_gives_exactly_a_fresh_renderer(options):
    """``with_options`` (what a PARAM_SET of CAM_* does, cheaply) renders exactly what a new
    Renderer with those options and the same seed renders: same pixels, same noise stream."""
    robot = VehicleState(x_m=0.2, heading_rad=-0.1)
    target = target_from_polar(robot, 0.15, 2.5, P)
    base = Renderer(P.camera, P.task, RenderOptions(noise_std=3.0), seed=9)
    base.render_jpeg(robot, target)  # a used renderer: its stream has moved on
    changed = base.with_options(options)
    fresh = Renderer(P.camera, P.task, options, seed=9)
    assert changed.basis is base.basis  # the noise draws are shared, not redrawn
    assert [changed.render_jpeg(robot, target) for _ in range(30)] == [
        fresh.render_jpeg(robot, target) for _ in range(30)]
