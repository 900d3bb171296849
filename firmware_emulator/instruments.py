"""The emulated instruments: what they see beyond the 2-DOF state, and what they carry from
one control period to the next.

:class:`InstrumentSettings` is what the parameters ``SIM_DEPTH_M``, ``SIM_WATER_TEMP``,
``SIM_OPOS_LAT``, ``SIM_OPOS_LNG`` and ``BATT_CAPACITY`` set; :class:`Instruments` is the
battery's charge and the IMU's surge acceleration, advanced once per control period. The
physics of each is :mod:`garbi_hil.core.instruments`; the messages that carry them are
:mod:`~firmware_emulator.telemetry`'s.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from garbi_hil.core import instruments as ins
from garbi_hil.core.params import VehicleParams
from garbi_hil.core.vehicle import VehicleState


@dataclass
class InstrumentSettings:
    """What the instruments see beyond the 2-DOF state (parameters SIM_DEPTH_M,
    SIM_WATER_TEMP, SIM_OPOS_LAT, SIM_OPOS_LNG, BATT_CAPACITY)."""

    depth_m: float = 0.0
    """The vehicle's fixed depth [m] (the model has no heave axis; 0 = at the surface)."""
    water: ins.WaterParams = field(default_factory=ins.WaterParams)
    origin: ins.GeoOrigin = field(default_factory=ins.GeoOrigin)
    battery: ins.BatteryParams = field(default_factory=ins.BatteryParams)
    video_uri: str = "udp://127.0.0.1:5600"
    """Where the camera component says the RTP H.264 stream is (VIDEO_STREAM_INFORMATION)."""

    # parameter access: flat names for the table (parameters.INSTRUMENTS rows)
    @property
    def water_temp_c(self) -> float:
        return self.water.temperature_c

    @water_temp_c.setter
    def water_temp_c(self, value: float) -> None:
        self.water = replace(self.water, temperature_c=value)

    @property
    def origin_lat_deg(self) -> float:
        return self.origin.lat_deg

    @origin_lat_deg.setter
    def origin_lat_deg(self, value: float) -> None:
        self.origin = replace(self.origin, lat_deg=value)

    @property
    def origin_lon_deg(self) -> float:
        return self.origin.lon_deg

    @origin_lon_deg.setter
    def origin_lon_deg(self, value: float) -> None:
        self.origin = replace(self.origin, lon_deg=value)

    @property
    def capacity_mah(self) -> float:
        return self.battery.capacity_mah

    @capacity_mah.setter
    def capacity_mah(self, value: float) -> None:
        self.battery = replace(self.battery, capacity_mah=value)


def thrust_fractions(vehicle: VehicleState, params: VehicleParams) -> tuple[float, float]:
    """The thrusters' present thrust as fractions of full (after their lag)."""
    full = params.thruster_max_force_n or 1.0
    return vehicle.thrust_port_n / full, vehicle.thrust_stbd_n / full


class Instruments:
    """What the instruments carry between control periods: the battery, and the surge
    acceleration the IMU sees."""

    def __init__(self, settings: InstrumentSettings):
        self.settings = settings
        self.battery = ins.BatteryState()
        self.surge_accel_mps2 = 0.0
        self._last_us: int | None = None
        self._last_surge = 0.0

    def advance(self, time_us: int, vehicle: VehicleState, params: VehicleParams) -> None:
        """The battery drains and the IMU sees the surge acceleration over the time since
        the last call (once per control period)."""
        last, self._last_us = self._last_us, time_us
        current = ins.thruster_current_a(thrust_fractions(vehicle, params),
                                         self.settings.battery)
        if last is None or time_us <= last:
            self._last_surge = vehicle.surge_mps
            self.battery = ins.battery_step(self.battery, current, 0.0, self.settings.battery)
            return
        dt = (time_us - last) / 1e6
        self.surge_accel_mps2 = (vehicle.surge_mps - self._last_surge) / dt
        self._last_surge = vehicle.surge_mps
        self.battery = ins.battery_step(self.battery, current, dt, self.settings.battery)
