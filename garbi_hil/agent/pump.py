"""The pump: wait for input, hand each arrival to the room that owns it, keep the link alive.

``pump(timeout)`` ``select``s on the MAVLink socket and the Zenoh wake-up pipe, then drains
MAVLink (log every message, track heartbeat, ACKs and pose) and the Zenoh rings (frames to
``Frames``, markers to ``Lockstep``, ground truth to the log, the liveliness token here),
sends the 1 Hz GCS heartbeat, closes the log chunk on its timer and notices a lost vehicle.

The vehicle's HEARTBEAT also says who has it: a disarm the agent did not ask for (the
pilot's, or a failsafe's), and a mode other than the agent's (``--flight-mode``); its
SERVO_OUTPUT_RAW and RC_CHANNELS show whether its own commands reach the thrusters
(:class:`OverrideWatch`). ``Control`` acts on that; docs/interfaces.md, "The pilot comes
first".

Every Zenoh sample is checked against the contract before use; a refused one is counted and
dropped (``Records.bad_input``), never fatal. Any peer on the vehicle network can publish.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from garbi_hil.agent.clock import Clock
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.errors import Stop, VehicleLost
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.link import mavlink, zenoh
from garbi_hil.agent.lockstep import Lockstep
from garbi_hil.agent.real_episodes import ButtonWatch
from garbi_hil.agent.records import DeferringLog, Records
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract import zenoh_keys
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.mavlink import ARDUSUB_MODES, MODE_NUMBERS, field_to_axis, fraction_to_pwm
from garbi_hil.contract.messages import (
    MAX_IMAGE_SIDE_PX,
    MAX_SIM_TIME_S,
    MIN_IMAGE_SIDE_PX,
    SimPose,
    decode_json_object,
)
from garbi_hil.core.vehicle import allocate_thrust
from garbi_hil.validation import as_bytes, get_bool, get_float, get_int

GCS_HEARTBEAT_S = 1.0
BIG = 1e12
"""Bound on logged physical values from peers (thrust, focal lengths): finite and sane."""
DISARM_TEXT_WINDOW_S = 3.0
"""A vehicle STATUSTEXT this recent explains a disarm (HEARTBEAT, which shows the disarm,
comes only once a second, after the text)."""
MAV_SEVERITY_CRITICAL = 2
FAILSAFE_WORDS = ("failsafe", "lost manual control")
"""Besides severity CRITICAL or worse: words by which ArduSub and the emulator name a
failsafe in STATUSTEXT."""
FS_DISARM = 2
"""FS_GCS_ENABLE and FS_PILOT_INPUT: 2 disarms (ArduSub's default action for both)."""
SILENCE_RULES = {
    "HEARTBEAT": ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "GCS failsafe: no GCS heartbeat"),
    "MANUAL_CONTROL": ("FS_PILOT_INPUT", "FS_PILOT_TIMEOUT",
                       "pilot-input failsafe: no MANUAL_CONTROL"),
}
"""What the agent sends that feeds one of the vehicle's failsafes: (its action parameter,
its timeout parameter, what the vehicle does when it stops)."""
FAILSAFE_PARAMS = tuple(name for rule in SILENCE_RULES.values() for name in rule[:2])
"""Asked for at bring-up (the vehicle also tells every link of a change): with them the
agent knows when its own silence must have tripped a failsafe."""
SILENCE_MEMORY_S = 10.0
"""A disarm first seen this long after the agent's silence ended is not put down to it."""
OVERRIDE_TOLERANCE_US = 40
"""Outputs within this of what a recent command asks are the agent's (10 % of the
1100-1900 us range; the agent's actions differ from each other and from neutral by 80 us
or more on each thruster)."""
OVERRIDE_LAG_S = 0.35
"""A reported output may show any command sent this recently (or the one before): the
vehicle latches a command at its next control period and reports at 10 Hz."""
OVERRIDE_WINDOW, OVERRIDE_MIN_MISMATCHES = 5, 3
"""An override starts when 3 of the last 5 reported outputs match none of the agent's recent
commands (one stray sample is lag or loss, not a pilot), and ends after 5 that all match."""


def mode_name(number: int | None) -> str:
    if number is None:
        return "unknown"
    return ARDUSUB_MODES.get(number, f"mode {number}")


def failsafe_text(severity: int, text: str) -> bool:
    low = text.lower()
    return severity <= MAV_SEVERITY_CRITICAL or any(w in low for w in FAILSAFE_WORDS)


def expected_outputs(surge: float, yaw: float, source: str) -> tuple[int, int]:
    """What the vehicle reports for a command of (surge, yaw) in [-1, 1], in us.

    ``rc``: RC_CHANNELS forward (5) and yaw (4), as ArduSub turns MANUAL_CONTROL into RC
    overrides (1500 +- 400). ``servo``: SERVO_OUTPUT_RAW 1 and 2, GARBI's port and
    starboard thrusters (the core's allocation, before any dead band)."""
    if source == "rc":
        return fraction_to_pwm(surge), fraction_to_pwm(yaw)
    port, stbd = allocate_thrust(surge, yaw, dead_band=0.0)
    return fraction_to_pwm(port), fraction_to_pwm(stbd)


@dataclass
class OverrideWatch:
    """Do the vehicle's reported outputs show the agent's commands? (Another ground station
    on the same system id, or a pilot's RC override, wins the thrusters silently: the last
    MANUAL_CONTROL to arrive counts.)"""

    commands: deque = field(default_factory=lambda: deque(maxlen=32))
    """(sent, surge, yaw) of the agent's recent commands, monotonic seconds."""
    recent: deque = field(default_factory=lambda: deque(maxlen=OVERRIDE_WINDOW))
    """True for each recent reported output that matched none of them."""
    active: bool = False
    started_s: float = 0.0
    mismatched: int = 0
    """Mismatching samples in the current override."""

    def commanded(self, now: float, surge: float, yaw: float) -> None:
        self.commands.append((now, surge, yaw))

    def candidates(self, now: float) -> list[tuple[float, float]]:
        out, before = [], None
        for sent, surge, yaw in self.commands:
            if sent >= now - OVERRIDE_LAG_S:
                out.append((surge, yaw))
            else:
                before = (surge, yaw)
        return out + ([before] if before is not None else [])

    def observe(self, now: float, source: str, reported: tuple[int, int]) -> str | None:
        """One reported output; returns "start" or "end" when an override starts or ends."""
        cands = self.candidates(now)
        if not cands:
            return None
        miss = all(max(abs(a - b) for a, b in zip(expected_outputs(s, y, source), reported,
                                                   strict=True)) > OVERRIDE_TOLERANCE_US
                   for s, y in cands)
        self.recent.append(miss)
        if self.active:
            self.mismatched += miss
            if len(self.recent) == OVERRIDE_WINDOW and not any(self.recent):
                self.active = False
                return "end"
        elif sum(self.recent) >= OVERRIDE_MIN_MISMATCHES:
            self.active, self.started_s, self.mismatched = True, now, sum(self.recent)
            return "start"
        return None

    def pause(self) -> bool:
        """Nothing to compare (disarmed, another mode, a failsafe): forget the window.
        Returns True if an override was active (it ends here)."""
        self.recent.clear()
        self.commands.clear()
        was, self.active = self.active, False
        return was


@dataclass
class Silence:
    """The agent sent nothing that feeds one of the vehicle's failsafes for longer than its
    timeout (a stalled or SIGSTOPped process) while the vehicle was armed: that failsafe
    has fired, whether or not its STATUSTEXT and CRITICAL heartbeats reached the agent (a
    frozen process's socket buffer overflows, and the vehicle clears a GCS failsafe at the
    first heartbeat back, as ArduSub does)."""

    label: str
    gap_s: float
    timeout_name: str
    timeout_s: float
    ended_s: float
    """Monotonic time of the send that ended it."""
    polls: int
    """``LinkState.polls`` then: an armed HEARTBEAT read two polls later was sent after it
    (the first poll may still hold what arrived during the stall)."""

    def text(self) -> str:
        return (f"{self.label} for {self.gap_s:.1f} s, over {self.timeout_name} "
                f"{self.timeout_s:g} s")


@dataclass
class LinkState:
    """What the agent knows about the vehicle and its own run."""

    last_vehicle_s: float = -math.inf
    """Any MAVLink message from the vehicle's system feeds the link timer."""
    last_heartbeat_s: float = -math.inf
    """The last HEARTBEAT from the vehicle's autopilot of an accepted type."""
    wrong_type: int | None = None
    """HEARTBEAT type of a vehicle that is not a submarine (refused)."""
    wrong_type_s: float = -math.inf
    """When that HEARTBEAT came."""
    vehicle_armed: bool = False
    want_armed: bool = False
    rearm_needed: bool = False
    token_seen: bool = False
    token_alive: bool = False
    lost: bool = False
    link_up: bool = False
    shutting_down: bool = False
    stop_reason: str | None = None
    deadline: float | None = None
    attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acks: deque = field(default_factory=lambda: deque(maxlen=16))
    next_heartbeat_s: float = 0.0
    vehicle_mode: int | None = None
    """HEARTBEAT ``custom_mode`` (ArduSub's mode number); None until one said so."""
    system_status: int | None = None
    texts: deque = field(default_factory=lambda: deque(maxlen=8))
    """(time, severity, text) of the vehicle autopilot's recent STATUSTEXTs."""
    failsafe_sign: tuple[float, str] | None = None
    """(time, what) of the autopilot's last failsafe sign (a failsafe STATUSTEXT, a CRITICAL
    or EMERGENCY HEARTBEAT), kept apart from ``texts``: a peer that provokes STATUSTEXT
    replies must not push it out."""
    vehicle_params: dict = field(default_factory=dict)
    """FAILSAFE_PARAMS as the vehicle's autopilot reported them (PARAM_VALUE)."""
    last_sent: dict = field(default_factory=dict)
    """Monotonic time of the last HEARTBEAT and MANUAL_CONTROL the agent sent."""
    silences: dict = field(default_factory=dict)
    """SILENCE_RULES kind -> the last :class:`Silence` of it, until explained or outlived."""
    polls: int = 0
    """Reads of the MAVLink link so far."""
    last_pump_s: float = math.inf
    """When the pump last read the link (monotonic)."""
    listening_since_s: float = -math.inf
    """When the agent last came back from a stall of its own longer than --link-timeout."""
    not_mine: str | None = None
    """Why the vehicle was disarmed under the agent (a pilot or a failsafe): the dive ends."""
    override: OverrideWatch = field(default_factory=OverrideWatch)
    go_button: ButtonWatch = field(default_factory=lambda: ButtonWatch(None))
    """Presses of --go-button in the pilot's MANUAL_CONTROL (garbi_hil.agent.real_episodes)."""


def check_state(obj: dict) -> SimPose:
    return SimPose.parse(obj)


def check_thrusters(obj: dict) -> None:
    w = zenoh_keys.THRUSTERS
    get_float(obj, "sim_time_s", w, 0.0, MAX_SIM_TIME_S)
    for name in ("surge_cmd", "yaw_cmd", "port_n", "stbd_n"):
        get_float(obj, name, w, -BIG, BIG)
    get_bool(obj, "armed", w)


def check_info(obj: dict) -> None:
    w = zenoh_keys.INFO
    for name in ("width", "height"):
        get_int(obj, name, w, MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)
    for name in ("fx", "fy", "cx", "cy"):
        get_float(obj, name, w, -BIG, BIG)


class Pump:
    def __init__(self, config: AgentConfig, mav: Any, zenoh: Any, wake: Any, clock: Clock,
                 records: Records, log: DeferringLog, frames: Frames, lockstep: Lockstep,
                 state: LinkState):
        self.config = config
        self.mav = mav
        self.zenoh = zenoh
        self.wake = wake
        self.clock = clock
        self.records = records
        self.log = log
        self.frames = frames
        self.lockstep = lockstep
        self.state = state

    def send(self, msg: Any) -> int:
        """Send one MAVLink message and log it; returns the wall time it went out.

        The time is read just before the send: the datagram wakes the vehicle, which can
        act on it (and a third party see the effect) before this process runs again, so a
        time read after the send could postdate the command's own effects."""
        now = self.clock.time_ns()
        self.mav.send(msg)
        kind = msg.get_type()
        if kind == "MANUAL_CONTROL":
            self.state.override.commanded(self.clock.monotonic(), field_to_axis(msg.x),
                                          field_to_axis(msg.r))
        if kind in SILENCE_RULES:
            self._note_sent(kind, self.clock.monotonic())
        self.records.mavlink(topics.mavlink_out(kind), msg, now)
        return now

    def _failsafe_timeout(self, kind: str) -> tuple[str, float] | None:
        """(name, seconds) of the vehicle's timeout for what ``kind`` feeds, if that failsafe
        disarms; None if it does not, or the vehicle has not said (then nothing is put down
        to the agent's silence: an unknown setting never turns a disarm into a failsafe's)."""
        action, timeout, _label = SILENCE_RULES[kind]
        params = self.state.vehicle_params
        if params.get(action) != FS_DISARM or timeout not in params:
            return None
        return timeout, params[timeout]

    def _note_sent(self, kind: str, now: float) -> None:
        st = self.state
        last = st.last_sent.get(kind)
        st.last_sent[kind] = now
        rule = self._failsafe_timeout(kind)
        if (last is None or rule is None or now - last <= rule[1] or not st.want_armed
                or not st.vehicle_armed or st.shutting_down):
            return
        silence = Silence(SILENCE_RULES[kind][2], now - last, rule[0], rule[1], now, st.polls)
        st.silences[kind] = silence
        self.records.link("silent", sent=kind, gap_s=round(silence.gap_s, 3),
                          timeout=rule[0], timeout_s=rule[1])

    def pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for input, then handle everything that arrived."""
        st = self.state
        if st.stop_reason and not st.shutting_down:
            raise Stop(st.stop_reason)
        source = self.frames.source
        if timeout_s > 0 and not len(self.zenoh.frames) and not len(self.zenoh.steps) \
                and not (source is not None and source.pending()):
            self.mav.wait_readable([self.wake], timeout_s)
        self.wake.drain()
        now = self.clock.monotonic()
        if now - st.last_pump_s > self.config.link_timeout:
            # The agent itself was not listening (a stalled or SIGSTOPped process): the
            # vehicle's silence is counted from now, not from before the stall.
            st.listening_since_s = now
        st.last_pump_s = now
        st.polls += 1
        for msg in self.mav.poll():
            self.on_mavlink(msg, now)
        self.on_zenoh()
        if now >= st.next_heartbeat_s:
            self.send(self.mav.heartbeat())
            st.next_heartbeat_s = now + GCS_HEARTBEAT_S
        self.log.maybe_flush(now)
        if st.shutting_down:
            return
        if st.deadline is not None and now >= st.deadline:
            st.stop_reason = st.stop_reason or "duration reached"
        if st.stop_reason:
            raise Stop(st.stop_reason)
        if not st.lost and st.link_up:
            silent = now - max(st.last_vehicle_s, st.listening_since_s) > self.config.link_timeout
            if silent or (st.token_seen and not st.token_alive):
                st.lost = True
                raise VehicleLost("no MAVLink from the vehicle for "
                                  f"{self.config.link_timeout:g} s" if silent
                                  else "its liveliness token is gone")

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        end = self.clock.monotonic() + timeout_s
        while not predicate():
            left = end - self.clock.monotonic()
            if left <= 0:
                return False
            self.pump(min(left, 0.05))
        return True

    def pump_step(self, timeout_s: float) -> None:
        """The lockstep marker wait's pump: frames and markers only.

        Between a step's marker and the next command nothing else is needed, and the
        vehicle sends its telemetry and ground truth just before the marker: parsing them
        first (pymavlink, JSON) put a few hundred microseconds on every step's critical
        path. They wait in the socket and the rings until :meth:`pump` runs once the
        command is out; the MAVLink socket is left out of the ``select``, so unread
        telemetry does not wake the loop over and over."""
        st = self.state
        if st.stop_reason and not st.shutting_down:
            raise Stop(st.stop_reason)
        zl = self.zenoh
        if timeout_s > 0 and not len(zl.frames) and not len(zl.steps):
            self.mav.wait_readable([self.wake], timeout_s, own=False)
        self.wake.drain()
        self.on_frames_and_markers()

    def wait_step(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """:meth:`wait_until` with :meth:`pump_step`."""
        end = self.clock.monotonic() + timeout_s
        while not predicate():
            left = end - self.clock.monotonic()
            if left <= 0:
                return False
            self.pump_step(min(left, 0.05))
        return True

    def on_mavlink(self, msg: Any, now: float) -> None:
        now_ns = self.clock.time_ns()
        kind = msg.get_type()
        self.records.mavlink(topics.mavlink_in(kind), msg, now_ns)
        cfg, st = self.config, self.state
        if msg.get_srcSystem() != cfg.target_system:
            if kind == "MANUAL_CONTROL" and msg.target == cfg.target_system:
                st.go_button.on_manual_control((msg.get_srcSystem(), msg.get_srcComponent()),
                                               msg.buttons)
            return
        st.last_vehicle_s = now  # any message from the vehicle feeds the link timer
        if kind == "HEARTBEAT" and msg.get_srcComponent() == cfg.target_component:
            if msg.type != mavlink.MAV_TYPE_SUBMARINE and not cfg.any_vehicle_type:
                st.wrong_type, st.wrong_type_s = int(msg.type), now
                if st.link_up:
                    self.records.bad_input(ContractError(
                        "vehicle heartbeat", f"type {msg.type}, not MAV_TYPE_SUBMARINE"),
                        topics.mavlink_in(kind))
                return
            st.last_heartbeat_s = now
            self.on_heartbeat(msg, now)
        elif kind == "STATUSTEXT" and msg.get_srcComponent() == cfg.target_component:
            # only the autopilot's: another component's text decides nothing about a disarm
            severity, text = int(msg.severity), str(msg.text)
            st.texts.append((now, severity, text))
            if failsafe_text(severity, text):
                st.failsafe_sign = (now, text)
        elif kind == "PARAM_VALUE" and msg.get_srcComponent() == cfg.target_component:
            name, value = str(msg.param_id).split("\0", 1)[0], float(msg.param_value)
            if name in FAILSAFE_PARAMS and math.isfinite(value):
                st.vehicle_params[name] = value
        elif kind == "SERVO_OUTPUT_RAW":
            self.on_outputs(now, "servo", (int(msg.servo1_raw), int(msg.servo2_raw)))
        elif kind == "RC_CHANNELS":
            self.on_outputs(now, "rc", (int(msg.chan5_raw), int(msg.chan4_raw)))
        elif kind == "COMMAND_ACK":
            st.acks.append(msg)
        elif kind == "ATTITUDE":
            st.attitude = (msg.roll, msg.pitch, msg.yaw)
        elif kind == "LOCAL_POSITION_NED":
            boot_ns = int(msg.time_boot_ms) * 1_000_000
            self.records.pose(topics.VEHICLE_POSE, now_ns, msg.x, msg.y, msg.z, *st.attitude,
                              now_ns, boot_ns)
            self.records.transforms(now_ns, msg.x, msg.y, st.attitude[2], boot_ns)

    def on_heartbeat(self, msg: Any, now: float) -> None:
        """Arming and mode as the vehicle reports them: a disarm the agent did not ask for
        is a pilot's or a failsafe's, and another mode than the agent's is the pilot's."""
        cfg, st, tally = self.config, self.state, self.records.tally
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        st.system_status = int(msg.system_status)
        critical = st.system_status in (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
        if critical:
            st.failsafe_sign = (now, f"status {mavlink.enums['MAV_STATE'][st.system_status].name}")
        for kind, silence in list(st.silences.items()):
            if now - silence.ended_s > SILENCE_MEMORY_S or (armed and st.polls > silence.polls + 1):
                del st.silences[kind]  # outlived, or the vehicle stayed armed through it
        if st.want_armed and st.vehicle_armed and not armed and not st.lost:
            # The agent only disarms at shutdown, after clearing want_armed: this one is not
            # its own. (A vehicle that was lost comes back through Session.recover, which
            # brings it up again.) A failsafe says so (CRITICAL status, or a STATUSTEXT), or
            # the agent knows its own silence tripped one; anything else is the pilot's (a
            # second GCS, the kill switch), and ends the dive.
            recent = [(sev, t) for t_s, sev, t in st.texts if now - t_s <= DISARM_TEXT_WINDOW_S]
            signs = [s.text() for s in st.silences.values()]
            if st.failsafe_sign is not None and now - st.failsafe_sign[0] <= DISARM_TEXT_WINDOW_S:
                signs.append(st.failsafe_sign[1])
            st.silences.clear()
            # the texts that name the disarm, if any: a peer can provoke any number of others
            named = [t for _sev, t in recent if "arm" in t.lower()]
            text = "; ".join(named or [t for _sev, t in recent])[-200:]
            if signs:
                why = "; ".join(dict.fromkeys(signs))
                tally.failsafe_disarms += 1
                rearm = cfg.rearm_after_failsafe
                self.records.link("disarmed_by_failsafe", system_status=st.system_status,
                                  why=why, statustext=text, rearm=rearm)
                if rearm:
                    st.rearm_needed = True
                else:
                    st.not_mine = f"disarmed by a vehicle failsafe ({why})"
            else:
                tally.pilot_disarms += 1
                self.records.link("disarmed_by_pilot", system_status=st.system_status,
                                  statustext=text)
                st.not_mine = "disarmed by the pilot" + (f" ({text})" if text else "")
        st.vehicle_armed = armed
        mode = (int(msg.custom_mode)
                if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else None)
        if mode != st.vehicle_mode:
            own = MODE_NUMBERS[cfg.flight_mode]
            if st.vehicle_mode is not None or mode != own:
                tally.mode_changes += 1
                self.records.link("mode_changed", mode=mode_name(mode), custom_mode=mode,
                                  previous=mode_name(st.vehicle_mode), own=cfg.flight_mode,
                                  paused=mode is not None and mode != own)
            st.vehicle_mode = mode

    def in_own_mode(self) -> bool:
        """False while the vehicle reports a mode other than the agent's (unknown: True)."""
        mode = self.state.vehicle_mode
        return mode is None or mode == MODE_NUMBERS[self.config.flight_mode]

    def on_outputs(self, now: float, source: str, reported: tuple[int, int]) -> None:
        st, watch = self.state, self.state.override
        comparable = (st.want_armed and st.vehicle_armed and not st.shutting_down
                      and self.in_own_mode() and st.not_mine is None
                      and st.system_status not in (mavlink.MAV_STATE_CRITICAL,
                                                   mavlink.MAV_STATE_EMERGENCY))
        if not comparable:
            if watch.pause():
                self._override_ended(now, "paused")
            return
        change = watch.observe(now, source, reported)
        if change == "start":
            t = self.records.tally
            t.overrides += 1
            cands = watch.candidates(now)
            self.records.link("override", source=source, reported=list(reported),
                              expected=list(expected_outputs(*cands[0], source)),
                              count=t.overrides)
        elif change == "end":
            self._override_ended(now, "outputs match again")

    def _override_ended(self, now: float, why: str) -> None:
        watch = self.state.override
        self.records.tally.override_samples += watch.mismatched
        self.records.link("override_ended", why=why, samples=watch.mismatched,
                          duration_s=round(now - watch.started_s, 3))

    def on_zenoh(self) -> None:
        zl, st = self.zenoh, self.state
        for _arrival, sample in zl.alive.take_all():
            alive = sample.kind == zenoh.SampleKind.PUT
            st.token_seen = st.token_seen or alive
            st.token_alive = alive
            self.records.link("token_" + ("put" if alive else "delete"),
                              key=str(sample.key_expr))
        for arrival, sample in zl.info.take_all():
            info = self._vehicle_json(topics.CAMERA_INFO, zenoh_keys.INFO, sample, arrival,
                                      check_info)
            if info is not None:
                self.records.calibration(info, arrival)
        for arrival, sample in zl.thrusters.take_all():
            self._vehicle_json(topics.SIM_THRUSTERS, zenoh_keys.THRUSTERS, sample, arrival,
                               check_thrusters)
        for arrival, sample in zl.states.take_all():
            pose = self._vehicle_json(topics.SIM_STATE, SimPose.WHAT, sample, arrival,
                                      check_state)
            if pose is not None:
                self.records.pose(topics.SIM_POSE, arrival, pose.x_m, pose.y_m, 0.0, 0.0, 0.0,
                                  pose.heading_rad, arrival, int(pose.sim_time_s * 1e9))
        self.on_frames_and_markers()

    def on_frames_and_markers(self) -> None:
        zl = self.zenoh
        # Markers are taken before frames: the emulator publishes a step's frames before its
        # marker, so every frame a marker vouches for is already in the frame ring. Taking
        # frames first would race with a frame landing between the two reads.
        steps = zl.steps.take_all()
        for arrival, sample in zl.frames.take_all():
            self.frames.on_sample(arrival, sample)
        self.frames.poll_source()
        for arrival, sample in steps:
            self.lockstep.on_sample(arrival, sample)

    def _vehicle_json(self, topic: str, what: str, sample: Any, arrival_ns: int,
                      check: Callable[[dict], Any]) -> Any:
        """Log a JSON sample from the vehicle as it came, if it passes ``check``; returns
        what ``check`` returns, or None when the sample was refused."""
        data = as_bytes(sample.payload)
        try:
            obj = decode_json_object(data, what)
            result = check(obj)
        except ContractError as exc:
            self.records.bad_input(exc, topic)
            return None
        self.records.vehicle_json(topic, data, obj, arrival_ns)
        return result if result is not None else obj
