"""The instruments' pure physics (garbi_hil.core.instruments), checked against figures
worked out by hand."""

from __future__ import annotations

import math

import pytest

from garbi_hil.core import instruments as ins


def test_pressure_is_hydrostatic_and_inverts_to_depth():
    fresh = ins.WaterParams()
    assert ins.pressure_pa(0.0, fresh) == 101_325.0
    assert ins.pressure_pa(-1.0, fresh) == 101_325.0  # above the surface: air
    assert ins.pressure_pa(10.0, fresh) == pytest.approx(101_325.0 + 997.0 * 9.80665 * 10)
    sea = ins.WaterParams(density_kgpm3=1025.0)
    assert ins.pressure_pa(10.0, sea) > ins.pressure_pa(10.0, fresh)
    for depth in (0.0, 0.37, 12.5, 300.0):
        assert ins.depth_from_pressure_m(ins.pressure_pa(depth, sea), sea) == \
            pytest.approx(depth, abs=1e-9)


def test_battery_current_follows_the_thrust_and_drains_the_charge():
    b = ins.BatteryParams()
    idle = ins.thruster_current_a((0.0, 0.0), b)
    assert idle == b.idle_current_a
    half, full = (ins.thruster_current_a((f, f), b) for f in (0.5, 1.0))
    assert idle < half < full == pytest.approx(idle + 2 * b.thruster_full_current_a)
    assert ins.thruster_current_a((-0.5, 0.5), b) == half  # reverse thrust draws too
    assert ins.thruster_current_a((3.0, 0.0), b) == ins.thruster_current_a((1.0, 0.0), b)
    # 10 A for 360 s is 1000 mAh; the voltage sags by I R under load
    state = ins.battery_step(ins.BatteryState(), 10.0, 360.0, b)
    assert state.consumed_mah == pytest.approx(1000.0)
    used = 1000.0 / b.capacity_mah
    ocv = b.cells * (b.cell_full_v - used * (b.cell_full_v - b.cell_empty_v))
    assert ins.open_circuit_v(1000.0, b) == pytest.approx(ocv)
    assert state.voltage_v == pytest.approx(ocv - 10.0 * b.internal_resistance_ohm)
    assert state.consumed_wh == pytest.approx(state.voltage_v * 10.0 * 0.1)
    assert ins.remaining_pct(state, b) == round(100 * (1 - 1000 / 18000))
    rested = ins.battery_step(state, 0.0, 1.0, b)
    assert rested.voltage_v > state.voltage_v  # no load, no sag
    empty = ins.BatteryState(consumed_mah=2 * b.capacity_mah)
    assert ins.remaining_pct(empty, b) == 0
    assert ins.open_circuit_v(empty.consumed_mah, b) == pytest.approx(b.cells * b.cell_empty_v)


def test_local_offsets_become_latitude_and_longitude():
    origin = ins.GeoOrigin(lat_deg=60.0, lon_deg=10.0, alt_m=2.0)
    lat, lon, alt = ins.ned_to_geodetic(0.0, 0.0, 0.0, origin)
    assert (lat, lon, alt) == (60.0, 10.0, 2.0)
    # one degree of latitude is 2 pi R / 360, about 111.3 km
    lat, lon, _ = ins.ned_to_geodetic(111_319.49, 0.0, 0.0, origin)
    assert lat == pytest.approx(61.0, abs=1e-6) and lon == 10.0
    # at 60 degrees a degree of longitude is half as long
    lat, lon, alt = ins.ned_to_geodetic(0.0, 111_319.49 / 2, 3.0, origin)
    assert lon == pytest.approx(11.0, abs=1e-6) and lat == 60.0 and alt == -1.0


def test_the_accelerometer_feels_the_turn_and_gravity():
    ax, ay, az = ins.body_specific_force(0.5, 2.0, 0.25)
    assert (ax, ay) == (0.5, 0.5) and az == -ins.GRAVITY_MPS2
    assert ins.body_specific_force(0.0, 1.0, -0.1)[1] == pytest.approx(-0.1)
    assert math.isclose(ins.body_specific_force(0.0, 0.0, 3.0)[1], 0.0)
