"""Where each parameter group lives in a running emulator (the
:class:`~firmware_emulator.parameters.ParamStore` of its table), and the checks a group
makes before a value is stored.

* ``model``: the simulated :class:`~garbi_hil.core.params.VehicleParams`. A value is refused
  when the model it would give could not be integrated stably at the 10 ms sub-step
  (``core.vehicle.integration_problems``), or when the vehicle's present state would lie
  beyond that model's speed limits (``core.vehicle.is_physical``): one PARAM_SET must not be
  able to make the physics blow up.
* ``link``: ``SYSID_MYGCS`` and ``SYSID_ENFORCE`` may be changed only by the present GCS.
* ``render``: changing a rendering option is cheap (see
  :meth:`firmware_emulator.camera.CameraPipeline.set_options`), whatever the rate.
* ``instruments``: what the telemetry's instruments see (depth, water temperature, the
  geodetic origin, the battery capacity), applied at once.
* ``streams``: ``SRn_<GROUP>`` sets the group's rate on link n at once (as a
  REQUEST_DATA_STREAM on that link would).
* every group: with ``SYSID_ENFORCE = 1`` only the GCS may change anything.
"""

from __future__ import annotations

from dataclasses import replace

from firmware_emulator import parameters as P
from firmware_emulator.host import ParamHost
from garbi_hil.contract.messages import MAX_POSITION_M
from garbi_hil.core import vehicle as vehicle_model


class EmulatorParams:
    def __init__(self, emu: ParamHost):
        self.emu = emu

    def get(self, row: P.ParamRow) -> float:
        emu, g = self.emu, row.group
        if g == P.FAILSAFE:
            return getattr(emu.arming.config, row.attr)
        if g == P.LINK:
            return getattr(emu.mavlink, row.attr)
        if g == P.MODEL:
            return getattr(emu.sim.params.vehicle, row.attr)
        if g == P.CAMERA:
            return getattr(emu.sim.nominal.camera, row.attr)
        if g == P.TASK:
            return getattr(emu.sim.nominal.task, row.attr)
        if g == P.RENDER:
            return getattr(emu.camera.options, row.attr)
        if g == P.MISMATCH:
            return getattr(emu.sim.mismatch, row.attr)
        if g == P.INSTRUMENTS:
            return getattr(emu.mavlink.telemetry.settings, row.attr)
        if g == P.STREAMS:
            link, name = row.attr.split(".", 1)
            return emu.mavlink.telemetry.streams.group_rate(int(link), name)
        raise KeyError(f"no parameter group {g!r}")

    def check(self, row: P.ParamRow, value: float, source: int) -> str:
        mav = self.emu.mavlink
        if row.group == P.LINK and source != mav.gcs_sysid:
            return f"{row.name}: only the GCS (sysid {mav.gcs_sysid}) may change it"
        if not mav.may_command(source):
            return f"{row.name}: only the GCS (sysid {mav.gcs_sysid}) may change it"
        if row.group == P.MODEL:
            sim = self.emu.sim
            candidate = replace(sim.params.vehicle, **{row.attr: value})
            problems = vehicle_model.integration_problems(candidate)
            if problems:
                return f"{row.name} {value:g} refused: {problems[0]}"
            if not vehicle_model.is_physical(sim.vehicle, candidate, MAX_POSITION_M):
                return f"{row.name} {value:g} refused: present speed beyond its limits"
        return ""

    def put(self, row: P.ParamRow, value: float) -> None:
        emu, g = self.emu, row.group
        if g == P.FAILSAFE:
            cast = int if row.integer else float
            setattr(emu.arming.config, row.attr, cast(value))
        elif g == P.LINK:
            setattr(emu.mavlink, row.attr, int(value))
        elif g == P.MODEL:
            sim = emu.sim
            sim.params = sim.params.replace(vehicle=replace(sim.params.vehicle,
                                                            **{row.attr: value}))
        elif g == P.RENDER:
            emu.camera.set_options(replace(emu.camera.options, **{row.attr: value}))
        elif g == P.MISMATCH:
            emu.sim.mismatch = replace(emu.sim.mismatch, **{row.attr: value})
        elif g == P.INSTRUMENTS:
            setattr(emu.mavlink.telemetry.settings, row.attr, float(value))
        elif g == P.STREAMS:
            link, name = row.attr.split(".", 1)
            emu.mavlink.telemetry.streams.set_group_rate(int(link), name, int(value))
        else:
            raise KeyError(f"parameter group {g!r} is read-only")
