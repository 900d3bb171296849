"""The onboard agent: perception -> policy -> MANUAL_CONTROL, online learning, dive log.

One thread does everything, which is what makes it easy to reason about. The work is split
into rooms with one job each, built by :func:`assemble` around the transports:

* ``startup``: options, policy and checkpoint loading (before anything is opened);
* ``records``: every log write, through the contract's builders; the tally of counters;
* ``pump``: the select loop, handing each arrival to its room;
* ``frames``: validate, decode, detect, track features;
* ``lockstep``: the sim/step marker protocol;
* ``session``: bring-up, arming, resets, recovery, safe shutdown;
* ``control``: episodes, act, settle, learn; ``checkpoint``: the learner on disk.

This module keeps the run itself: open the log and the links, handle signals, recover
from a lost vehicle, and report.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.agent import camera_source, perception
from garbi_hil.agent import link as links
from garbi_hil.agent.checkpoint import Checkpointer
from garbi_hil.agent.clock import Clock
from garbi_hil.agent.config import AgentConfig
from garbi_hil.agent.control import Control
from garbi_hil.agent.dive_log import DiveLogWriter, LogWriteError
from garbi_hil.agent.errors import LinkDown, LogWriteFailed, StartupError, Stop, VehicleLost
from garbi_hil.agent.frames import Frames
from garbi_hil.agent.lockstep import Lockstep
from garbi_hil.agent.pump import LinkState, Pump
from garbi_hil.agent.records import DeferringLog, Records, Tally
from garbi_hil.agent.session import Session
from garbi_hil.agent.startup import Setup, learner_settings, prepare
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core.params import GarbiParams
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.view.live_view import LiveView, LiveViewError, Tee, parse_address

__all__ = ["Agent", "Rooms", "assemble", "learner_settings"]


@dataclass
class Rooms:
    """One dive's rooms, wired together."""

    records: Records
    frames: Frames
    lockstep: Lockstep
    pump: Pump
    session: Session
    control: Control


def assemble(setup: Setup, log: DeferringLog, tally: Tally, mav: Any, zenoh: Any, wake: Any,
             clock: Clock, keys: VehicleKeys, zenoh_where: str = "",
             state: LinkState | None = None, source: Any = None,
             intrinsics: Any = None) -> Rooms:
    """The rooms of one dive around its transports (real ones, or fakes in tests).
    ``source``: a ``camera_source`` frame source instead of the JPEG contract."""
    cfg = setup.config
    records = Records(log, tally, clock, setup.params.camera)
    frames = Frames(setup.params, records, tally, clock, source=source,
                    intrinsics=intrinsics)
    # an H.264 camera has no sim/step markers to wait for: it runs in real time
    lockstep = Lockstep(cfg.clock if source is None else "realtime", records, log, frames)
    pump = Pump(cfg, mav, zenoh, wake, clock, records, log, frames, lockstep,
                state or LinkState())
    session = Session(cfg, pump, keys, zenoh_where, records, frames, lockstep, tally, clock)
    checkpointer = Checkpointer(cfg.checkpoint, cfg.checkpoint_every, clock)
    control = Control(setup, session, pump, frames, lockstep, records, log, tally,
                      checkpointer, clock)
    return Rooms(records, frames, lockstep, pump, session, control)


def default_log_path(clock: Clock) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.time_ns() / 1e9))
    return Path("dives") / f"{stamp}.mcap"


class Agent:
    def __init__(self, config: AgentConfig, params: GarbiParams | None = None,
                 out=None, clock: Clock | None = None):
        self.setup = prepare(config, params)  # StartupError, PolicyFileError -> exit 2
        self.config = config = self.setup.config  # --link in pymavlink's form
        try:
            self.keys = VehicleKeys(config.vehicle_id)
        except ContractError as exc:
            raise StartupError(str(exc)) from exc
        self.out = out
        """Where the agent's lines go; None: sys.stdout at the time of writing."""
        self.clock = clock or Clock()
        self.tally = Tally()
        self.state = LinkState()
        self.log_path = Path(config.log) if config.log else default_log_path(self.clock)
        self.live: LiveView | None = None
        """The live Foxglove view, with --foxglove."""
        self.rooms: Rooms | None = None
        """Built once the links are open."""
        self.came_up = False
        """The vehicle came up once. A start that fails before, with nothing heard from
        the link, leaves no dive log: ``garbi-log summary dives/`` would count the junk."""

    def say(self, text: str) -> None:
        print(f"garbi-agent: {text}", file=self.out or sys.stdout, flush=True)

    # ------------------------------------------------------------------ the run
    def run(self) -> int:
        cfg = self.config
        try:
            writer = DiveLogWriter(self.log_path, flush_interval_s=cfg.flush_interval,
                                   time_ns=self.clock.time_ns, monotonic=self.clock.monotonic)
        except LogWriteError as exc:
            raise LogWriteFailed(f"{exc.strerror}; no vehicle was being driven") from exc
        except OSError as exc:
            raise StartupError(f"cannot write log {self.log_path}: {exc.strerror}") from exc
        live = None
        if cfg.foxglove:
            try:
                live = LiveView(*parse_address(cfg.foxglove), name="garbi-agent")
            except LiveViewError as exc:
                writer.finish()
                self.log_path.unlink(missing_ok=True)  # a failed start leaves no log
                raise StartupError(str(exc)) from exc
        self.live = live
        log = DeferringLog(Tee(writer, live))
        wake = links.Wakeup()
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum, _frame):
            self.state.stop_reason = signal.Signals(signum).name
            wake.signal()

        for s in previous:
            signal.signal(s, on_signal)
        mav = None
        source = None
        try:
            self.write_metadata(log)
            verifier = links.load_verifier(cfg.signing_key)
            if cfg.link != links.ZENOH_LINK:
                mav = links.MavLink(cfg.link, verifier, cfg.target_system,
                                    cfg.target_component, cfg.sysid, cfg.compid)
            conf, where = links.zenoh_config(cfg)
            try:
                session = links.zenoh.open(conf)
            except Exception as exc:  # noqa: BLE001 - zenoh raises ZError for bad endpoints
                raise links.LinkError(f"cannot open Zenoh session ({where}): "
                                      f"{links.one_line(exc)}") from exc
            with session:
                if cfg.link == links.ZENOH_LINK:  # MAVLink on this session (BlueOS keys)
                    mav = links.ZenohMavLink(session, verifier, cfg.target_system,
                                             cfg.target_component, cfg.sysid, cfg.compid)
                spec = self.setup.camera
                zl = links.ZenohLink(session, self.keys, wake, self.clock.time_ns,
                                     images=spec.kind == "zenoh")
                try:
                    source = camera_source.open_source(
                        spec, session, wake, self.setup.intrinsics, cfg.connect_timeout,
                        self.clock.time_ns)
                    self.rooms = assemble(self.setup, log, self.tally, mav, zl, wake,
                                          self.clock, self.keys, where, self.state,
                                          source, self.setup.intrinsics)
                    return self._run_linked(self.rooms, where)
                finally:
                    if self.rooms is not None:
                        self.rooms.session.shutdown_vehicle()
                    if cfg.link == links.ZENOH_LINK and mav is not None:
                        mav.undeclare()  # before the session closes; its fd after
                    zl.close()
                    if source is not None:
                        source.close()
        except LogWriteFailed as exc:
            st = self.state
            vehicle = ("vehicle left neutral and disarmed" if st.link_up and not st.lost
                       else "no vehicle was being driven")
            raise LogWriteFailed(f"{exc}; dive stopped, {vehicle}") from exc
        except LinkDown as exc:
            if self.heard():  # the log holds what came: say where
                raise LinkDown(f"{exc} (what came is in {self.log_path})") from exc
            raise
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            self.finish(log)
            if live is not None:
                live.close()
            if mav is not None:
                mav.close()
            wake.close()

    def _run_linked(self, rooms: Rooms, where: str) -> int:
        cfg = self.config
        try:
            rooms.session.bring_up(first=True)
        except Stop:
            return 0
        self.came_up = True
        if cfg.duration is not None:
            self.state.deadline = self.clock.monotonic() + cfg.duration
        source = rooms.frames.source
        camera = (f"camera via Zenoh {where} {self.keys.image}" if source is None
                  else f"camera {source.describe()}")
        self.say(f"vehicle {cfg.target_system} up on {getattr(rooms.pump.mav, 'url', cfg.link)}"
                 f" as GCS {cfg.sysid}/{cfg.compid}"
                 f"{' (signed)' if rooms.pump.mav.signed else ''}, {camera}; logging to "
                 f"{self.log_path}"
                 f"{f', live view on {self.live.url}' if self.live else ''}")
        if source is not None:
            intr = self.setup.intrinsics
            size = source.stream.counts.size
            self.say(f"camera {source.spec_text}: "
                     + (intr.describe() if intr else
                        camera_source.default_intrinsics_text(self.setup.params.camera))
                     + (f"; frame size {size[0]}x{size[1]} from the stream" if size else "")
                     + "; frame age per step on /agent/latency, measured from "
                     + source.age_origin)
        need_recover = False
        while True:
            try:
                if need_recover:
                    rooms.session.recover()
                    self.say(f"vehicle back (reconnect {self.tally.reconnects}); continuing")
                    need_recover = False
                rooms.control.dive(self.say)
                return 0
            except Stop:
                return 0
            except VehicleLost as exc:
                rooms.control.abort_episode(str(exc))
                self.say(f"vehicle lost ({exc}); thrusters neutral, waiting for it to come "
                         "back")
                need_recover = True

    def heard(self) -> bool:
        """Anything came from the link: a MAVLink message of the vehicle's system (also of
        a refused type), a frame, a liveliness token, or a refused sample."""
        st, t = self.state, self.tally
        return (st.last_vehicle_s > -math.inf or st.wrong_type is not None or st.token_seen
                or t.frames_received > 0 or sum(t.bad_input.values()) > 0)

    # ------------------------------------------------------------------ records of the run
    def write_metadata(self, log: DeferringLog) -> None:
        s = self.setup
        log.add_metadata(topics.AGENT_METADATA, {
            "config": dataclasses.asdict(self.config),
            "learner": dataclasses.asdict(s.learner_config),
            "policy_path": str(s.policy_path) if s.policy_path else "",
            "policy_sha256": s.policy_sha256 or "",
            "policy_metadata": s.policy.metadata,
            "params": s.params.to_dict(),
            "perception": dataclasses.asdict(perception.PerceptionConfig()),
            "initial_theta": [float(v) for v in s.policy.theta],
            "resumed": {"steps_total": s.resume.steps_total,
                        "episodes": s.resume.episodes} if s.resume else {},
            "code_version": code_version(),
            "versions": environment(),
            "started_utc": self.clock.utc(),
        })

    def summary(self, log: DeferringLog | None = None) -> dict[str, Any]:
        t = self.tally
        lat = np.asarray(t.latencies_ms) if t.latencies_ms else np.zeros(0)
        out = {
            "episodes": t.episodes_done, "successes": t.successes,
            "success_rate": t.successes / t.episodes_done if t.episodes_done else 0.0,
            "mean_return": float(np.mean(t.returns)) if t.returns else None,
            "steps": t.steps_total, "frames": t.frames_received,
            "frames_dropped": t.frames_dropped, "seq_discontinuities": t.seq_discontinuities,
            "bad_input": dict(t.bad_input), "bad_input_total": sum(t.bad_input.values()),
            "reconnects": t.reconnects, "skipped_updates": t.skipped_updates,
            "marker_timeouts": t.marker_timeouts, "stale_steps": t.stale_steps,
            "episodes_unobserved": t.episodes_unobserved, "pilot_disarms": t.pilot_disarms,
            "failsafe_disarms": t.failsafe_disarms, "mode_changes": t.mode_changes,
            "paused_s": t.paused_s, "overrides": t.overrides,
            "override_samples": t.override_samples,
            "latency_ms_median": float(np.median(lat)) if lat.size else None,
            "stop_reason": self.state.stop_reason or "done"}
        if log is not None:
            out["log_bad_times"] = log.writer.bad_times
        if self.rooms is not None:
            out["ring_overwritten"] = {name: ring.overwritten
                                       for name, ring in self.rooms.pump.zenoh.rings.items()}
            if self.rooms.frames.source is not None:
                out["camera"] = self.rooms.frames.source.stats()
            if self.rooms.pump.mav.signed:
                out["signing"] = self.rooms.pump.mav.signing_counts()
            if isinstance(self.rooms.pump.mav, links.ZenohMavLink):
                out["mavlink_zenoh_drops"] = self.rooms.pump.mav.drop_counts()
        return out

    def finish(self, log: DeferringLog) -> None:
        """Checkpoint, summary, close the log. Best effort, and says what happened."""
        self.state.shutting_down = True
        rooms = self.rooms
        if self.config.learn and self.config.checkpoint and rooms is not None:
            try:
                rooms.control.save_checkpoint("exit")
            except (OSError, LogWriteFailed) as exc:
                self.say(f"could not write checkpoint: {exc}")
        summary = self.summary(log)
        try:
            if not log.failed:
                log.add_metadata(topics.SUMMARY_METADATA, summary)
        except LogWriteFailed:
            pass
        finally:
            try:
                log.finish()
            except LogWriteFailed:
                pass
        if log.failed:
            return  # the command line says what happened, in one line
        if not self.came_up:
            if not self.heard():
                self.log_path.unlink(missing_ok=True)  # the error line says why, on stderr
            if self.state.stop_reason:  # stopped while waiting: no error line follows
                kept = f"log {self.log_path}" if self.heard() else "no log kept"
                self.say(f"stopped before the vehicle came up; {kept}")
            return
        bad = summary["bad_input_total"]
        refused = f", {bad} malformed inputs refused" if bad else ""
        if summary["episodes"] or summary["steps"]:
            mean = summary["mean_return"]
            self.say(f"{summary['episodes']} episodes, {summary['successes']} successes, "
                     f"mean return {'n/a' if mean is None else f'{mean:.1f}'}, "
                     f"{summary['steps']} steps{refused}; log {self.log_path}")
        else:
            self.say(f"no episode ran{refused}; log {self.log_path}")
