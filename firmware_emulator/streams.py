"""When the vehicle tells what: each link's telemetry streams, their rates and due times.

Streams follow ArduPilot's design (the groups are :data:`garbi_hil.contract.mavlink.
STREAM_GROUPS`, ArduSub's membership): each link has one rate per group (its ``SRn_<GROUP>``
parameter, n = the link's index), ``REQUEST_DATA_STREAM`` sets a group's rate on the link it
came from (``MAV_DATA_STREAM_ALL``: every group; ``start_stop`` 0: off), and
``SET_MESSAGE_INTERVAL`` overrides one message. On top of the groups, every link has the
emulator's own defaults, :data:`DEFAULT_INTERVALS_US` (the agent's set: ATTITUDE,
LOCAL_POSITION_NED, SERVO_OUTPUT_RAW at 10 Hz, SYS_STATUS, SYSTEM_TIME at 1 Hz; as
ArduPilot's per-link ``message_intervals`` files); a later group request overrides them too.

What a link gets without asking (:func:`default_group_rates`): in real time, ArduSub's
``SRn_`` defaults (RAW_SENS 2, EXT_STAT 2, RC_CHAN 2, POSITION 3, EXTRA1 10, EXTRA2 10,
EXTRA3 3 Hz) plus the emulator's defaults; in ``--lockstep``, the emulator's defaults only
(every group 0), because there telemetry goes out with each step and each message costs
step time (docs/interfaces.md, "Telemetry"). A GCS that asks gets the full set in both.

Streams are scheduled per link on *simulated* time, so in lockstep they go out with each
step. Intervals shorter than one control period are raised to one period (the state
changes once a period; a SET_MESSAGE_INTERVAL ACK is ACCEPTED with ``result_param2`` = the
interval applied, and a STATUSTEXT says so), ``0`` restores the default, ``-1`` stops the
stream, and other negative or over-long (beyond int32 microseconds) intervals are DENIED.

What each message holds is :mod:`~firmware_emulator.telemetry`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from garbi_hil.contract import mavlink as contract
from garbi_hil.link import pymavlink_adapter as adapter

m = adapter.mavlink2

DEFAULT_INTERVALS_US = {
    m.MAVLINK_MSG_ID_ATTITUDE: 100_000,
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100_000,
    m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    m.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    m.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
}
STREAMED = frozenset(contract.GROUP_OF) | frozenset(DEFAULT_INTERVALS_US)
"""Every message id a link can stream."""
HEARTBEAT_INTERVAL_S = 1.0
INT32_MAX = 2**31 - 1
MAX_MESSAGE_ID = 2**24 - 1
"""MAVLink 2 message ids have 24 bits (MESSAGE_INTERVAL carries only 16)."""
MAX_GROUP_HZ = 50
"""The largest SRn_ rate accepted [Hz] (ArduPilot's range); faster than one control
period is sent once a period."""


def default_group_rates(lockstep: bool) -> dict[str, int]:
    """SRn_ rates [Hz] a link starts with (see the module docstring)."""
    return {g.name: 0 if lockstep else g.ardusub_default_hz for g in contract.STREAM_GROUPS}


@dataclass
class Schedule:
    """One link's group rates [Hz], stream intervals [us] (-1 = off) and next due times
    (simulated us)."""

    group_hz: dict[str, int] = field(default_factory=lambda: default_group_rates(False))
    intervals_us: dict[int, int] = field(default_factory=dict)
    next_due_us: dict[int, int] = field(default_factory=dict)
    active: dict[int, int] = field(default_factory=dict)
    """The streams that are on (interval > 0): what each step looks at."""

    def set(self, msg_id: int, interval_us: int) -> None:
        self.intervals_us[msg_id] = interval_us
        self.next_due_us.pop(msg_id, None)
        if interval_us > 0:
            self.active[msg_id] = interval_us
        else:
            self.active.pop(msg_id, None)

    def due(self, time_us: int) -> list[int]:
        """The streams due at simulated time ``time_us``; each is then due again one
        interval later (or one interval from now, if it fell that far behind)."""
        out = []
        for msg_id, interval in self.active.items():
            due = self.next_due_us.get(msg_id)
            if due is not None and time_us < due:
                continue
            nxt = (due if due is not None else time_us) + interval
            self.next_due_us[msg_id] = nxt if nxt > time_us else time_us + interval
            out.append(msg_id)
        return out


def message_id(value: float) -> int | None:
    """A command parameter that names a MAVLink message id, or None if it cannot."""
    if not math.isfinite(value) or not value.is_integer() or not 0 <= value <= MAX_MESSAGE_ID:
        return None
    return int(value)


class Streams:
    """Every link's :class:`Schedule`, one per link in link order, and the requests that
    change them. ``min_interval_us`` is one control period."""

    def __init__(self, n_links: int, min_interval_us: int, lockstep: bool = False):
        self.min_interval_us = min_interval_us
        self._lockstep = lockstep
        self.schedules = [self._default_schedule() for _ in range(n_links)]

    def _default_schedule(self) -> Schedule:
        schedule = Schedule(group_hz=default_group_rates(self._lockstep))
        for g in contract.STREAM_GROUPS:
            self._apply_group(schedule, g)
        for msg_id, interval in DEFAULT_INTERVALS_US.items():
            schedule.set(msg_id, interval)
        return schedule

    def add_schedule(self) -> None:
        """For a link added after start-up (``MavlinkVehicle.add_link``): the defaults."""
        self.schedules.append(self._default_schedule())

    def _group_interval_us(self, schedule: Schedule, msg_id: int) -> int:
        name = contract.GROUP_OF.get(msg_id)
        hz = schedule.group_hz.get(name, 0) if name is not None else 0
        if hz <= 0:
            return -1
        interval = max(int(round(1e6 / hz)), self.min_interval_us)
        return interval * contract.RATE_DIVISOR.get(msg_id, 1)

    def _apply_group(self, schedule: Schedule, g: contract.StreamGroup) -> None:
        for msg_id in g.messages:
            schedule.set(msg_id, self._group_interval_us(schedule, msg_id))

    def default_interval(self, link_id: int, msg_id: int) -> int:
        """What SET_MESSAGE_INTERVAL 0 restores: the emulator's default, else the group's."""
        if msg_id in DEFAULT_INTERVALS_US:
            return DEFAULT_INTERVALS_US[msg_id]
        return self._group_interval_us(self.schedules[link_id], msg_id)

    def group_rate(self, link_id: int, name: str) -> int:
        return self.schedules[link_id].group_hz[name]

    def set_group_rate(self, link_id: int, name: str, hz: int) -> None:
        """SRn_<name> = ``hz`` on link ``link_id``: every member of the group at that rate
        (0: off), overriding earlier per-message intervals, as ArduPilot does."""
        schedule = self.schedules[link_id]
        schedule.group_hz[name] = int(hz)
        self._apply_group(schedule, contract.group(name))

    def request_data_stream(self, link_id: int, stream_id: int, rate_hz: int,
                            start: bool) -> bool:
        """REQUEST_DATA_STREAM; False when ``stream_id`` names no group."""
        groups = contract.group_for_data_stream(stream_id)
        hz = min(MAX_GROUP_HZ, max(0, rate_hz)) if start else 0
        for g in groups:
            self.set_group_rate(link_id, g.name, hz)
        return bool(groups)

    def set_interval(self, link_id: int, msg_id: int, interval_us: float) -> tuple[int, int,
                                                                                   str]:
        """(MAV_RESULT, interval applied or 0, a note for the operator or "")."""
        if msg_id not in STREAMED:
            return m.MAV_RESULT_UNSUPPORTED, 0, ""
        schedule = self.schedules[link_id]
        if interval_us == 0:
            applied = self.default_interval(link_id, msg_id)
        elif interval_us == -1:
            applied = -1
        elif interval_us < 0 or interval_us > INT32_MAX:
            return m.MAV_RESULT_DENIED, 0, ""
        else:
            applied = max(int(interval_us), self.min_interval_us)
        note = ""
        if 0 < interval_us < self.min_interval_us:
            note = f"Msg {msg_id} interval raised to {applied} us"
        schedule.set(msg_id, applied)
        return m.MAV_RESULT_ACCEPTED, applied, note

    def interval(self, link_id: int, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: > 0 the interval, -1 off, 0 not available."""
        if msg_id in STREAMED:
            return self.schedules[link_id].intervals_us.get(msg_id, -1)
        if msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
            return int(HEARTBEAT_INTERVAL_S * 1e6)
        return 0
