"""What the vehicle's instruments would read, as pure functions of the simulated state.

The emulator's telemetry (pressure sensors, battery, geodetic position, IMU) is derived
here from the 2-DOF state, so every figure a ground station shows follows from it:

* depth and pressure: hydrostatics, ``p = p_atm + rho g depth`` (:func:`pressure_pa`);
* the battery: open-circuit voltage falling linearly with the charge used, sagging by
  ``I R``; the current is the idle draw plus each thruster's draw, which grows with
  ``|fraction|**1.5`` (thruster power goes as thrust to the 3/2) (:func:`battery_step`);
* geodetic position: the local north/east offset from an origin, on a sphere of the
  WGS-84 equatorial radius (flat-earth, fine over the world's +-1000 m box)
  (:func:`ned_to_geodetic`);
* the IMU: specific force in the body frame from the surge acceleration and the turn
  (:func:`body_specific_force`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY_MPS2 = 9.80665
EARTH_RADIUS_M = 6_378_137.0
"""WGS-84 equatorial radius [m]."""


@dataclass(frozen=True)
class WaterParams:
    density_kgpm3: float = 997.0
    """Water density [kg/m^3]; fresh water at 25 degC (sea water is about 1025)."""
    atmospheric_pa: float = 101_325.0
    """Air pressure at the surface [Pa]."""
    temperature_c: float = 15.0
    """Water temperature [degC]."""
    enclosure_temperature_c: float = 30.0
    """Temperature inside the electronics enclosure (the internal barometer) [degC]."""


def pressure_pa(depth_m: float, water: WaterParams) -> float:
    """Absolute pressure [Pa] at ``depth_m`` [m, positive down; above 0 it is air]."""
    return water.atmospheric_pa + water.density_kgpm3 * GRAVITY_MPS2 * max(0.0, depth_m)


def depth_from_pressure_m(pressure: float, water: WaterParams) -> float:
    """The depth [m] an absolute pressure [Pa] means (the inverse of :func:`pressure_pa`)."""
    return (pressure - water.atmospheric_pa) / (water.density_kgpm3 * GRAVITY_MPS2)


@dataclass(frozen=True)
class BatteryParams:
    """A 4-cell lithium-ion pack with BlueROV2-class thrusters (nominal placeholders, not
    GARBI's measured figures)."""

    cells: int = 4
    cell_full_v: float = 4.1
    """Open-circuit cell voltage when full [V]."""
    cell_empty_v: float = 3.2
    """Open-circuit cell voltage when the capacity is used up [V]."""
    capacity_mah: float = 18_000.0
    """Usable capacity [mAh] (ArduPilot's BATT_CAPACITY)."""
    internal_resistance_ohm: float = 0.02
    """Pack resistance [ohm]: the voltage sag is current times this."""
    idle_current_a: float = 1.5
    """Electronics and camera with the thrusters at neutral [A]."""
    thruster_full_current_a: float = 12.0
    """One thruster's draw at full command [A]."""


@dataclass(frozen=True)
class BatteryState:
    consumed_mah: float = 0.0
    """Charge drawn since start-up [mAh]."""
    consumed_wh: float = 0.0
    """Energy drawn since start-up [Wh]."""
    current_a: float = 0.0
    """Present current [A]."""
    voltage_v: float = 0.0
    """Present terminal voltage [V] (0 before the first step)."""


def thruster_current_a(fractions: tuple[float, ...], battery: BatteryParams) -> float:
    """Current [A] for thruster commands (fractions of full, signed): idle plus each
    thruster's ``full * |f|**1.5``."""
    return battery.idle_current_a + sum(
        battery.thruster_full_current_a * min(1.0, abs(f)) ** 1.5 for f in fractions)


def open_circuit_v(consumed_mah: float, battery: BatteryParams) -> float:
    """Open-circuit pack voltage [V] after ``consumed_mah``, linear in the charge used."""
    used = min(1.0, max(0.0, consumed_mah / battery.capacity_mah))
    cell = battery.cell_full_v - used * (battery.cell_full_v - battery.cell_empty_v)
    return battery.cells * cell


def battery_step(state: BatteryState, current_a: float, dt_s: float,
                 battery: BatteryParams) -> BatteryState:
    """The battery after drawing ``current_a`` [A] for ``dt_s`` [s]: the charge used, and
    the terminal voltage at the end of the interval."""
    consumed = state.consumed_mah + current_a * dt_s / 3.6
    voltage = open_circuit_v(consumed, battery) - current_a * battery.internal_resistance_ohm
    return BatteryState(consumed_mah=consumed,
                        consumed_wh=state.consumed_wh + voltage * current_a * dt_s / 3600.0,
                        current_a=current_a, voltage_v=voltage)


def remaining_pct(state: BatteryState, battery: BatteryParams) -> int:
    """Capacity left [%], 0..100."""
    return int(round(100.0 * max(0.0, 1.0 - state.consumed_mah / battery.capacity_mah)))


@dataclass(frozen=True)
class GeoOrigin:
    """Where the local NED origin is on Earth (ArduPilot SITL's SIM_OPOS_*)."""

    lat_deg: float = 41.3851
    """Latitude [deg] (default: off Barcelona)."""
    lon_deg: float = 2.1734
    """Longitude [deg]."""
    alt_m: float = 0.0
    """Altitude of the water surface above mean sea level [m]."""


def ned_to_geodetic(north_m: float, east_m: float, down_m: float,
                    origin: GeoOrigin) -> tuple[float, float, float]:
    """(lat [deg], lon [deg], alt [m above MSL]) of a local NED point."""
    lat = origin.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(
        east_m / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return lat, lon, origin.alt_m - down_m


def body_specific_force(surge_accel_mps2: float, surge_mps: float,
                        yaw_rate_rps: float) -> tuple[float, float, float]:
    """What an accelerometer on a level vehicle reads [m/s^2, body x fwd, y right, z down]:
    the surge acceleration, the centripetal ``u r`` of the turn, and -g (it feels the
    support against gravity)."""
    return surge_accel_mps2, surge_mps * yaw_rate_rps, -GRAVITY_MPS2
