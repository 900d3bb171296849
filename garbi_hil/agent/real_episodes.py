"""Episodes where nobody can reset the world: a real vehicle, or ``--no-reset``.

In the emulator an episode starts with a ``sim/reset``: the robot at the origin, the target
somewhere in view. On a real vehicle the pilot puts the vehicle (or the target) back, and
the agent must not act meanwhile. The protocol (docs/real-vehicle.md):

1. **Hold.** Before each episode the agent holds the vehicle neutral, one neutral command
   per control period (the vehicle's pilot-input failsafe stays fed, the thrusters stay at
   zero), for at least ``--episode-pause`` s after the previous episode ended (none before
   the first): the pilot's time to re-position.
2. **Start** once, in addition, the target has been seen in ``--start-frames`` fresh frames
   in a row away from the goal (an episode that begins in the success window teaches
   nothing), and, with ``--go-button N``, the pilot has pressed joystick button N since the
   hold began (a MANUAL_CONTROL for the vehicle from the ground station with bit N newly set:
   mavlink-server forwards the pilot's joystick to every endpoint).
3. **End** at success, at the task's time-out (50 s), or when the target has been out of
   view for ``--lost-timeout`` s: searching blind for the rest of 50 s is neither useful
   nor safe in a tank.

The rules count control steps, not wall time, so they mean the same in lockstep and in real
time. :class:`StartGate` and :class:`LostTimer` are pure; ``garbi_hil.agent.control`` runs
them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RealEpisodeRules:
    pause_steps: int
    """Neutral control steps after an episode before the next may start."""
    start_steps: int
    """Fresh frames in a row with the target in view, away from the goal."""
    lost_steps: int
    """Control steps without the target that end an episode."""
    go_button: int | None = None
    """Joystick button (0-15) the pilot presses to start each episode; None: no press."""

    @classmethod
    def from_seconds(cls, pause_s: float, start_frames: int, lost_s: float,
                     go_button: int | None, control_period_s: float) -> RealEpisodeRules:
        def steps(seconds: float) -> int:
            return max(0, int(round(seconds / control_period_s)))
        return cls(steps(pause_s), max(1, start_frames), max(1, steps(lost_s)), go_button)


class StartGate:
    """Whether the next episode may start, fed once per neutral control step."""

    def __init__(self, rules: RealEpisodeRules, first: bool, presses: int = 0):
        self.rules = rules
        self.held = 0
        self.in_view = 0
        self._pause = 0 if first else rules.pause_steps
        self._presses_at_start = presses
        self._go = rules.go_button is None

    def step(self, fresh_frame: bool, visible: bool, at_goal: bool, presses: int) -> None:
        """One neutral step held. ``fresh_frame``: a frame arrived since the last step (the
        run of frames in view is neither extended nor broken without one); ``presses``: the
        go button's presses seen so far (:class:`ButtonWatch`)."""
        self.held += 1
        if fresh_frame:
            self.in_view = self.in_view + 1 if visible and not at_goal else 0
        if presses > self._presses_at_start:
            self._go = True

    @property
    def ready(self) -> bool:
        return (self.held >= self._pause and self.in_view >= self.rules.start_steps
                and self._go)

    def waiting_for(self) -> str:
        """What the gate still waits for, in words for the operator."""
        missing = []
        if self.held < self._pause:
            missing.append(f"{self._pause - self.held} more neutral steps")
        if self.in_view < self.rules.start_steps:
            missing.append(f"the target in view, away from the goal, for "
                           f"{self.rules.start_steps} frames")
        if not self._go:
            missing.append(f"the pilot's joystick button {self.rules.go_button}")
        return ", ".join(missing) or "nothing"


class LostTimer:
    """Ends an episode once the target has been out of view for ``lost_steps`` steps."""

    def __init__(self, lost_steps: int):
        self.lost_steps = lost_steps
        self.unseen = 0

    def step(self, visible: bool) -> bool:
        self.unseen = 0 if visible else self.unseen + 1
        return self.unseen >= self.lost_steps


class ButtonWatch:
    """Counts presses (0 -> 1 edges) of one joystick button in the pilot's MANUAL_CONTROL,
    per sender, so that two ground stations cannot fake an edge for each other."""

    def __init__(self, button: int | None):
        self.mask = (1 << button) if button is not None else 0
        self.presses = 0
        self._down: dict[tuple[int, int], bool] = {}

    def on_manual_control(self, src: tuple[int, int], buttons: int) -> None:
        if not self.mask:
            return
        down = bool(buttons & self.mask)
        if len(self._down) > 64 and src not in self._down:
            self._down.clear()  # bounded: a flood of forged senders forgets, never grows
        if down and not self._down.get(src, False):
            self.presses += 1
        self._down[src] = down
