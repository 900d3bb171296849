"""The real-vehicle episode protocol (``--no-reset``, no ground truth): hold neutral, start
with the target steadily in view away from the goal (and the pilot's button), end at
success, time-out or target lost. Pure rules first, then the agent in process around a fake
lockstep vehicle whose "pilot" re-positions it (``agent_fakes``)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from agent_fakes import bench

from garbi_hil.agent.errors import Stop
from garbi_hil.agent.real_episodes import ButtonWatch, LostTimer, RealEpisodeRules, StartGate
from garbi_hil.contract import log_topics as topics
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.link.pymavlink_adapter import mavlink2
from garbi_hil.review.reader import read_dive_log


# ----------------------------------------------------------------------------- the rules
def test_rules_count_control_steps():
    rules = RealEpisodeRules.from_seconds(5.0, 4, 2.0, None, 0.1)
    assert (rules.pause_steps, rules.start_steps, rules.lost_steps) == (50, 4, 20)


def test_start_gate_needs_the_pause_then_the_target_steadily_in_view_away_from_the_goal():
    rules = RealEpisodeRules(pause_steps=3, start_steps=2, lost_steps=5)
    gate = StartGate(rules, first=False)
    for _ in range(3):
        gate.step(True, True, False, 0)
    assert gate.held == 3 and gate.ready  # in view all along: ready when the pause is over
    gate = StartGate(rules, first=False)
    for fresh, visible, at_goal in [(True, True, True)] * 5 + [(True, True, False),
                                                               (False, False, False)]:
        gate.step(fresh, visible, at_goal, 0)
        assert not gate.ready  # at the goal; then one frame away; a step without a frame
    gate.step(True, False, False, 0)  # lost again: the run starts over
    gate.step(True, True, False, 0)
    assert not gate.ready and "in view" in gate.waiting_for()
    gate.step(True, True, False, 0)
    assert gate.ready and gate.waiting_for() == "nothing"
    first = StartGate(rules, first=True)  # no pause before the first episode
    first.step(True, True, False, 0)
    first.step(True, True, False, 0)
    assert first.ready


def test_start_gate_waits_for_a_new_press_of_the_go_button():
    rules = RealEpisodeRules(pause_steps=0, start_steps=1, lost_steps=5, go_button=2)
    gate = StartGate(rules, first=True, presses=4)  # presses before the hold do not count
    gate.step(True, True, False, 4)
    assert not gate.ready and "button 2" in gate.waiting_for()
    gate.step(True, True, False, 5)
    assert gate.ready


def test_button_watch_counts_presses_per_sender():
    watch = ButtonWatch(3)
    pilot, other = (255, 190), (250, 1)
    for src, buttons in [(pilot, 0), (pilot, 8), (pilot, 8), (pilot, 9), (other, 8),
                         (pilot, 0), (pilot, 8), (pilot, 4)]:
        watch.on_manual_control(src, buttons)
    assert watch.presses == 3  # pilot twice (held down counts once), the other once
    assert ButtonWatch(None).presses == 0


def test_lost_timer_ends_after_consecutive_unseen_steps():
    timer = LostTimer(3)
    assert [timer.step(v) for v in (False, False, True, False, False, False)] == [
        False, False, False, False, False, True]


# ----------------------------------------------------------------------------- the agent
class Pilot:
    """Watches the agent's link events and commands, and acts as a pilot would: after
    ``reposition_after`` neutral commands of a hold it puts the vehicle back at the start;
    with ``button`` it then presses that joystick button."""

    def __init__(self, b, reposition_after: int, button: int | None = None):
        self.b = b
        self.reposition_after = reposition_after
        self.button = button
        self.holding = False
        self.held = 0
        self.holds = 0
        self.repositioned_at: list[int] = []
        self.hold_commands: list[tuple[int, int]] = []
        self.encoder = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        records, vehicle = b.rooms.records, b.vehicle
        link, receive = records.link, vehicle.receive

        def on_link(name, **detail):
            if name == "episode_hold":
                self.holding, self.held = True, 0
                self.holds += 1
            elif name == "episode_ready":
                self.holding = False
            link(name, **detail)

        def on_command(msg):
            if self.holding and msg.get_type() == "MANUAL_CONTROL" \
                    and self.held < self.reposition_after:
                # the pilot holds the vehicle where the episode left it (a tank, a tether)
                vehicle.state = replace(vehicle.state, surge_mps=0.0, yaw_rate_rps=0.0,
                                        thrust_port_n=0.0, thrust_stbd_n=0.0)
            receive(msg)
            if self.holding and msg.get_type() == "MANUAL_CONTROL":
                self.held += 1
                self.hold_commands.append((msg.x, msg.r))
                if self.held == self.reposition_after and self.holds > 1:
                    vehicle.state = VehicleState()  # back at the start, target ahead
                    self.repositioned_at.append(len(vehicle.commands))
                if self.button is not None and self.held == self.reposition_after + 2:
                    press = self.encoder.manual_control_encode(1, 0, 0, 500, 0,
                                                               1 << self.button)
                    press.pack(self.encoder)
                    vehicle.outbox.append(press)

        records.link, vehicle.receive = on_link, on_command


def episode_records(log):
    return [(e["event"], e["reason"]) for e in log.data(topics.EPISODE)]


@pytest.mark.timeout(120)
def test_no_reset_dive_holds_neutral_until_the_pilot_has_repositioned(tmp_path):
    b = bench(tmp_path, "--no-reset", "--episodes", "2", "--greedy", "--episode-pause", "1",
              "--start-frames", "3")
    pilot = Pilot(b, reposition_after=25)
    b.rooms.session.bring_up(first=True)
    b.rooms.control.dive(lambda text: None)
    b.close()
    log = read_dive_log(b.log_path)
    assert episode_records(log) == [("start", ""), ("end", "success"), ("start", ""),
                                    ("end", "success")]
    assert b.zenoh.queries == []  # --no-reset: sim/reset is never asked
    assert pilot.holds == 2 and len(pilot.repositioned_at) == 1
    # From the first success to the pilot's re-positioning the target sat at the goal: the
    # pause (10 steps) was long over, yet the agent held neutral and did not start.
    ready = [json.loads(e["detail"])["held_steps"] for e in log.data(topics.LINK)
             if e["event"] == "episode_ready"]
    assert ready[0] == 3  # the first episode: no pause, three frames in view
    assert ready[1] >= 25 + 3, ready  # after the re-positioning, three frames in view
    assert len(pilot.hold_commands) == sum(ready)
    assert all(cmd == (0, 0) for cmd in pilot.hold_commands)
    starts = [e for e in log.data(topics.EPISODE) if e["event"] == "start"]
    ends = [e for e in log.data(topics.EPISODE) if e["event"] == "end"]
    assert ends[0]["step"] == starts[1]["step"]  # no policy step in between
    link = [e["event"] for e in log.data(topics.LINK)]
    assert link.count("episode_hold") == 2 and link.count("episode_ready") == 2


@pytest.mark.timeout(120)
def test_an_episode_ends_when_the_target_is_lost_and_none_starts_without_it(tmp_path):
    b = bench(tmp_path, "--no-reset", "--episodes", "3", "--lost-timeout", "1",
              "--episode-pause", "0", "--start-frames", "2")
    vehicle, control = b.vehicle, b.rooms.control
    receive = vehicle.receive
    steps = []

    def on_command(msg):
        receive(msg)
        if msg.get_type() == "MANUAL_CONTROL":
            sent.append(msg)
            if control.lost_timer is not None:
                steps.append(msg)
                if len(steps) == 5:
                    vehicle.target = (-3.0, 0.0)  # the target goes behind the vehicle
            if len(sent) == 300:
                b.rooms.pump.state.stop_reason = "SIGINT"  # the operator ends the dive

    sent = []
    vehicle.receive = on_command
    b.rooms.session.bring_up(first=True)
    with pytest.raises(Stop):
        control.dive(lambda text: None)
    b.close()
    log = read_dive_log(b.log_path)
    assert episode_records(log) == [("start", ""), ("end", "lost")]
    end = log.data(topics.EPISODE)[-1]
    assert end["steps"] in (5 + 10 - 1, 5 + 10)  # lost for 1 s = 10 steps after the move
    last = next(i for i, m in enumerate(sent) if m is steps[-1])
    held = sent[last + 1:]
    assert len(held) > 200 and all((m.x, m.r) == (0, 0) for m in held)  # held, not searched


@pytest.mark.timeout(120)
def test_with_a_go_button_the_episode_waits_for_the_pilots_press(tmp_path):
    b = bench(tmp_path, "--no-reset", "--episodes", "1", "--go-button", "3",
              "--start-frames", "2")
    pilot = Pilot(b, reposition_after=15, button=3)
    b.rooms.session.bring_up(first=True)
    b.rooms.control.dive(lambda text: None)
    b.close()
    log = read_dive_log(b.log_path)
    assert [e for e, _ in episode_records(log)] == ["start", "end"]
    ready = [json.loads(e["detail"]) for e in log.data(topics.LINK)
             if e["event"] == "episode_ready"]
    assert ready and ready[0]["held_steps"] >= 15 + 2  # not before the press
    assert pilot.holds == 1


@pytest.mark.parametrize("args, message", [
    (["--episode-pause", "-1"], "--episode-pause"),
    (["--episode-pause", "inf"], "--episode-pause"),
    (["--lost-timeout", "0"], "--lost-timeout"),
    (["--lost-timeout", "nan"], "--lost-timeout"),
    (["--start-frames", "0"], "--start-frames"),
    (["--go-button", "16"], "--go-button"),
])
def test_bad_protocol_options_are_one_line_errors(tmp_path, args, message):
    import contextlib
    import io

    from garbi_hil.agent.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["--no-reset", "--log", str(tmp_path / "d.mcap"), *args])
    assert code == 2 and message in err.getvalue()
    assert len(err.getvalue().strip().splitlines()) == 1


@pytest.mark.timeout(60)
def test_lockstep_found_mid_hold_leaves_no_marker_to_answer_the_wrong_command(tmp_path):
    """--clock auto against a lockstep vehicle whose markers come 0.15 s after each command
    (more than a control period): the hold's first commands go out before lockstep is
    found. Their markers must not be taken for later commands' (seen under load: a marker
    refused as out of series, and the agent a step behind)."""
    b = bench(tmp_path, "--no-reset", "--episodes", "1", "--clock", "auto",
              "--start-frames", "4", step_delay_s=0.15)
    b.rooms.session.bring_up(first=True)
    b.rooms.control.dive(lambda text: None)
    b.close()
    assert dict(b.tally.bad_input) == {} and b.tally.marker_timeouts == 0
    log = read_dive_log(b.log_path)
    assert [e for e, _ in episode_records(log)] == ["start", "end"]
