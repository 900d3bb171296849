"""Lockstep: the ``sim/step`` marker protocol (docs/interfaces.md, "Lockstep").

One command advances the vehicle one control period; the vehicle then publishes that
period's frames and finally a marker ``{step, sim_time_s, reset_count, frame_seq}``. Three
facts make the protocol:

* Markers are ordered by (reset_count, step): a reset starts a new series, so the first
  marker after a reset is newer than any before it, whatever its step.
* The ``sim/reset`` reply and the reset's own marker travel separately; the reply's
  (reset_count, step) stands in for that marker, so it is never taken as the answer to the
  episode's first command.
* A marker can overtake its own frames (subscriber callbacks run in either order): after a
  marker the loop waits, briefly, until it has handled frame ``frame_seq``.

Any peer can publish on ``sim/step``. A marker is only taken as the answer to a command if
it continues the series: the same reset count, and at most one step further per command
sent since the last marker. A forged marker with a huge step or reset count would otherwise
be "newer" than every genuine one to come, and stall the dive in marker time-outs.

Any peer can answer ``sim/reset`` too, and the reply's counters become the series. So a
reply is taken only if it echoes the query's ``query_id`` and its counters follow the
vehicle's (:class:`ResetExpectation`: the next reset count, a step the commands sent can
have reached). Should a lie get through anyway (no series known yet: the first reset after
bring-up), the series heals itself: when the markers that come in two stuck waits running
continue each other (one step per command sent again) and none continues the series, the
agent takes theirs (a ``lockstep_resync`` event). A peer that floods markers can hold a dive
up while it floods; it cannot stall it once it is gone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from garbi_hil.agent.frames import Frames
from garbi_hil.agent.link import as_bytes
from garbi_hil.agent.records import DeferringLog, Records
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import ResetReply, StepMarker

MARKER_TIMEOUT_S = 0.5
"""Resend the command if no sim/step marker follows it within this long: below the vehicle's
1 s pilot-input failsafe, so that a lost command is replaced before the failsafe trips."""
FRAME_WAIT_S = 0.25
"""How long a marker waits for the frame it names before the step goes on."""


@dataclass(frozen=True)
class Mark:
    """A marker as the agent keeps it: its order, the last frame it names, when it came."""

    reset_count: int
    step: int
    frame_seq: int
    arrival_ns: int

    @property
    def order(self) -> tuple[int, int]:
        return self.reset_count, self.step


def is_newer(mark: Mark, last: Mark | None) -> bool:
    return last is None or mark.order > last.order


@dataclass(frozen=True)
class ResetExpectation:
    """What a genuine ``sim/reset`` reply can say, from what the agent knew when it asked.

    A reset moves ``reset_count`` on by exactly one and leaves ``step`` where the commands
    sent got the vehicle. A reply beyond that is refused (:class:`ContractError`, counted
    as bad input): adopted, a far-ahead count made every genuine marker look old and every
    genuine frame look like an older episode's, for good. Unknown bounds (None) check
    nothing: a new vehicle's first reset."""

    reset_count: int | None
    """The one reset count the reply may carry."""
    min_step: int | None = None
    max_step: int | None = None

    def check(self, reply: ResetReply) -> None:
        what = ResetReply.WHAT
        if self.reset_count is not None and reply.reset_count != self.reset_count:
            raise ContractError(what, f"reset_count = {reply.reset_count}, the vehicle's next "
                                f"is {self.reset_count}")
        if self.min_step is not None and self.max_step is not None \
                and not self.min_step <= reply.step <= self.max_step:
            raise ContractError(what, f"step = {reply.step} outside the "
                                f"[{self.min_step}, {self.max_step}] the commands sent reach")


class Lockstep:
    """Markers received, and the last one a command was answered by."""

    def __init__(self, clock_mode: str, records: Records, log: DeferringLog, frames: Frames):
        self.auto = clock_mode == "auto"
        self.active = clock_mode == "lockstep"
        self.records = records
        self.log = log
        self.frames = frames
        self.markers: list[Mark] = []
        self.last: Mark | None = None
        self.commands = 0
        """Commands sent since ``last``: each advances the vehicle one step."""
        self.owed = False
        """The last marker was taken at a time-out with commands still unanswered: they are
        late (counted on) or lost (forgotten if the next wait also ends short)."""
        self.asked_since = 0
        """Commands sent since the last reset was asked for (``expect_reset``): how far
        the new series can have got before its reply is noted."""
        self.stuck: set[tuple[int, int]] = set()
        """Orders of the markers that came in the last wait that timed out with none
        continuing the series (empty once one does): the first half of a resync."""

    def forget(self) -> None:
        """A new vehicle: its markers start over (and ``auto`` finds out again)."""
        self.markers.clear()
        self.last = None
        self.commands = 0
        self.asked_since = 0
        self.stuck = set()
        if self.auto:
            self.active = False

    def on_sample(self, arrival_ns: int, sample: Any) -> None:
        data = as_bytes(sample.payload)
        try:
            marker = StepMarker.parse(data)
        except ContractError as exc:
            self.records.bad_input(exc, topics.SIM_STEP)
            return
        self.records.vehicle_json(topics.SIM_STEP, data, marker.to_json(), arrival_ns)
        if not self.active and self.auto:
            self.active = True
            self.records.link("lockstep_detected")
        self.markers.append(Mark(marker.reset_count, marker.step, marker.frame_seq,
                                 arrival_ns))

    def settle_start(self) -> None:
        """The episode starts here: what has arrived so far answers no command."""
        series = [m for m in self.markers if self.answers(m)]
        if series:
            self.last = max(series, key=lambda m: m.order)
        self._refuse_out_of_series()
        self.markers.clear()
        self.commands = 0

    def expect_reset(self) -> ResetExpectation:
        """Bounds on the reply to a reset asked now (before asking: the reset's own frame and
        marker may come in while the reply is awaited)."""
        self.asked_since = 0
        last = self.last
        if last is not None:
            count = last.reset_count
        else:
            frame = self.frames.last_frame
            count = frame.reset_count if frame is not None else None
        if not self.active or last is None:
            return ResetExpectation(None if count is None else count + 1)
        return ResetExpectation(count + 1, last.step, last.step + self.commands)

    def note_reset(self, reply: ResetReply, now_ns: int) -> None:
        """The reset starts a new series, and its own marker may still be on its way: the
        reply stands in for it (no command has been sent since the reset)."""
        reset = Mark(reply.reset_count, reply.step, -1, now_ns)
        # A neutral poke sent while no frame had come (wait_first_frame) may already have
        # moved the new series on, and settle_start taken its marker: going back to the
        # reply's step would leave the vehicle one step ahead of every later count, each
        # marker refused and every step timed out (seen under a hostile Zenoh flood). But
        # only as far as the commands sent since the reset was asked can have moved it: a
        # forged marker taken at a new vehicle's start must not outlive the reply.
        last = self.last
        if not (last is not None and last.reset_count == reset.reset_count
                and reset.step < last.step <= reset.step + self.asked_since):
            self.last = reset
        self.markers = [m for m in self.markers if is_newer(m, self.last)]
        self.commands = 0

    def commanded(self) -> None:
        self.commands += 1
        self.asked_since += 1

    def answers(self, mark: Mark) -> bool:
        """``mark`` is newer than the last marker and continues its series: one step further
        per command sent at most, or the marker of a reset (the next ``reset_count``; a
        reset does not move the step counter, so its step is where the series had got)."""
        last = self.last
        if last is None:
            return True
        reach = last.step + max(1, self.commands)
        if mark.reset_count == last.reset_count:
            return last.step < mark.step <= reach
        return mark.reset_count == last.reset_count + 1 and last.step <= mark.step <= reach

    def has_newer(self) -> bool:
        return any(self.answers(m) for m in self.markers)

    def has_all(self) -> bool:
        """A marker answers every command sent since the last one (after a resend, the
        resent command's own marker, not only the late one of the first)."""
        last = self.last
        return any(self.answers(m) and (last is None or m.reset_count != last.reset_count
                                        or m.step == last.step + max(1, self.commands))
                   for m in self.markers)

    def _refuse_out_of_series(self) -> None:
        last = self.last
        for m in self.markers:
            if is_newer(m, last) and not self.answers(m):
                self.records.bad_input(ContractError(
                    StepMarker.WHAT, f"(reset_count, step) = {m.order} does not follow "
                    f"{last.order if last else None} after {self.commands} commands"),
                    topics.SIM_STEP)

    def wait_marker(self, wait_until: Callable[[Callable[[], bool], float], bool]) -> bool:
        """Wait for the marker of the step just commanded; False after MARKER_TIMEOUT_S.

        Log writes are held back meanwhile (the next command is due the moment the marker
        is in); ``act`` releases them once that command is out."""
        self.log.defer = True
        # Wait for the marker of the last command sent, not the first one that answers: on
        # a loaded machine a marker can be late by more than the time-out, and then it and
        # the marker of the command sent again meanwhile both come. Taking the late one and
        # forgetting the resent command put every later marker one step beyond reach: a
        # dive stuck in marker time-outs. So a marker taken at the time-out with commands
        # still unanswered leaves them counted once (late, they still come); if the next
        # wait ends short too they were lost, and are forgotten.
        complete = wait_until(self.has_all, MARKER_TIMEOUT_S)
        if not complete and not self.has_newer():
            self.log.release()
            self._refuse_out_of_series()
            self._resync_if_stuck()
            self.markers.clear()
            return False
        marker = max((m for m in self.markers if self.answers(m)), key=lambda m: m.order)
        self._refuse_out_of_series()
        self.markers.clear()
        self.stuck = set()
        last, self.last = self.last, marker
        left = (self.commands - (marker.step - last.step)
                if last is not None and marker.reset_count == last.reset_count else 0)
        if complete or self.owed or left <= 0:
            self.commands, self.owed = 0, False
        else:
            self.commands, self.owed = left, True
        frames = self.frames
        wanted = marker.frame_seq

        def have_frame() -> bool:
            return frames.last_seq is not None and frames.last_seq >= wanted

        if not have_frame() and not wait_until(have_frame, FRAME_WAIT_S):
            self.records.link("marker_frame_missing", frame_seq=wanted)  # dropped on the way
        return True

    def _resync_if_stuck(self) -> None:
        """A wait timed out with no marker continuing the series. If markers came that
        continue those of the previous such wait (the vehicle stepping once per command sent
        again), the series the agent holds is not the vehicle's (a lie taken for a reset,
        or a forged marker at a new vehicle's start): take theirs. A forged marker that
        repeats itself, however often, never continues itself."""
        last = self.last
        came = [m for m in self.markers if last is None or m.order != last.order]
        if not came:
            return  # nothing came (a lost command): nothing to learn
        going_on = [m for m in came if (m.reset_count, m.step - 1) in self.stuck]
        self.stuck = {m.order for m in came}
        if not going_on:
            return
        marker = max(going_on, key=lambda m: m.order)
        self.records.link("lockstep_resync", previous=list(last.order) if last else None,
                          marker=list(marker.order))
        self.last = marker
        self.commands, self.owed = 0, False
        self.stuck = set()
        frames = self.frames
        if frames.episode_reset_count is not None and \
                frames.episode_reset_count > marker.reset_count:
            frames.episode_reset_count = marker.reset_count  # the vehicle's frames count again
