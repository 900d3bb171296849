"""Arming and the two failsafes, as a pure state machine driven by explicit times.

Times are wall-clock seconds from a monotonic clock in every mode (real time, lockstep and
``--speed``): the failsafes watch the *link*, and a link is alive or dead in wall time. In
lockstep this cannot change a run: the pilot-input failsafe only holds the thrusters at
neutral between commands, when lockstep does not advance anyway.

* Pilot input (``FS_PILOT_INPUT``, ``FS_PILOT_TIMEOUT``): while armed, no valid
  MANUAL_CONTROL from the ground station for the timeout -> thrusters neutral (action 1,
  the default) or disarm (action 2), plus "Lost manual control". The next valid
  MANUAL_CONTROL clears it. Heartbeats never feed it.
* Ground station (``FS_GCS_ENABLE``, ``FS_GCS_TIMEOUT``): once a HEARTBEAT from the GCS
  system ID has been seen, while armed, no such heartbeat for the timeout -> disarm (action
  2, the default as in ArduSub) or warn only (action 1). The failsafe (and CRITICAL status)
  lasts until a GCS heartbeat arrives again; arming is denied meanwhile.
* Pre-arm check (``ARMING_CHECK`` non-zero, the default): with the GCS failsafe enabled,
  arming needs a GCS heartbeat within ``FS_GCS_TIMEOUT`` if one was ever seen. A forced arm
  (ARM_DISARM param2 = 2989) or ``ARMING_CHECK = 0`` skips it; an active GCS failsafe still
  denies arming.
* Physics fault: a step that would have made the state non-physical was refused (see
  :mod:`firmware_emulator.emulator`). Thrusters neutral and status CRITICAL until a disarm
  or a ``sim/reset`` clears it; arming is denied meanwhile.
"""

from __future__ import annotations

from dataclasses import dataclass

PILOT_OFF, PILOT_NEUTRAL, PILOT_DISARM = 0, 1, 2
GCS_OFF, GCS_WARN, GCS_DISARM = 0, 1, 2

STATUS_STANDBY, STATUS_ACTIVE, STATUS_CRITICAL = "standby", "active", "critical"

SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_NOTICE, SEVERITY_INFO = 2, 4, 5, 6
"""MAV_SEVERITY values used for the STATUSTEXT events."""


@dataclass
class FailsafeConfig:
    pilot_action: int = PILOT_NEUTRAL
    """FS_PILOT_INPUT: 0 off, 1 thrusters neutral, 2 disarm."""
    pilot_timeout_s: float = 3.0
    """FS_PILOT_TIMEOUT [s] (ArduSub default: an interactive GCS user needs the time)."""
    gcs_action: int = GCS_DISARM
    """FS_GCS_ENABLE: 0 off, 1 warn only, 2 disarm (ArduSub default)."""
    gcs_timeout_s: float = 5.0
    """FS_GCS_TIMEOUT [s] (ArduSub default)."""
    arming_check: int = 1
    """ARMING_CHECK: 0 skips the pre-arm checks, anything else runs them (ArduSub: 1)."""


@dataclass(frozen=True)
class Event:
    """Something to tell the operator (sent as STATUSTEXT)."""

    severity: int
    text: str


class ArmingState:
    """Armed flag, failsafe flags and the two timers."""

    def __init__(self, config: FailsafeConfig | None = None):
        self.config = config or FailsafeConfig()
        self.armed = False
        self.pilot_failsafe = False
        self.gcs_failsafe = False
        self.last_pilot_s: float | None = None
        self.last_gcs_heartbeat_s: float | None = None
        self.fault: str | None = None
        """Why the physics refused a step (None: no fault)."""
        self._armed_at_s = 0.0

    # ---------------------------------------------------------------- inputs
    def arm(self, now_s: float, force: bool = False) -> tuple[bool, str]:
        """Try to arm (``force``: skip the pre-arm checks). Returns (accepted, reason for a
        denial)."""
        if self.armed:
            return True, ""
        reason = self.prearm_failure(now_s, force)
        if reason:
            return False, reason
        self.armed = True
        self._armed_at_s = now_s
        self.pilot_failsafe = False
        return True, ""

    def prearm_failure(self, now_s: float, force: bool = False) -> str:
        """Why an arm at ``now_s`` would be denied ("" if it would be accepted); it changes
        nothing (SYS_STATUS reports it as the PREARM_CHECK health bit)."""
        if self.fault:
            return "Arm: physics fault; a disarm or a reset clears it"
        if self.gcs_failsafe:
            return "Arm: GCS failsafe active, waiting for GCS heartbeat"
        checks = self.config.arming_check != 0 and not force
        if (checks and self.config.gcs_action != GCS_OFF and self.last_gcs_heartbeat_s is not None
                and now_s - self.last_gcs_heartbeat_s > self.config.gcs_timeout_s):
            return "Arm: no GCS heartbeat for %.1f s" % (now_s - self.last_gcs_heartbeat_s)
        return ""

    def disarm(self) -> None:
        self.armed = False
        self.pilot_failsafe = False

    def set_fault(self, text: str) -> list[Event]:
        """The physics refused a step: thrusters neutral until cleared (told once)."""
        if self.fault:
            return []
        self.fault = text
        return [Event(SEVERITY_CRITICAL, text)]

    def clear_fault(self) -> list[Event]:
        if not self.fault:
            return []
        self.fault = None
        return [Event(SEVERITY_NOTICE, "Physics fault cleared")]

    def on_gcs_heartbeat(self, now_s: float) -> list[Event]:
        self.last_gcs_heartbeat_s = now_s
        if self.gcs_failsafe:
            self.gcs_failsafe = False
            return [Event(SEVERITY_NOTICE, "GCS failsafe cleared")]
        return []

    def on_pilot_input(self, now_s: float) -> list[Event]:
        """A valid MANUAL_CONTROL from the GCS arrived (armed or not)."""
        self.last_pilot_s = now_s
        if self.pilot_failsafe:
            self.pilot_failsafe = False
            return [Event(SEVERITY_NOTICE, "Manual control regained")]
        return []

    # ---------------------------------------------------------------- timers
    def update(self, now_s: float) -> list[Event]:
        """Check both timers; returns the events raised now (each loss is reported once)."""
        events: list[Event] = []
        cfg = self.config
        if (self.armed and cfg.gcs_action != GCS_OFF and not self.gcs_failsafe
                and self.last_gcs_heartbeat_s is not None
                and now_s - self.last_gcs_heartbeat_s > cfg.gcs_timeout_s):
            self.gcs_failsafe = True
            if cfg.gcs_action == GCS_DISARM:
                self.disarm()
                events.append(Event(SEVERITY_CRITICAL, "GCS failsafe: no GCS heartbeat, disarming"))
            else:
                events.append(Event(SEVERITY_CRITICAL, "GCS failsafe: no GCS heartbeat"))
        if self.armed and cfg.pilot_action != PILOT_OFF and not self.pilot_failsafe:
            last = self._armed_at_s if self.last_pilot_s is None else max(self.last_pilot_s,
                                                                          self._armed_at_s)
            if now_s - last > cfg.pilot_timeout_s:
                self.pilot_failsafe = True
                if cfg.pilot_action == PILOT_DISARM:
                    self.disarm()
                    self.pilot_failsafe = True
                    events.append(Event(SEVERITY_CRITICAL, "Lost manual control, disarming"))
                else:
                    events.append(Event(SEVERITY_CRITICAL,
                                        "Lost manual control, thrusters neutral"))
        return events

    def next_deadline_s(self) -> float | None:
        """The earliest time at which :meth:`update` could raise something."""
        if not self.armed:
            return None
        cfg = self.config
        times = []
        if cfg.gcs_action != GCS_OFF and not self.gcs_failsafe and self.last_gcs_heartbeat_s:
            times.append(self.last_gcs_heartbeat_s + cfg.gcs_timeout_s)
        if cfg.pilot_action != PILOT_OFF and not self.pilot_failsafe:
            last = self._armed_at_s if self.last_pilot_s is None else max(self.last_pilot_s,
                                                                          self._armed_at_s)
            times.append(last + cfg.pilot_timeout_s)
        return min(times) if times else None

    # ---------------------------------------------------------------- outputs
    @property
    def thrust_enabled(self) -> bool:
        """Whether commands reach the thrusters."""
        return self.armed and not self.pilot_failsafe and not self.fault

    @property
    def status(self) -> str:
        if self.gcs_failsafe or self.pilot_failsafe or self.fault:
            return STATUS_CRITICAL
        return STATUS_ACTIVE if self.armed else STATUS_STANDBY
