"""The session with the vehicle: bring-up, arming, resets, recovery and a safe shutdown.

Bring-up waits for three things and names every one that is missing when it gives up: a
MAVLink heartbeat from the vehicle's autopilot, and on Zenoh a camera frame or the
vehicle's liveliness token. A vehicle whose HEARTBEAT says it is not a submarine is refused
(``--any-vehicle-type`` accepts it): these commands are for GARBI.
"""

from __future__ import annotations

from typing import Any

from garbi_hil.agent.clock import Clock
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.errors import LinkDown, LogWriteFailed, Stop, VehicleLost
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.link import TELEMETRY, mavlink
from garbi_hil.agent.lockstep import Lockstep
from garbi_hil.agent.pump import FAILSAFE_PARAMS, Pump
from garbi_hil.agent.records import Records, Tally
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import ResetReply, new_query_id
from garbi_hil.contract.zenoh_keys import VehicleKeys

NEUTRAL = (0.0, 0.0)
RESET_TIMEOUT_S = 3.0
"""How long to wait for the sim/reset reply and the new episode's first frame."""
DISARM_ATTEMPTS = 3
"""At exit the disarm is sent up to this often (1 s for each ACK): one lost datagram on a bad
link must not leave the vehicle armed until its GCS failsafe."""
HEARTBEAT_FRESH_S = 1.5
ACK_WAIT_S = 1.0


def vehicle_type_name(mav_type: int) -> str:
    entry = mavlink.enums["MAV_TYPE"].get(mav_type)
    return entry.name if entry is not None else f"type {mav_type}"


class Session:
    def __init__(self, config: AgentConfig, pump: Pump, keys: VehicleKeys, zenoh_where: str,
                 records: Records, frames: Frames, lockstep: Lockstep, tally: Tally,
                 clock: Clock):
        self.config = config
        self.pump = pump
        self.state = pump.state
        self.mav = pump.mav
        self.zenoh = pump.zenoh
        self.keys = keys
        self.zenoh_where = zenoh_where
        self.records = records
        self.frames = frames
        self.lockstep = lockstep
        self.tally = tally
        self.clock = clock

    # ------------------------------------------------------------------ commands
    def command(self, surge: float, yaw: float, action: int = -1) -> int:
        msg = self.mav.manual_control(surge, yaw)
        sent = self.pump.send(msg)
        self.lockstep.commanded()  # in lockstep, each one advances the vehicle a step
        self.records.command(action, surge, yaw, msg, sent)
        return sent

    def arm(self, armed: bool, attempts: int = 3) -> bool:
        cmd = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        acks = self.state.acks
        for _ in range(attempts):
            acks.clear()
            self.pump.send(self.mav.arm(armed))
            if self.pump.wait_until(lambda: any(a.command == cmd for a in acks), ACK_WAIT_S):
                ack = next(a for a in acks if a.command == cmd)
                accepted = ack.result == mavlink.MAV_RESULT_ACCEPTED
                self.records.link("armed" if armed else "disarmed", result=int(ack.result),
                                  accepted=accepted)
                if accepted:
                    return True
                if armed:
                    raise LinkDown(f"vehicle refused to arm (MAV_RESULT {ack.result})")
                return False
        self.records.link("no_arm_ack", armed=armed)
        if armed:
            raise LinkDown("no COMMAND_ACK to the arm command")
        return False

    # ------------------------------------------------------------------ bring-up
    def _heartbeat(self) -> bool:
        st = self.state
        if st.wrong_type is not None and st.wrong_type_s > st.last_heartbeat_s:
            cfg = self.config
            raise LinkDown(f"vehicle {cfg.target_system}/{cfg.target_component} on "
                           f"{cfg.link} is a {vehicle_type_name(st.wrong_type)} (HEARTBEAT "
                           f"type {st.wrong_type}), not a submarine; --any-vehicle-type "
                           "drives it anyway")
        return self.clock.monotonic() - st.last_heartbeat_s < HEARTBEAT_FRESH_S

    def _zenoh_up(self) -> bool:
        if self.frames.source is not None:  # a real camera: a decoded frame is the proof
            return self.frames.last_frame is not None
        return self.frames.last_frame is not None or self.state.token_alive

    def missing(self, heartbeat: bool) -> str:
        """Everything bring-up waited for in vain, in one line."""
        cfg, keys = self.config, self.keys
        gaps = []
        if not heartbeat:
            gaps.append(f"no MAVLink heartbeat from vehicle {cfg.target_system}/"
                        f"{cfg.target_component} on {cfg.link}")
        source = self.frames.source
        if source is not None and self.frames.last_frame is None:
            refused = sum(n for what, n in self.tally.bad_input.items()
                          if what in ("video sample", "video frame"))
            gaps.append(f"no usable camera frame from {source.spec_text}"
                        + (f" ({refused} malformed units refused)" if refused else "")
                        + (f" ({source.failure})" if source.failure else ""))
        elif not self._zenoh_up():
            refused = sum(n for what, n in self.tally.bad_input.items()
                          if what in ("frame attachment", "camera frame"))
            gaps.append(f"no camera frame on {keys.image}"
                        + (f" ({refused} malformed ones refused)" if refused else "")
                        + f" and no liveliness token {keys.alive} via Zenoh "
                        f"{self.zenoh_where}")
        return "; ".join(gaps) + f" within {cfg.connect_timeout:g} s"

    def bring_up(self, first: bool) -> None:
        """Wait for the vehicle, arm it, ask for telemetry. Raises LinkDown on time-out."""
        st = self.state
        end = self.clock.monotonic() + self.config.connect_timeout
        heartbeat = self.pump.wait_until(self._heartbeat, self.config.connect_timeout)
        if heartbeat:
            st.link_up = True
            self.mav.forget_stale_peers()
            st.next_heartbeat_s = 0.0  # now that the vehicle's address is known
        zenoh_up = self.pump.wait_until(self._zenoh_up, max(0.0, end - self.clock.monotonic()))
        if not (heartbeat and zenoh_up):
            raise LinkDown(self.missing(heartbeat))
        self.pump.pump(0.0)  # our GCS heartbeat goes first: the pre-arm check wants one
        self.arm(True)
        st.want_armed = True
        st.rearm_needed = False
        for msg_id in TELEMETRY.values():
            self.pump.send(self.mav.message_interval(msg_id, self.config.telemetry_hz))
        for name in FAILSAFE_PARAMS:  # the replies come through the pump, whenever they do
            self.pump.send(self.mav.param_read(name))
        self.records.link("connected" if first else "reconnected", signed=self.mav.signed)

    def recover(self) -> None:
        """After VehicleLost: wait for a vehicle to speak again, then bring it up."""
        st = self.state
        lost_at = self.clock.monotonic()
        # A new vehicle must speak (and, if it had one, bring its token back).
        while not (st.last_vehicle_s > lost_at and (st.token_alive or not st.token_seen)):
            self.pump.pump(0.2)
        st.lost = False
        self.frames.forget()
        self.lockstep.forget()
        st.vehicle_armed = False  # a new vehicle starts disarmed; bring_up arms it
        self.tally.reconnects += 1
        while True:
            try:
                self.bring_up(first=False)
                return
            except LinkDown as exc:  # keep waiting: the vehicle was here before
                self.records.link("reconnect_incomplete", why=str(exc))

    def shutdown_vehicle(self) -> None:
        """Thrusters neutral and disarm (waits briefly for the ACK). Never raises."""
        st = self.state
        if not st.link_up or st.lost:
            return
        st.shutting_down = True  # the pump keeps working but raises nothing now
        st.want_armed = False
        try:
            self.command(*NEUTRAL)
            self.arm(False, attempts=DISARM_ATTEMPTS)
        except (Stop, VehicleLost, LinkDown, LogWriteFailed, OSError):
            pass

    # ------------------------------------------------------------------ resets
    def query_reset(self, request: dict[str, Any]) -> ResetReply | None:
        """Ask sim/reset; the first reply that fits the contract (others are counted and
        dropped), without waiting for queryables that are slow or gone.

        The loop goes on meanwhile (GCS heartbeat, the vehicle's messages and frames, the
        link timer, a signal): a queryable that holds the query for the whole time-out
        must not silence the ground station or delay a Ctrl-C by seconds."""
        # Any queryable on the key may answer: only a reply to this query (its query_id)
        # whose counters follow the vehicle's is taken (lockstep.ResetExpectation).
        query_id = new_query_id()
        expect = self.lockstep.expect_reset()
        replies = self.zenoh.ask(self.keys.reset, {**request, "query_id": query_id},
                                 RESET_TIMEOUT_S)
        taken: list[ResetReply] = []

        def answered() -> bool:
            for raw in replies.take_all():
                try:
                    reply = ResetReply.parse(raw, query_id)
                    expect.check(reply)
                except ContractError as exc:
                    self.records.bad_input(exc, topics.SIM_RESET)
                    continue
                self.records.vehicle_json(topics.SIM_RESET, raw, reply.state,
                                          self.clock.time_ns())
                taken.append(reply)
                return True
            return replies.done

        # Zenoh ends the query at its time-out; the margin only covers a session that
        # never calls back at all.
        self.pump.wait_until(answered, RESET_TIMEOUT_S + 1.0)
        if replies.overflowed:
            self.records.link("reset_replies_overflowed", dropped=replies.overflowed)
        return taken[0] if taken else None
