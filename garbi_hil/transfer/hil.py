"""Settings (b) and (c): the policy over the HIL link, emulator in lockstep, agent with vision.

For each setting a fresh emulator (``--lockstep``, optionally ``--mismatch PRESET``) and a
fresh ``garbi-agent`` run as child processes on free 127.0.0.1 ports. The camera presets
(``CAMERA_PRESETS``) fly the H.264 camera instead of the JPEG contract, in real time as on a
BlueOS vehicle (docs/video.md): ``h264`` on BlueOS's Zenoh key, ``h264-loss`` as RTP through
a relay (``garbi_hil.rig.netem``) that drops ``VIDEO_LOSS`` of the datagrams. The agent reads the
plan with ``--resets`` (episode k is placed at target k through ``sim/reset``), prints one
line per episode with ``--progress`` (counted here for the progress display) and writes an
MCAP dive log. The episode results are then read back from that log:

* ``/agent/episode`` "end" records: return, steps, success as the agent saw them (its own
  perception decides success, as on the real vehicle);
* ``/sim/reset`` replies, in the order of the "start" records: which reset belongs to which
  episode, and where the emulator really put the target (checked against the plan);
* ``/sim/state`` (ground truth): the robot's path, and whether the true state agreed that
  the episode ended in the goal window.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from garbi_hil.cli_common import EXIT_NO_LINK
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes
from garbi_hil.review.reader import read_log
from garbi_hil.rig.loopback import Children, LoopbackLink
from garbi_hil.transfer.stats import EpisodeResult
from garbi_hil.transfer.targets import Target

TARGET_TOLERANCE_M = 1e-6
"""The emulator must place each target where the plan says, to this precision."""
PROGRESS_EVERY_S = 2.0
_EPISODE_LINE = re.compile(r"episode (\d+) (\w+) in (\d+) steps.*\((\d+)(?:/\d+)? done, "
                           r"(\d+) successes\)")


CAMERA_PRESETS = {
    "h264": "H.264 camera on BlueOS's Zenoh key video/garbi/stream, real time",
    "h264-loss": "RTP/H.264 camera through a relay dropping 2 % of datagrams, real time",
}
VIDEO_LOSS = 0.02


@dataclass(frozen=True)
class HilSetting:
    name: str
    """Label in tables and file names: "hil" for the nominal link, else the preset."""
    mismatch: str | None = None
    """``--mismatch`` for the emulator: a preset, comma-joined presets, or None."""
    camera: str | None = None
    """A ``CAMERA_PRESETS`` name: the H.264 camera, in real time; None: JPEG, lockstep."""

    @property
    def nominal(self) -> bool:
        return self.mismatch is None and self.camera is None

    @property
    def slug(self) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name)


@dataclass
class HilRun:
    setting: HilSetting
    planned: int
    episodes: list[EpisodeResult] = field(default_factory=list)
    status: str = "not run"
    """"complete", "time limit", "no link", "error"."""
    error: str | None = None
    wall_s: float = 0.0
    steps: int = 0
    steps_per_s: float | None = None
    log: Path | None = None
    agent_exit: int | None = None


class _Progress:
    """Counts the agent's ``--progress`` lines (called from its output thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.done = 0
        self.successes = 0

    def on_line(self, line: str) -> None:
        m = _EPISODE_LINE.search(line)
        if m:
            with self.lock:
                self.done, self.successes = int(m.group(4)), int(m.group(5))

    def snapshot(self) -> tuple[int, int]:
        with self.lock:
            return self.done, self.successes


def run_hil(policy_path: Path, plan: list[Target], setting: HilSetting, out_dir: Path, *,
            seed: int, greedy: bool, deadline: float, keep_paths: set[int],
            say: Callable[[str], None] = print, connect_timeout: float = 30.0,
            cancel: threading.Event | None = None,
            agent_extra: Sequence[str] = ()) -> HilRun:
    """Run the whole plan over the link until done, the monotonic ``deadline``, or
    ``cancel`` (set by another thread); the processes are stopped in every case.
    ``agent_extra``: more garbi-agent options (studies/adapt/run.py adds ``--learn`` ...)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    resets = out_dir / "resets.json"
    resets.write_text(json.dumps([t.reset_request() for t in plan], indent=1) + "\n")
    log = out_dir / "dive.mcap"
    log.unlink(missing_ok=True)
    run = HilRun(setting, len(plan), log=log)
    link = LoopbackLink()
    emulator_args = ["--seed", str(seed)] if setting.camera else ["--lockstep", "--seed",
                                                                    str(seed)]
    if setting.mismatch:
        emulator_args += ["--mismatch", setting.mismatch]
    agent_args = ["--clock", "realtime" if setting.camera else "lockstep", "--policy",
                  str(policy_path), "--resets", str(resets),
                  "--log", str(log), "--seed", str(seed), "--progress",
                  "--connect-timeout", f"{connect_timeout:g}"]
    if greedy:
        agent_args.append("--greedy")
    agent_args += list(agent_extra)
    progress = _Progress()
    started = time.monotonic()
    with Children() as children, _camera(setting, out_dir) as camera:
        emulator_args += camera.emulator_args
        agent_args += camera.agent_args
        emulator = children.emulator(link, *emulator_args, log=out_dir / "emulator.log")
        camera.wait_ready()
        agent = children.agent(link, *agent_args, log=out_dir / "agent.log",
                               on_line=progress.on_line)
        next_say, last_said = started + PROGRESS_EVERY_S, (-1, -1)
        while True:
            code = agent.wait(0.25)
            now = time.monotonic()
            if code is not None:
                run.agent_exit = code
                if code == 0:
                    run.status = "complete"
                elif code == EXIT_NO_LINK:
                    run.status, run.error = "no link", agent.tail(2)
                else:
                    run.status, run.error = "error", f"agent exit {code}: {agent.tail(2)}"
                break
            if emulator.poll() is not None:
                run.status = "error"
                run.error = f"emulator exited ({emulator.poll()}): {emulator.tail(3)}"
                break
            if now >= deadline:
                run.status = "time limit"
                break
            if cancel is not None and cancel.is_set():
                run.status = "cancelled"
                break
            if now >= next_say:
                snap = progress.snapshot()
                if snap != last_said:
                    say(f"  [{setting.name}] {snap[0]}/{len(plan)} episodes, {snap[1]} "
                        f"successes, {now - started:.0f} s")
                    last_said = snap
                next_say = now + PROGRESS_EVERY_S
        if agent.poll() is None:
            run.agent_exit = agent.stop()  # SIGINT: the agent disarms and closes its log
    run.wall_s = time.monotonic() - started
    if log.is_file():
        _read_results(run, plan, keep_paths)
    elif run.status == "complete":
        run.status, run.error = "error", f"the agent wrote no log at {log}"
    return run


class _Camera:
    """The camera a setting flies: nothing to add for the JPEG contract; the emulator's and
    the agent's H.264 options, and for ``h264-loss`` the lossy relay, for a camera preset."""

    def __init__(self, setting: HilSetting, out_dir: Path):
        self.preset = setting.camera
        self.emulator_args: list[str] = []
        self.agent_args: list[str] = []
        self.relay = None
        self._sdp = out_dir / "emulator.sdp"
        self._agent_sdp = out_dir / "agent.sdp"
        self._target = 0
        if self.preset == "h264":
            self.emulator_args = ["--video-zenoh", "garbi"]
            self.agent_args = ["--camera", "blueos:video/garbi/stream"]
        elif self.preset == "h264-loss":
            import socket

            from garbi_hil.rig.impairment import Impairment
            from garbi_hil.rig.loopback import free_port
            from garbi_hil.rig.netem import ProxyThread
            self._target = free_port(socket.SOCK_DGRAM)
            self.relay = ProxyThread(udp=[(("127.0.0.1", 0), ("127.0.0.1", self._target))],
                                     forward=Impairment(loss=VIDEO_LOSS), seed=1)
            self.relay.start()
            self._sdp.unlink(missing_ok=True)
            self.emulator_args = ["--video-rtp",
                                  f"udp://127.0.0.1:{self.relay.udp_ports[0]}",
                                  "--video-sdp", str(self._sdp)]
            self.agent_args = ["--camera", f"sdp:{self._agent_sdp}"]

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """RTP: the emulator's SDP, rewritten for the port the relay delivers to."""
        if self.relay is None:
            return
        end = time.monotonic() + timeout_s
        while not self._sdp.exists() and time.monotonic() < end:
            time.sleep(0.05)
        if self._sdp.exists():
            text = self._sdp.read_text().replace(f"m=video {self.relay.udp_ports[0]} ",
                                                 f"m=video {self._target} ")
            self._agent_sdp.write_text(text)  # else the agent says it cannot read it

    def __enter__(self) -> _Camera:
        return self

    def __exit__(self, *exc) -> None:
        if self.relay is not None:
            self.relay.stop()


def _camera(setting: HilSetting, out_dir: Path) -> _Camera:
    return _Camera(setting, out_dir)


RESULT_TOPICS = (topics.EPISODE, topics.SIM_RESET, topics.SIM_STATE)


def _read_results(run: HilRun, plan: list[Target], keep_paths: set[int]) -> None:
    # only what the results need: a long dive's frames would otherwise all be held in memory
    dive = read_log(run.log, RESULT_TOPICS)
    eps = episodes(dive)
    started = [e for e in eps if e.start_ns is not None]
    ended = [e for e in eps if e.ended and e.episode is not None  # not aborted, not cut
             and e.steps is not None and e.episode_return is not None]
    resets = dive.data(topics.SIM_RESET)
    states: dict[int, list[dict]] = defaultdict(list)
    for s in dive.data(topics.SIM_STATE):
        states[int(s.get("reset_count", -1))].append(s)
    reset_of = {e.episode: reset for e, reset in zip(started, resets, strict=False)}
    problems = []
    for end in ended:
        k = end.episode
        if k >= len(plan):
            continue
        target = plan[k]
        reset = reset_of.get(k)
        if reset is None:
            problems.append(f"episode {k}: no sim/reset record")
            continue
        placed = reset.get("target", {})
        dx = abs(float(placed.get("x_m", np.nan)) - target.x_m)
        dy = abs(float(placed.get("y_m", np.nan)) - target.y_m)
        if not (dx <= TARGET_TOLERANCE_M and dy <= TARGET_TOLERANCE_M):
            problems.append(f"episode {k}: target placed at {placed}, planned "
                            f"({target.x_m:.6f}, {target.y_m:.6f})")
            continue
        # Steps 1..n of this episode: the agent's shutdown command may add one more step
        # to the last episode, which is not part of it.
        steps = end.steps
        path = sorted((s for s in states.get(int(reset.get("reset_count", -1)), [])
                       if 0 < int(s.get("episode_step", 0)) <= steps),
                      key=lambda s: int(s.get("episode_step", 0)))
        last = path[-1] if path and int(path[-1].get("episode_step", 0)) == steps else None
        true_success = bool(last.get("success")) if last is not None else None
        xy = None
        if k in keep_paths:
            rows = [reset] + path
            xy = np.array([[float(r["robot"]["x_m"]), float(r["robot"]["y_m"])] for r in rows])
        run.episodes.append(EpisodeResult(k, end.episode_return, steps, end.success, xy,
                                          true_success))
    if problems:
        run.status = "error"
        run.error = "; ".join(problems[:3]) + (f" (+{len(problems) - 3} more)"
                                                if len(problems) > 3 else "")
    run.steps = sum(e.steps for e in ended)
    first, final = (started[0].start_wall_ns, ended[-1].end_wall_ns) if started and ended \
        else (None, None)
    if first is not None and final is not None:
        span = (final - first) / 1e9
        run.steps_per_s = run.steps / span if span > 0 else None
    if not dive.complete and run.status == "complete":
        run.status, run.error = "error", f"dive log not finished: {dive.error}"
