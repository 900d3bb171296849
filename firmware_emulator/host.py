"""What the emulator's rooms may ask of the vehicle that hosts them: the emulator's own loop,
written down.

:class:`~firmware_emulator.emulator.Emulator` owns the world, the clock and the links, and
hands itself to the rooms that serve the links. Each room is typed against the narrowest
protocol here and uses nothing else of it (``tests/emulator/test_emulator_host.py`` checks
both: every ``emu.<name>`` a room uses is declared, and the Emulator satisfies them):

* :class:`VehicleView`, read-only: what the telemetry (:mod:`~firmware_emulator.telemetry`)
  reports: the simulated world (:class:`SimView`), arming (:class:`ArmingView`), the mode,
  the pilot's input and the vehicle's Zenoh keys.
* :class:`VehicleHost`: a :class:`VehicleView` plus what MAVLink in
  (:mod:`~firmware_emulator.dispatch`, :mod:`~firmware_emulator.commands`) and the Zenoh
  queries (:mod:`~firmware_emulator.queries`) may do: feed the GCS failsafe, drive
  (manual control, pilot override), arm, disarm, set the mode, start an episode, read the
  parameter table and the vehicle's clock (TIMESYNC).
* :class:`ParamHost`: where each parameter group lives (:mod:`~firmware_emulator.
  param_store`): the failsafe settings, the simulated model, the rendering, the link
  policy and the telemetry's instruments and stream rates, all writable.

Only leaf modules are imported here, so that every room can import this one.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from firmware_emulator.failsafe import ArmingState
from firmware_emulator.instruments import InstrumentSettings
from firmware_emulator.mismatch import Mismatch
from firmware_emulator.modes import Mode
from firmware_emulator.parameters import ParamTable
from firmware_emulator.renderer import RenderOptions
from garbi_hil.contract.messages import ResetRequest
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState


@runtime_checkable
class SimView(Protocol):
    """The simulated world, read only (a :class:`~firmware_emulator.vehicle_sim.VehicleSim`)."""

    @property
    def vehicle(self) -> VehicleState: ...

    @property
    def params(self) -> GarbiParams:
        """The model the physics runs (nominal with the mismatch applied)."""

    @property
    def nominal(self) -> GarbiParams:
        """The model as designed (what the camera calibration and the task describe)."""

    @property
    def time_us(self) -> int:
        """Simulated time [us]."""

    @property
    def period_us(self) -> int:
        """One control period [us]."""

    def thruster_fractions(self) -> tuple[float, float]:
        """Commanded port/starboard fractions of full thrust."""


@runtime_checkable
class ArmingView(Protocol):
    """Arming and failsafes, read only (a :class:`~firmware_emulator.failsafe.ArmingState`)."""

    @property
    def armed(self) -> bool: ...

    @property
    def status(self) -> str:
        """"standby", "active" or "critical" (HEARTBEAT system_status)."""

    @property
    def fault(self) -> str | None:
        """Why the physics refused a step (None: no fault)."""

    def prearm_failure(self, now_s: float, force: bool = False) -> str:
        """Why an arm would be refused now ("" if it would not)."""


@runtime_checkable
class VehicleView(Protocol):
    """The vehicle as the telemetry reports it: nothing here changes anything."""

    @property
    def sim(self) -> SimView: ...

    @property
    def arming(self) -> ArmingView: ...

    @property
    def mode(self) -> Mode: ...

    @property
    def pilot_cmd(self) -> tuple[float, float]:
        """The pilot's (surge, yaw) in [-1, 1] as last received (neutral while disarmed)."""

    @property
    def keys(self) -> VehicleKeys: ...


@runtime_checkable
class VehicleHost(VehicleView, Protocol):
    """The vehicle as MAVLink in and the Zenoh queries drive it. Times ``now_s`` are
    monotonic seconds."""

    @property
    def params(self) -> ParamTable: ...

    resets_refused: int
    """``sim/reset`` requests refused as bad input (counted by the query answerer)."""

    def uptime_ns(self) -> int:
        """Nanoseconds since boot on the monotonic clock (TIMESYNC)."""

    def gcs_heartbeat(self, now_s: float) -> None:
        """A HEARTBEAT from the configured GCS: it feeds the GCS failsafe."""

    def manual_control(self, surge: float, yaw: float, now_s: float) -> None:
        """A valid MANUAL_CONTROL from the GCS (in lockstep it also advances the world)."""

    def pilot_override(self, surge: float | None, yaw: float | None, now_s: float) -> None:
        """Pilot input from the GCS; None leaves an axis as it is."""

    def arm(self, now_s: float, force: bool = False) -> tuple[bool, str]:
        """(armed, why not)."""

    def disarm(self, reason: str) -> None: ...

    def set_mode(self, number) -> tuple[bool, str]:
        """(changed, why not) for an ArduSub mode number."""

    def reset(self, request: ResetRequest) -> dict:
        """Start a new episode; returns the ``sim/state`` after it."""


@runtime_checkable
class SimParams(Protocol):
    """The simulated model as the parameter table changes it."""

    params: GarbiParams
    mismatch: Mismatch

    @property
    def nominal(self) -> GarbiParams: ...

    @property
    def vehicle(self) -> VehicleState: ...


@runtime_checkable
class RenderSettings(Protocol):
    """The camera's rendering options (a :class:`~firmware_emulator.camera.CameraPipeline`)."""

    @property
    def options(self) -> RenderOptions: ...

    def set_options(self, options: RenderOptions) -> None: ...


@runtime_checkable
class StreamRates(Protocol):
    """Each link's ``SRn_<GROUP>`` rates (a :class:`~firmware_emulator.streams.Streams`)."""

    def group_rate(self, link_id: int, name: str) -> int: ...

    def set_group_rate(self, link_id: int, name: str, hz: int) -> None: ...


@runtime_checkable
class TelemetrySettings(Protocol):
    """What the telemetry lets the parameter table set."""

    @property
    def settings(self) -> InstrumentSettings: ...

    @property
    def streams(self) -> StreamRates: ...


@runtime_checkable
class LinkSettings(Protocol):
    """The link policy (a :class:`~firmware_emulator.dispatch.MavlinkVehicle`)."""

    gcs_sysid: int
    """SYSID_MYGCS."""
    enforce_gcs: int
    """SYSID_ENFORCE."""

    def may_command(self, src: int) -> bool: ...

    @property
    def telemetry(self) -> TelemetrySettings: ...


@runtime_checkable
class ParamHost(Protocol):
    """Where the parameter groups live."""

    @property
    def arming(self) -> ArmingState:
        """Its ``config`` holds the FS_* and ARMING_CHECK settings."""

    @property
    def sim(self) -> SimParams: ...

    @property
    def camera(self) -> RenderSettings: ...

    @property
    def mavlink(self) -> LinkSettings: ...
