"""The pure core: dynamics, camera geometry, task rules and the Savitzky-Golay filter."""

import math

import numpy as np
import pytest
from scipy.signal import savgol_coeffs

from garbi_hil.core import camera, task, vehicle
from garbi_hil.core.params import GarbiParams, TaskParams, VehicleParams
from garbi_hil.core.savgol import StreamingDerivative, derivative_weights, uniform_weights

P = GarbiParams()


def settle(surge, yaw, seconds=30.0, params=P.vehicle):
    state = vehicle.VehicleState()
    for _ in range(int(seconds / 0.1)):
        state = vehicle.step(state, surge, yaw, 0.1, params)
    return state


def test_full_thrust_reaches_about_three_knots():
    state = settle(1.0, 0.0)
    assert state.surge_mps == pytest.approx(vehicle.top_speed_mps(P.vehicle), rel=1e-6)
    assert 1.45 < state.surge_mps < 1.6  # docs/task.md: about 1.5 m/s at full thrust
    assert state.heading_rad == pytest.approx(0.0)
    assert state.x_m > 30.0 and state.y_m == pytest.approx(0.0)


def test_positive_yaw_turns_to_starboard_and_allocation_is_symmetric():
    right, left = settle(0.0, 0.3, 2.0), settle(0.0, -0.3, 2.0)
    assert right.yaw_rate_rps > 0.0 and right.heading_rad > 0.0
    assert left.heading_rad == pytest.approx(-right.heading_rad)
    assert right.surge_mps == pytest.approx(0.0, abs=1e-12)
    assert vehicle.thruster_fractions(0.5, 0.3, P.vehicle) == pytest.approx((0.8, 0.2))
    assert vehicle.thruster_fractions(1.0, 1.0, P.vehicle) == (1.0, 0.0)  # saturation


def test_thruster_lag_is_first_order():
    state = vehicle.step(vehicle.VehicleState(), 0.5, 0.0, 0.15, P.vehicle)
    # After one time constant a first-order lag has covered 1 - 1/e of the step.
    expected = 0.5 * P.vehicle.thruster_max_force_n * (1 - math.exp(-1))
    assert state.thrust_port_n == pytest.approx(expected, rel=1e-9)


def test_dead_band_suppresses_small_commands():
    params = VehicleParams(thruster_dead_band=0.25)
    state = vehicle.step(vehicle.VehicleState(), 0.2, 0.0, 1.0, params)
    assert state.surge_mps == 0.0 and state.thrust_port_n == 0.0


def test_taylor_rotation_matches_trig():
    for turn in (-0.049, -1e-3, 0.0, 2e-3, 0.0499, 0.3):
        c, s = vehicle.rotate(math.cos(0.7), math.sin(0.7), turn)
        assert c == pytest.approx(math.cos(0.7 + turn), abs=1e-14)
        assert s == pytest.approx(math.sin(0.7 + turn), abs=1e-14)


def view_at(bearing_deg, distance):
    robot = vehicle.VehicleState()
    target = task.target_from_polar(robot, math.radians(bearing_deg), distance, P)
    return camera.view_target(robot, target, P.camera, P.task)


def test_fx_ends_of_range():
    assert view_at(0, P.task.size_max_distance_m).fx == pytest.approx(0.0, abs=1e-12)
    assert view_at(0, P.task.size_min_distance_m).fx == pytest.approx(1.0, abs=1e-12)
    assert view_at(0, 0.5).fx == 0.0  # closer than the largest size: clipped
    assert view_at(0, 30.0).fx == 1.0  # farther than the smallest size: clipped
    near, far = camera.goal_distance_window_m(P.task)
    assert near == pytest.approx(1.22, abs=0.01) and far == pytest.approx(1.56, abs=0.01)


def test_fy_ends_of_range_and_visibility():
    half = P.camera.horizontal_fov_deg / 2
    assert view_at(half, 2.0).fy == pytest.approx(1.0)
    assert view_at(-half, 2.0).fy == pytest.approx(-1.0)
    assert view_at(half - 0.01, 2.0).visible
    assert not view_at(half + 0.01, 2.0).visible
    assert not view_at(180.0, 2.0).visible  # behind the camera
    assert view_at(10, 2.0).fy > 0  # starboard is positive


@pytest.mark.parametrize(("fx", "fy", "visible", "expected"), [
    (0.3, 0.0, True, 0.0),
    (0.2001, 0.1999, True, 0.0),
    (0.3999, -0.1999, True, 0.0),
    (0.2, 0.0, True, -1.0),       # window is open at both ends
    (0.4, 0.0, True, -1.0),
    (0.3, 0.2, True, -1.0),
    (0.3, -0.2, True, -1.0),
    (0.8, 0.9, True, -1.0),       # |fy| = 0.9 is not yet "almost out"
    (0.8, 0.9001, True, -20.0),
    (0.8, -0.95, True, -20.0),
    (0.3, 0.0, False, -1.0),      # lost
])
def test_reward_at_window_edges(fx, fy, visible, expected):
    assert task.reward(fx, fy, visible, P.task) == expected


def test_lost_reward_is_a_parameter():
    assert task.reward(0.3, 0.0, False, TaskParams(reward_lost=-20.0)) == -20.0


def test_reset_distribution_stays_in_view():
    rng = np.random.default_rng(0)
    for _ in range(500):
        robot, target = task.reset_from_uniforms(rng.random(), rng.random(), P)
        view = camera.view_target(robot, target, P.camera, P.task)
        assert view.visible
        assert P.task.reset_distance_min_m <= view.distance_m <= P.task.reset_distance_max_m


def test_image_projection_round_trip():
    for bearing, distance in ((0, 1.4), (20, 2.0), (-27, 5.0)):
        view = view_at(bearing, distance)
        forward = distance * math.cos(math.radians(bearing))
        starboard = distance * math.sin(math.radians(bearing))
        u, v, radius = camera.project_to_image(forward, starboard, P.camera, P.task)
        fx, fy = camera.view_from_image(u, radius, P.camera, P.task)
        assert (fx, fy) == pytest.approx((view.fx, view.fy), abs=1e-12)
        assert v == P.camera.image_height_px / 2


def test_savgol_uniform_weights_equal_scipy():
    for window, order, dt in ((5, 1, 0.1), (7, 2, 0.08), (9, 3, 0.1)):
        expected = savgol_coeffs(window, order, deriv=1, delta=dt, pos=window - 1, use="dot")
        assert uniform_weights(window, order, dt) == pytest.approx(expected, abs=1e-9)


def test_savgol_on_a_ramp_uniform_and_irregular():
    slope = 0.37
    filt = StreamingDerivative(5, 1, 0.1)
    filt.reset(0.0, [0.0, 1.0])
    # Uniform samples of a ramp: after the window fills, the derivative is exact.
    for k in range(1, 12):
        d = filt.push(0.1 * k, [slope * 0.1 * k, 1.0 - 2 * slope * 0.1 * k])
    assert d == pytest.approx([slope, -2 * slope], abs=1e-12)
    # Irregular 12.5 Hz-like timestamps with jitter: still exact on a ramp.
    rng = np.random.default_rng(1)
    times = np.cumsum(0.08 + 0.02 * rng.random(10))
    filt = StreamingDerivative(5, 1, 0.08)
    filt.reset(times[0], [slope * times[0]])
    for t in times[1:]:
        d = filt.push(t, [slope * t])
    assert d == pytest.approx([slope], abs=1e-12)
    # And on a uniform grid the timestamped weights equal scipy's.
    w = derivative_weights(np.arange(5) * 0.1, 1)
    expected = savgol_coeffs(5, 1, deriv=1, delta=0.1, pos=4, use="dot")
    assert w == pytest.approx(expected, abs=1e-9)


def test_savgol_reset_gives_zero_derivative_and_rejects_time_going_back():
    filt = StreamingDerivative(5, 1, 0.1)
    assert filt.reset(3.0, [0.4, -0.2]) == pytest.approx([0.0, 0.0])
    assert filt.push(3.1, [0.4, -0.2]) == pytest.approx([0.0, 0.0], abs=1e-12)
    with pytest.raises(ValueError):
        filt.push(3.05, [0.0, 0.0])
