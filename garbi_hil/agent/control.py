"""Control: episodes, and in each step act (observation -> policy -> MANUAL_CONTROL), settle
(reward, success, time-out from the agent's own perception) and learn (OLPOMDP).

    act():    observation -> policy -> action -> MANUAL_CONTROL sent; then log the step.
    settle(): after the control period (real time) or the next sim/step marker (lockstep):
              reward from the task rules, then one OLPOMDP update.

Everything model- or task-related is a call into ``garbi_hil.core``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from garbi_hil.agent.checkpoint import Checkpointer
from garbi_hil.agent.clock import Clock
from garbi_hil.agent.errors import LinkDown, StartupError, Stop
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.lockstep import MARKER_TIMEOUT_S, Lockstep
from garbi_hil.agent.pump import Pump, mode_name
from garbi_hil.agent.real_episodes import ButtonWatch, LostTimer, RealEpisodeRules, StartGate
from garbi_hil.agent.records import DeferringLog, Records, Tally
from garbi_hil.agent.session import NEUTRAL, RESET_TIMEOUT_S, Session
from garbi_hil.agent.startup import Setup
from garbi_hil.contract import log_topics as topics
from garbi_hil.core import olpomdp
from garbi_hil.core import policy as mlp
from garbi_hil.core import task as task_rules

EVENT_NAMES = {task_rules.EVENT_SUCCESS: "success", task_rules.EVENT_EDGE: "edge",
               task_rules.EVENT_STEP: "step", task_rules.EVENT_LOST: "lost"}
FIRST_FRAME_POKE_S = 0.5
"""Without a frame, a neutral command is sent this often (each advances one lockstep step)."""
STALE_FRAME_S = 0.5
"""Real time: with no usable camera frame for this long (about six camera periods, a sixth
of ArduSub's 3 s pilot-input failsafe) the agent commands neutral instead of the policy."""
NO_ACTION = -1
"""The action recorded for a command the policy did not choose (neutral, stale camera)."""


@dataclass
class Pending:
    """A command that was sent and whose outcome is not known yet."""

    scaled_obs: np.ndarray
    probs: np.ndarray
    hidden: np.ndarray
    action: int
    sent_ns: int


class Control:
    def __init__(self, setup: Setup, session: Session, pump: Pump, frames: Frames,
                 lockstep: Lockstep, records: Records, log: DeferringLog, tally: Tally,
                 checkpointer: Checkpointer, clock: Clock):
        self.setup = setup
        self.config = setup.config
        self.params = setup.params
        self.session = session
        self.pump = pump
        self.frames = frames
        self.lockstep = lockstep
        self.records = records
        self.log = log
        self.tally = tally
        self.checkpointer = checkpointer
        self.clock = clock
        self.learner = olpomdp.OlpomdpState.start(setup.policy.theta)
        self.rng = np.random.default_rng(self.config.seed)
        resume = setup.resume
        self.resumed_steps = resume.steps_total if resume else 0
        self.resumed_episodes = resume.episodes if resume else 0
        if resume is not None:
            self.learner = olpomdp.OlpomdpState(self.learner.theta, resume.trace.copy(),
                                                resume.baseline)
            self.rng.bit_generator.state = resume.rng_state
        self.reset_available: bool | None = None if self.config.reset else False
        self.reset_seed: int | None = None
        """The seed the current episode's reset asked for (None: none, or not seeded)."""
        self.reset_done = False
        """The current episode began with a sim/reset."""
        self.stale = False
        """The camera is stale (real time): the agent holds the vehicle neutral."""
        cfg = self.config
        self.real_rules = RealEpisodeRules.from_seconds(
            cfg.episode_pause, cfg.start_frames, cfg.lost_timeout, cfg.go_button,
            self.params.task.control_period_s)
        """Episodes without sim/reset (garbi_hil.agent.real_episodes)."""
        self.lost_timer: LostTimer | None = None
        """Set while an episode runs without sim/reset: it may end with the target lost."""
        self.end_reason = ""
        self.say = lambda text: None
        self.pump.state.go_button = ButtonWatch(cfg.go_button)

    # ------------------------------------------------------------------ episodes
    def _reset_request(self) -> tuple[dict[str, Any], int | None]:
        index = self.resumed_episodes + self.tally.episode
        plan = self.setup.reset_plan
        if plan:
            request = plan[index % len(plan)]
            seed = request.get("seed")
            return request, seed if isinstance(seed, int) and not isinstance(seed, bool) \
                else None
        seed = self.config.seed + index
        return {"seed": seed}, seed

    def start_episode(self) -> bool:
        """Reset (if there is a sim/reset) and begin an episode. False: no frame of the new
        episode came, and the episode was aborted at once."""
        t = self.tally
        t.steps_in_episode = 0
        t.episode_return = 0.0
        request, seed = self._reset_request()
        reply = None
        if self.reset_available is not False:
            # a reset holds the thrusters neutral until the next command: the vehicle's
            # outputs show that, not an override
            self.pump.state.override.commanded(self.clock.monotonic(), *NEUTRAL)
            reply = self.session.query_reset(request)
            if reply is None and self.setup.reset_plan:
                index = (self.resumed_episodes + t.episode) % len(self.setup.reset_plan)
                raise StartupError(f"no sim/reset reply to --resets entry {index} "
                                   f"{json.dumps(request)} (refused, or no queryable)")
            if reply is not None:
                self.reset_available = True
            elif self.reset_available is None:
                self.reset_available = False
                self.records.link("no_reset_queryable")
        self.reset_seed = seed if reply is not None else None
        self.reset_done = reply is not None
        frames = self.frames
        # Without a new reset, the newest frame is still this episode's only if it is no
        # older than the last reset answered: a frame from before it shows another world.
        own_frame = reply is not None or frames.episode_reset_count is None or (
            frames.last_frame is not None
            and frames.last_frame.reset_count >= frames.episode_reset_count)
        if reply is not None:
            count = reply.reset_count
            frames.episode_reset_count = count
            own_frame = self.pump.wait_until(lambda: frames.last_frame is not None
                                             and frames.last_frame.reset_count >= count,
                                             RESET_TIMEOUT_S)
            if not own_frame:
                self.records.link("no_frame_after_reset", reset_count=count)
            self.pump.pump(0.0)  # the reset's sim/step marker (lockstep) came before the reply
            last = frames.last_frame
            if last is not None and last.reset_count >= count:
                frames.tracker.start(last.sim_time_s, last.detection)
        if not own_frame and (frames.last_frame is None or self.lockstep.active):
            # No frame at all (a new vehicle), or lockstep, where a neutral command advances
            # the vehicle one step and brings a frame of the new episode: wait_first_frame
            # pokes for one. The frame of the episode before is not used.
            frames.last_frame = None
            own_frame = True
        if not own_frame:
            # Real time: the newest frame shows the world before the reset, and the camera
            # has been silent since. No step of this episode could be observed, so none is
            # taken and nothing is scored: the episode is aborted (never a success) and the
            # next one asks for a reset again.
            self.learner = olpomdp.begin_episode(self.learner, self.setup.learner_config)
            self.records.episode(topics.EPISODE_START, self.reset_seed, self.reset_done,
                                 False, "")
            self.records.episode(topics.EPISODE_ABORTED, self.reset_seed, self.reset_done,
                                 False, "no frame after reset")
            t.episodes_unobserved += 1
            t.episode += 1
            return False
        self.lost_timer = None
        if reply is None and self.reset_available is False:
            self.hold_until_start()
            self.lost_timer = LostTimer(self.real_rules.lost_steps)
        self.wait_first_frame()
        self.lockstep.settle_start()
        if reply is not None:
            self.lockstep.note_reset(reply, self.clock.time_ns())
        self.learner = olpomdp.begin_episode(self.learner, self.setup.learner_config)
        self.records.episode(topics.EPISODE_START, self.reset_seed, self.reset_done, False, "")
        return True

    def hold_until_start(self) -> None:
        """No sim/reset (--no-reset, a real vehicle): hold the vehicle neutral, one command
        per control period, until the next episode may start (the pause, the target in view
        away from the goal, the pilot's button: garbi_hil.agent.real_episodes)."""
        st, frames, task = self.pump.state, self.frames, self.params.task
        gate = StartGate(self.real_rules, first=self.tally.episode == 0,
                         presses=st.go_button.presses)
        waiting = gate.waiting_for()
        self.records.link("episode_hold", waiting_for=waiting)
        if self.config.progress:
            self.say(f"holding neutral before episode {self.tally.episode}: waiting for "
                     f"{waiting}")
        period = task.control_period_s
        lockstep = self.lockstep
        while not gate.ready:
            if self.pilot_has_it():
                # the pilot has the vehicle (another mode): send nothing until it is back,
                # and a disarm under the agent ends the dive (Stop)
                self.hold_for_pilot(self.say)
            if lockstep.active and lockstep.last is None and lockstep.commands:
                # lockstep was found mid-hold (--clock auto): the markers of the commands
                # sent before are still on their way, and with no last marker a wait would
                # take the first to come for the newest. Let them all come, then count on
                # from the newest, so that each later marker answers its own command.
                self.pump.wait_until(lambda: False, MARKER_TIMEOUT_S)
                lockstep.settle_start()
            before = frames.last_frame
            self.session.command(*NEUTRAL)
            if lockstep.active:
                # the command is a step: wait for its marker (and frame) as a policy step
                # does, so that no marker of the hold is left to answer the first command
                if not lockstep.wait_marker(self.pump.wait_until):
                    self.tally.marker_timeouts += 1
                    self.records.link("marker_timeout")
                self.log.release()
            else:
                self.pump.wait_until(lambda: False, period)
            frame = frames.last_frame
            tr = frames.tracker
            at_goal = task_rules.classify(tr.fx, tr.fy, tr.visible, task) == \
                task_rules.EVENT_SUCCESS
            gate.step(frame is not None and frame is not before, tr.visible, at_goal,
                      st.go_button.presses)
        self.records.link("episode_ready", held_steps=gate.held)

    def wait_first_frame(self) -> None:
        """No frame yet (a lockstep emulator without sim/reset draws one per step): send
        neutral commands, each advancing one lockstep period, until a frame arrives."""
        end = self.clock.monotonic() + self.config.connect_timeout
        frames = self.frames
        while frames.last_frame is None:
            if self.clock.monotonic() > end:
                raise LinkDown(f"no camera frames on "
                               f"{frames.camera_text or self.session.keys.image} within "
                               f"{self.config.connect_timeout:g} s")
            self.session.command(*NEUTRAL)
            self.pump.wait_until(lambda: frames.last_frame is not None, FIRST_FRAME_POKE_S)
        self.lockstep.settle_start()

    def end_episode(self, success: bool, reason: str, say) -> None:
        t = self.tally
        t.episodes_done += 1
        t.successes += int(success)
        t.returns.append(t.episode_return)
        if self.config.progress:
            limit = self.setup.episode_limit
            of = f"/{limit}" if limit is not None else ""
            say(f"episode {t.episode} {reason} in {t.steps_in_episode} steps, return "
                f"{t.episode_return:.1f} ({t.episodes_done}{of} done, {t.successes} successes)")
        self.records.episode(topics.EPISODE_END, self.reset_seed, self.reset_done, success,
                             reason)
        if self.config.learn:
            self.log_weights()
        t.episode += 1

    def abort_episode(self, why: str) -> None:
        """The vehicle went away mid-episode: neutral (if it can hear), and the episode
        ends as aborted."""
        self.log.release()
        self.records.link("vehicle_lost", why=why)
        try:
            self.session.command(*NEUTRAL)
        except OSError:
            pass
        if self.tally.steps_in_episode:
            self.records.episode(topics.EPISODE_ABORTED, self.reset_seed, self.reset_done,
                                 False, "vehicle lost")
            self.tally.episode += 1
        self.log.flush()

    def interrupt_episode(self, why: str) -> None:
        """The pilot took the vehicle (a disarm, another mode): the episode ends as aborted,
        neither a success nor a failure of the policy, and its last step is not learned."""
        self.log.release()
        self.records.episode(topics.EPISODE_ABORTED, self.reset_seed, self.reset_done, False,
                             why)
        self.tally.episode += 1
        self.tally.steps_in_episode = 0  # no episode is open until the next start

    def pilot_has_it(self) -> str | None:
        """Why the agent must not drive now (None: it may)."""
        st = self.pump.state
        if st.not_mine is not None:
            return st.not_mine
        if not self.pump.in_own_mode():
            return f"mode {mode_name(st.vehicle_mode)}"
        return None

    def hold_for_pilot(self, say) -> None:
        """Disarmed under the agent: the dive ends (Stop), and the vehicle is not re-armed.
        Another mode: wait, sending nothing (any MANUAL_CONTROL would compete with the
        pilot's; the last one to arrive wins), until the vehicle is back in the agent's
        mode. Raises Stop or VehicleLost like the pump."""
        st = self.pump.state
        if st.not_mine is not None:
            self.stop_for_pilot(say)
        if self.pump.in_own_mode():
            return
        say(f"vehicle in mode {mode_name(st.vehicle_mode)}, not {self.config.flight_mode}: "
            "the pilot has it; waiting, sending nothing")
        if not self.lockstep.active:
            # Once, so that the last command the vehicle holds from the agent is neutral
            # (ArduSub keeps an RC override for seconds): a pilot who switches back must
            # not get the agent's last thrust.
            self.session.command(*NEUTRAL)
        since = self.clock.monotonic()
        self.records.link("paused", mode=mode_name(st.vehicle_mode), own=self.config.flight_mode)
        try:
            while not self.pump.in_own_mode() and st.not_mine is None:
                self.pump.pump(0.2)
        finally:
            self.tally.paused_s += self.clock.monotonic() - since
        if st.not_mine is not None:
            self.stop_for_pilot(say)
        say(f"vehicle back in {self.config.flight_mode}; going on")
        self.records.link("resumed", mode=self.config.flight_mode,
                          paused_s=round(self.clock.monotonic() - since, 3))

    def stop_for_pilot(self, say) -> None:
        """The vehicle was disarmed under the agent: it stays disarmed, the dive ends."""
        st = self.pump.state
        st.stop_reason = st.stop_reason or st.not_mine
        say(f"{st.not_mine}: not re-arming; the dive ends")
        raise Stop(st.stop_reason)

    # ------------------------------------------------------------------ one step
    def camera_stale(self) -> bool:
        """Real time: no usable frame for STALE_FRAME_S. (In lockstep the vehicle does not
        move without a command, so an old frame is still the present.)"""
        frame = self.frames.last_frame
        if self.lockstep.active or frame is None:
            return False
        return self.clock.time_ns() - frame.arrival_ns > STALE_FRAME_S * 1e9

    def act(self) -> Pending:
        obs = self.frames.tracker.observation
        scaled = obs * self.setup.scale
        probs, hidden = mlp.forward(self.learner.theta, scaled, self.setup.policy.shape)
        u = float(self.rng.random())
        greedy = self.config.greedy
        action = mlp.greedy_action(probs) if greedy else mlp.sample_action(probs, u)
        stale = self.camera_stale()
        if stale != self.stale:  # say it once when it starts and once when it ends
            self.stale = stale
            self.records.link("camera_stale" if stale else "camera_fresh")
        if stale:
            # Every action of the table thrusts: acting on a frozen picture would drive the
            # vehicle blind. Hold it still and learn nothing from the step.
            self.tally.stale_steps += 1
            action = NO_ACTION
            surge, yaw = NEUTRAL
        else:
            surge, yaw = self.params.actions.command(action)
        sent = self.session.command(surge, yaw, action)
        self.log.release()
        # logging comes after the command is on its way
        frame = self.frames.last_frame
        self.records.step(obs, self.frames.tracker.visible, frame.seq if frame else -1, probs,
                          action, u, greedy, sent)
        if frame is not None:
            age_ms = (sent - frame.capture_ns) / 1e6
            proc_ms = (sent - frame.arrival_ns) / 1e6
            last = self.lockstep.last
            active = self.lockstep.active
            marker_ms = (sent - last.arrival_ns) / 1e6 if active and last else None
            self.tally.frame_ages_ms.append(age_ms)
            self.tally.latencies_ms.append(proc_ms)
            self.records.latency(frame.seq, age_ms, proc_ms, marker_ms, active, sent)
        return Pending(scaled, probs, hidden, action, sent)

    def settle(self, pending: Pending) -> tuple[bool, bool]:
        """Reward and learning for the step just completed. Returns (done, success)."""
        task = self.params.task
        tr = self.frames.tracker
        event = task_rules.classify(tr.fx, tr.fy, tr.visible, task)
        reward = task_rules.reward_for(event, task)
        t = self.tally
        t.steps_in_episode += 1
        t.steps_total += 1
        t.episode_return += reward
        if self.config.learn and pending.action != NO_ACTION:
            self.learn(pending, reward)
        success = event == task_rules.EVENT_SUCCESS
        timeout = task_rules.is_timeout(t.steps_in_episode, task)
        self.records.reward(reward, EVENT_NAMES[event], success, timeout)
        lost = self.lost_timer is not None and self.lost_timer.step(tr.visible)
        self.end_reason = ("success" if success else "timeout" if timeout
                           else "lost" if lost else "")
        return success or timeout or lost, success

    def learn(self, pending: Pending, reward: float) -> None:
        shape = self.setup.policy.shape
        config = self.setup.learner_config
        with np.errstate(all="ignore"):
            grad = mlp.grad_log_prob(self.learner.theta, pending.scaled_obs, pending.action,
                                     shape, pending.probs, pending.hidden)
            grad_h = (mlp.grad_entropy(self.learner.theta, pending.scaled_obs, shape,
                                       pending.probs, pending.hidden)
                      if config.entropy_weight > 0.0 else None)
            new = olpomdp.update(self.learner, grad, reward, config, grad_h)
        if (np.all(np.isfinite(new.theta)) and np.all(np.isfinite(new.trace))
                and math.isfinite(new.baseline)):
            self.learner = new
        else:
            self.tally.skipped_updates += 1
            self.records.learner("non_finite_update_skipped", reward=reward,
                                 skipped=self.tally.skipped_updates)
        if self.tally.steps_total % max(1, self.config.weights_every) == 0:
            self.log_weights()

    def log_weights(self) -> None:
        theta = self.learner.theta
        self.records.weights(theta, float(np.linalg.norm(theta)),
                             float(np.linalg.norm(self.learner.trace)))

    def save_checkpoint(self, why: str) -> None:
        t = self.tally
        state = self.checkpointer.save(
            self.setup.policy, self.learner, self.rng, self.setup.learner_config,
            self.resumed_steps + t.steps_total, self.resumed_episodes + t.episodes_done,
            self.setup.policy_sha256, t.skipped_updates)
        self.records.learner("checkpoint", path=str(self.checkpointer.path), why=why,
                             steps_total=state["steps_total"])

    # ------------------------------------------------------------------ the loop
    def dive(self, say) -> None:
        """Episodes until --episodes, --duration or a signal. Raises VehicleLost."""
        period = self.params.task.control_period_s
        limit = self.setup.episode_limit
        st = self.pump.state
        self.say = say
        learning = self.config.learn and self.checkpointer.path is not None
        t = self.tally
        while limit is None or t.episodes_done + t.episodes_unobserved < limit:
            self.hold_for_pilot(say)
            if not self.start_episode():
                continue
            done = success = False
            tick = self.clock.monotonic()
            while not done:
                if self.pilot_has_it():
                    break
                if st.rearm_needed:
                    st.rearm_needed = False
                    try:
                        self.session.arm(True)
                    except LinkDown as exc:  # refused for now: go on, try again later
                        self.records.link("rearm_failed", why=str(exc))
                pending = self.act()
                if self.lockstep.active:
                    # the command is out: now handle what came with the last step (telemetry,
                    # ground truth); the marker wait itself looks at frames and markers only
                    self.pump.pump(0.0)
                    while not self.lockstep.wait_marker(self.pump.wait_step):
                        self.tally.marker_timeouts += 1
                        self.records.link("marker_timeout")
                        pending.sent_ns = self.session.command(
                            *self.params.actions.command(pending.action), pending.action)
                        self.pump.pump(0.0)  # the link timer, heartbeats, a lost vehicle
                else:
                    tick += period
                    now = self.clock.monotonic()
                    if tick < now - period:  # fell far behind: do not try to catch up
                        tick = now
                    while True:
                        left = tick - self.clock.monotonic()
                        if left <= 0:
                            break
                        self.pump.pump(left)
                        if self.lockstep.active:  # auto clock: a marker just arrived
                            self.lockstep.wait_marker(self.pump.wait_until)
                            break
                if self.pilot_has_it():
                    break  # the vehicle was not the agent's during this step: not scored
                done, success = self.settle(pending)
                if learning and self.checkpointer.due():
                    self.save_checkpoint("periodic")
            if done:
                self.end_episode(success, self.end_reason or "timeout", say)
            else:
                self.interrupt_episode(self.pilot_has_it() or "pilot")
