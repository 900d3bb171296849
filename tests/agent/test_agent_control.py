"""The control loop in process: act, settle, learn and the lockstep marker protocol, on a
fake clock with fake MAVLink and Zenoh transports around a small lockstep vehicle
(``agent_fakes``). No processes, no sockets; every run is exactly reproducible."""

from __future__ import annotations

import json

import numpy as np
import pytest
from agent_fakes import bench

from garbi_hil.agent.link import Replies
from garbi_hil.agent.lockstep import Lockstep, Mark, is_newer
from garbi_hil.agent.session import RESET_TIMEOUT_S
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.errors import ContractError
from garbi_hil.contract.messages import MAX_JSON_BYTES, ResetReply
from garbi_hil.core import olpomdp
from garbi_hil.core import policy as mlp
from garbi_hil.core import task as task_rules
from garbi_hil.io.policy_file import Policy, load_policy, save_policy
from garbi_hil.review.reader import read_dive_log

LEARNER = {"alpha": 0.003, "beta": 0.9, "reset_trace_each_episode": True,
           "baseline_rate": 0.05, "entropy_weight": 0.2}


def dive(tmp_path, *args, **vehicle):
    b = bench(tmp_path, *args, **vehicle)
    b.rooms.session.bring_up(first=True)
    b.rooms.control.dive(lambda text: None)
    b.close()
    return b, read_dive_log(b.log_path)


SHORT_TASK = {"episode_duration_s": 3.0}
"""Episodes of 30 steps: the odd policy below rarely reaches the target."""


def odd_policy(path, task=None):
    """A policy unlike the defaults in everything the agent must take from the file:
    network shape, observation scaling, action table, learner settings, task."""
    shape = mlp.PolicyShape(4, 5, 4)
    theta = mlp.initial_theta(np.random.default_rng(4), shape, scale=1.5)
    policy = Policy(theta=theta, shape=shape, obs_scale=(2.0, 5.0, 0.5, 0.3),
                    actions=_actions())
    training = {"learner": dict(LEARNER),
                "params": {"task": {**SHORT_TASK, **(task or {})}}}
    return save_policy(path, policy, extra={"training": training})


def _actions():
    from garbi_hil.core.params import ActionTable
    return ActionTable(surge=(0.4, 0.4, -0.6, -0.6), yaw=(0.25, -0.2, 0.25, -0.2))


def steps_of(log):
    feats, probs = log.data(topics.FEATURES), log.data(topics.ACTION_PROBABILITIES)
    acts, rewards = log.data(topics.ACTION), log.data(topics.REWARD)
    return list(zip(feats, probs, acts, rewards, strict=True))


def test_act_uses_every_part_of_the_policy_file(tmp_path):
    path = odd_policy(tmp_path / "odd.npz")
    policy = load_policy(path)
    b, log = dive(tmp_path, "--policy", str(path), "--episodes", "2", "--seed", "3")
    assert b.rooms.control.setup.learner_config == olpomdp.OlpomdpConfig(**LEARNER)
    assert b.rooms.control.params.task.episode_duration_s == 3.0  # the trained task
    steps = steps_of(log)
    assert len(steps) > 5
    sent = [c for c in log.data(topics.COMMAND) if c["action"] >= 0]
    assert len(sent) == len(steps)
    for (f, p, a, _), cmd in zip(steps, sent, strict=True):
        obs = np.array([f["f_x"], f["f_y"], f["df_x_dt"], f["df_y_dt"]])
        # shape and observation scaling: the file's, not the defaults
        want, _ = mlp.forward(policy.theta, obs * np.asarray(policy.obs_scale), policy.shape)
        np.testing.assert_allclose(p["probabilities"], want, rtol=1e-12)
        assert a["action"] == mlp.sample_action(np.asarray(want), a["uniform"])
        # the file's action table reaches the vehicle
        surge, yaw = policy.actions.command(a["action"])
        assert (cmd["x"], cmd["r"]) == (round(1000 * surge), round(1000 * yaw))


def test_settle_rewards_the_observation_the_step_led_to(tmp_path):
    b, log = dive(tmp_path, "--episodes", "3", "--seed", "1")
    task = b.rooms.control.params.task
    by_episode: dict[int, list] = {}
    for step in steps_of(log):
        by_episode.setdefault(step[0]["episode"], []).append(step)
    ends = [e for e in log.data(topics.EPISODE) if e["event"] == "end"]
    assert [e["success"] for e in ends] == [True, True, True]
    for episode, steps in by_episode.items():
        for (_, _, _, r), (f_next, _, _, _) in zip(steps, steps[1:], strict=False):
            event = task_rules.classify(f_next["f_x"], f_next["f_y"], f_next["visible"], task)
            assert r["reward"] == task_rules.reward_for(event, task), (episode, r)
        assert steps[-1][3]["success"] and steps[-1][3]["reward"] == task.reward_success
        assert ends[episode]["return"] == sum(s[3]["reward"] for s in steps)
        assert ends[episode]["steps"] == len(steps)


def test_learn_is_olpomdp_with_the_recorded_settings(tmp_path):
    """Replaying Algorithm 1 on the logged steps gives the agent's final weights, with the
    policy's recorded learner settings, baseline included, and only with them."""
    path = odd_policy(tmp_path / "odd.npz")
    policy = load_policy(path)
    b, log = dive(tmp_path, "--policy", str(path), "--learn", "--episodes", "2",
                  "--seed", "5", "--weights-every", "1")
    learner = b.rooms.control.learner

    def replay(config):
        state = olpomdp.OlpomdpState.start(policy.theta)
        episode = None
        for f, _, a, r in steps_of(log):
            if f["episode"] != episode:
                episode = f["episode"]
                state = olpomdp.begin_episode(state, config)
            obs = np.array([f["f_x"], f["f_y"], f["df_x_dt"], f["df_y_dt"]]) * \
                np.asarray(policy.obs_scale)
            probs, hidden = mlp.forward(state.theta, obs, policy.shape)
            grad = mlp.grad_log_prob(state.theta, obs, a["action"], policy.shape, probs, hidden)
            grad_h = mlp.grad_entropy(state.theta, obs, policy.shape, probs, hidden)
            state = olpomdp.update(state, grad, r["reward"], config, grad_h)
        return state

    faithful = replay(olpomdp.OlpomdpConfig(**LEARNER))
    np.testing.assert_allclose(learner.theta, faithful.theta, rtol=1e-9, atol=1e-12)
    assert learner.baseline == pytest.approx(faithful.baseline) and learner.baseline != 0.0
    without_baseline = replay(olpomdp.OlpomdpConfig(**{**LEARNER, "baseline_rate": 0.0}))
    assert not np.allclose(learner.theta, without_baseline.theta)
    assert np.allclose(log.data(topics.WEIGHTS)[-1]["theta"], learner.theta)


def test_policy_trained_with_lost_fx_far_is_run_that_way(tmp_path):
    path = odd_policy(tmp_path / "far.npz", task={"lost_fx_far": True})
    b = bench(tmp_path, "--policy", str(path), "--episodes", "1")
    assert b.rooms.frames.tracker._task.lost_fx_far
    assert b.rooms.control.params.task.lost_fx_far
    b.close()


def test_reset_marker_does_not_answer_the_first_command(tmp_path):
    """The reset's own marker arrives after the reply, during the first command's wait: it
    must not be taken for that command's marker (each step would then act on the frame of
    the step before)."""
    b, log = dive(tmp_path, "--episodes", "3", "--seed", "2", reset_marker_delay_s=0.01,
                  step_delay_s=0.02)
    check_one_frame_per_step(b, log)


def test_marker_overtaking_its_frame_waits_for_it(tmp_path):
    b, log = dive(tmp_path, "--episodes", "3", "--seed", "2", frame_delay_s=0.03)
    check_one_frame_per_step(b, log)
    assert "marker_frame_missing" not in [e["event"] for e in log.data(topics.LINK)]


def check_one_frame_per_step(b, log):
    steps = steps_of(log)
    assert steps
    by_episode: dict[int, list[int]] = {}
    for f, *_ in steps:
        by_episode.setdefault(f["episode"], []).append(f["frame_seq"])
    for seqs in by_episode.values():
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), seqs
    assert b.tally.marker_timeouts == 0
    # one MANUAL_CONTROL per step: the vehicle advanced exactly as often as the agent acted
    assert len([c for c in log.data(topics.COMMAND) if c["action"] >= 0]) == len(steps)


def lockstep_on_fakes() -> tuple[Lockstep, list[str]]:
    """A Lockstep whose frames up to seq 10 are in, that expects no link event, and the
    list the reasons of its refused markers go to."""

    class Log:
        defer = False

        def release(self):
            self.defer = False

    class Frames:
        last_seq = 10
        episode_reset_count = None

    refused: list[str] = []

    class Records:
        def link(self, *a, **k):
            raise AssertionError("no event expected")

        def bad_input(self, error, source):
            refused.append(error.why)

    return Lockstep("lockstep", Records(), Log(), Frames()), refused


def test_markers_are_ordered_by_reset_count_then_step():
    assert is_newer(Mark(3, 0, -1, 0), Mark(2, 50, -1, 0))
    assert not is_newer(Mark(1, 99, -1, 0), Mark(2, 50, -1, 0))
    assert not is_newer(Mark(2, 50, -1, 0), Mark(2, 50, -1, 0))

    ls, refused = lockstep_on_fakes()
    def now(predicate, timeout):
        return predicate()

    # a reset starts a new series: its (reset_count, step) is newer than any before
    ls.last = Mark(2, 50, 9, 0)
    ls.note_reset(ResetReply(3, 0, {}), 0)
    assert ls.last.order == (3, 0)
    ls.markers = [Mark(2, 60, 9, 0), Mark(3, 0, 9, 0)]  # stale, and the reset's own marker
    ls.commanded()
    assert not ls.wait_marker(now) and not refused
    # the answer continues the series: one step per command sent
    ls.markers = [Mark(3, 2, 10, 0)]
    assert not ls.wait_marker(now) and len(refused) == 1
    ls.commanded()  # the command was sent again
    ls.markers = [Mark(3, 2, 10, 0)]
    assert ls.wait_marker(now) and ls.last == Mark(3, 2, 10, 0) and not ls.markers
    # a forged marker far ahead (or from a reset nobody asked for) answers nothing
    ls.commanded()
    ls.markers = [Mark(3, 10**9, 10, 0), Mark(7, 0, 10, 0), Mark(3, 3, 10, 0)]
    assert ls.wait_marker(now) and ls.last == Mark(3, 3, 10, 0) and len(refused) == 3


def test_a_resent_command_keeps_the_series_when_both_steps_answer():
    """A marker time-out, the command sent again, and both commands made a step: the second
    marker still answers (once it was refused, and every step after timed out)."""

    ls, refused = lockstep_on_fakes()
    def now(predicate, timeout):
        return predicate()

    ls.last = Mark(3, 5, 9, 0)
    ls.commanded()
    assert not ls.wait_marker(now)  # the marker is late
    ls.commanded()  # sent again; the late marker comes first
    ls.markers = [Mark(3, 6, 10, 0)]
    assert ls.wait_marker(now) and ls.last.step == 6
    ls.commanded()  # the next step: the resent command's marker and this one's
    ls.markers = [Mark(3, 7, 10, 0), Mark(3, 8, 10, 0)]
    assert ls.wait_marker(now) and ls.last.step == 8 and not refused
    ls.commanded()
    ls.markers = [Mark(3, 9, 10, 0)]
    assert ls.wait_marker(now) and ls.last.step == 9 and not refused


def test_a_late_marker_and_the_resent_commands_marker_keep_the_series():
    """Seen in loaded 500-episode dives: a marker came 0.6-0.8 s late, the command was sent
    again, and the late marker and the resent command's marker arrived close together.
    Taking the late one as the answer (and forgetting the resent command) left every later
    marker one step beyond reach, and the dive stuck in marker time-outs."""

    ls, refused = lockstep_on_fakes()
    arriving: list[list[Mark]] = []

    def wait(predicate, timeout):  # each wait delivers the next batch of markers
        while arriving and not predicate():
            ls.markers.extend(arriving.pop(0))
        return predicate()

    ls.last = Mark(5, 9317, 9, 0)
    ls.commanded()
    assert not ls.wait_marker(wait)  # 0.5 s and nothing: the agent sends it again
    ls.commanded()
    arriving[:] = [[Mark(5, 9318, 10, 0)], [Mark(5, 9319, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9319 and ls.commands == 0
    for step in (9320, 9321):  # the series goes on, one marker per command
        ls.commanded()
        arriving[:] = [[Mark(5, step, 10, 0)]]
        assert ls.wait_marker(wait) and ls.last.step == step
    # Later still (seen too): the resent command's marker misses the time-out as well and
    # comes with the next command's. The late one is taken, the resent one stays owed.
    ls.commanded()
    assert not ls.wait_marker(wait)
    ls.commanded()
    arriving[:] = [[Mark(5, 9322, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9322 and ls.commands == 1
    ls.commanded()
    arriving[:] = [[Mark(5, 9323, 10, 0), Mark(5, 9324, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9324 and ls.commands == 0
    # The first command was lost instead: the vehicle moved once. The short answer is taken
    # at the time-out; when the next wait ends short too, the owed command is forgotten.
    ls.commanded()
    assert not ls.wait_marker(wait)
    ls.commanded()
    arriving[:] = [[Mark(5, 9325, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9325 and ls.commands == 1
    ls.commanded()
    arriving[:] = [[Mark(5, 9326, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9326 and ls.commands == 0
    ls.commanded()
    arriving[:] = [[Mark(5, 9327, 10, 0)]]
    assert ls.wait_marker(wait) and ls.last.step == 9327 and not refused


def test_a_poke_before_the_reset_is_noted_keeps_the_series():
    """No frame after the reset, so a neutral poke moved the new series to step 1 and
    settle_start took that marker; the reply (step 0) noted afterwards must not send the
    count back, or every later marker is one step beyond reach (a dive stuck in marker
    time-outs, seen under a hostile Zenoh flood on a loaded machine)."""

    ls, refused = lockstep_on_fakes()
    ls.commanded()  # the poke
    ls.markers = [Mark(1, 1, 1, 0)]
    ls.settle_start()
    ls.note_reset(ResetReply(1, 0, {}), 0)
    assert ls.last.order == (1, 1)
    for step in (2, 3):
        ls.commanded()
        ls.markers = [Mark(1, step, step, 0)]
        assert ls.wait_marker(lambda predicate, timeout: predicate())
        assert ls.last.order == (1, step) and not refused
    ls.note_reset(ResetReply(2, 3, {}), 0)  # a new series still starts at its reply
    assert ls.last.order == (2, 3)


def test_a_forged_marker_at_a_new_vehicles_start_does_not_outlive_the_reset():
    """Seen in bench/soak_restarts.py: after a restart (nothing known) a forged marker
    (1, 1e12) came first and was taken; the reset reply (1, 0) did not replace it, as it
    would have for the poke above, and the dive stood in marker time-outs until the resync.
    Only the commands sent since the reset was asked can move the series past its reply."""
    ls, refused = lockstep_on_fakes()
    ls.frames.last_frame = None
    ls.markers = [Mark(1, 10**12, 1, 0)]
    ls.settle_start()
    assert ls.last.order == (1, 10**12)  # nothing known yet: it continues nothing
    ls.expect_reset()  # the reset is asked
    ls.note_reset(ResetReply(1, 0, {}), 0)
    assert ls.last.order == (1, 0)
    ls.commanded()
    ls.markers = [Mark(1, 1, 2, 0)]
    assert ls.wait_marker(lambda predicate, timeout: predicate()) and not refused


def test_a_reply_that_does_not_follow_the_vehicle_is_refused():
    """Bounds on a sim/reset reply from what the agent knew when it asked: the next reset
    count, and a step the commands sent can have reached (issue 16: a forged reply with
    reset_count 1e9 and step 1e12 was adopted, and every genuine marker refused)."""
    ls, _ = lockstep_on_fakes()
    ls.last = Mark(4, 120, 9, 0)
    ls.commanded()
    ls.commanded()
    expect = ls.expect_reset()
    expect.check(ResetReply(5, 120, {}))
    expect.check(ResetReply(5, 122, {}))
    for reply in (ResetReply(10**9, 10**12, {}), ResetReply(6, 121, {}),
                  ResetReply(4, 121, {}), ResetReply(5, 10**12, {}), ResetReply(5, 119, {})):
        with pytest.raises(ContractError):
            expect.check(reply)
    # no series yet: the count follows the newest frame, the step is not known
    fresh, _ = lockstep_on_fakes()
    fresh.frames.last_frame = type("F", (), {"reset_count": 2})()
    fresh.expect_reset().check(ResetReply(3, 10**6, {}))
    with pytest.raises(ContractError):
        fresh.expect_reset().check(ResetReply(10**9, 0, {}))
    fresh.frames.last_frame = None
    fresh.expect_reset().check(ResetReply(10**9, 0, {}))  # nothing known: resync's job
    # real time keeps no markers: after a reset answered (count 3) whose own frame never
    # came, the newest frame is still of count 2, and the next reset is 4, not 3
    fresh.frames.last_frame = type("F", (), {"reset_count": 2})()
    fresh.frames.episode_reset_count = 3
    fresh.expect_reset().check(ResetReply(4, 0, {}))
    with pytest.raises(ContractError):
        fresh.expect_reset().check(ResetReply(3, 0, {}))


def test_a_reply_to_another_query_is_refused():
    good = json.dumps({"reset_count": 1, "step": 0, "query_id": 77}).encode()
    assert ResetReply.parse(good, 77).reset_count == 1
    for raw in (good, json.dumps({"reset_count": 1, "step": 0}).encode(),
                json.dumps({"reset_count": 1, "step": 0, "query_id": "77"}).encode()):
        with pytest.raises(ContractError, match="query"):
            ResetReply.parse(raw, 78 if raw == good else 77)


def resync_lockstep() -> tuple[Lockstep, list[dict]]:
    """A Lockstep like ``lockstep_on_fakes``'s that records its link events."""
    ls, _ = lockstep_on_fakes()
    events: list[dict] = []

    class Records:
        def link(self, event, **fields):
            events.append({"event": event, **fields})

        def bad_input(self, error, source):
            pass

    ls.records = Records()
    ls.frames.episode_reset_count = None
    return ls, events


def test_a_lie_taken_for_a_reset_heals_once_the_vehicle_steps_on():
    """Should a forged reply get through (a new vehicle's first reset, nothing known), the
    vehicle's own markers, one per command sent again, take the series back."""
    ls, events = resync_lockstep()
    ls.frames.episode_reset_count = 10**9
    ls.note_reset(ResetReply(10**9, 10**12, {}), 0)
    arriving = [[Mark(1, 41, 10, 0)], [Mark(1, 42, 10, 0)], [Mark(1, 43, 10, 0)]]

    def wait(predicate, timeout):
        if arriving and not predicate():
            ls.markers.extend(arriving.pop(0))
        return predicate()

    ls.commanded()
    assert not ls.wait_marker(wait) and not events  # one refused marker proves nothing
    ls.commanded()  # sent again: the vehicle steps again
    assert not ls.wait_marker(wait)
    assert events == [{"event": "lockstep_resync", "previous": [10**9, 10**12],
                       "marker": [1, 42]}]
    assert ls.last.order == (1, 42) and ls.commands == 0
    assert ls.frames.episode_reset_count == 1  # the vehicle's frames are current again
    ls.commanded()  # sent again: its marker answers
    assert ls.wait_marker(wait) and ls.last.order == (1, 43)


def test_a_repeated_forged_marker_never_takes_the_series():
    ls, events = resync_lockstep()
    ls.last = Mark(3, 5, 9, 0)
    forged = [Mark(3, 10**9, 10, 0), Mark(9, 0, 10, 0)]
    for _ in range(5):  # the vehicle is silent, the forger repeats itself
        ls.commanded()
        ls.markers = list(forged)
        assert not ls.wait_marker(lambda predicate, timeout: predicate())
    assert not events and ls.last.order == (3, 5)
    ls.commanded()
    ls.markers = [*forged, Mark(3, 6, 10, 0)]  # the vehicle is back: its marker answers
    assert ls.wait_marker(lambda predicate, timeout: predicate()) and ls.last.order == (3, 6)


def test_a_reset_query_left_open_does_not_stall_the_loop(tmp_path):
    """A queryable that holds the sim/reset query: while the agent waits for a reply it
    goes on reading the vehicle and sending its GCS heartbeat every second, and after the
    time-out it goes on without a reset."""
    b = bench(tmp_path, "--episodes", "2")
    b.rooms.session.bring_up(first=True)
    b.zenoh.hold_queries = True
    start, sent = b.clock.t, len(b.mav.sent)
    assert b.rooms.session.query_reset({"seed": 1}) is None
    waited = b.clock.t - start
    assert RESET_TIMEOUT_S <= waited <= RESET_TIMEOUT_S + 1.1
    beats = [m for m in b.mav.sent[sent:] if m.get_type() == "HEARTBEAT"]
    assert len(beats) >= int(waited) - 1
    assert not b.rooms.pump.state.lost  # the vehicle's own heartbeats were read meanwhile
    b.zenoh.hold_queries = False
    b.rooms.control.dive(lambda text: None)  # the episodes still get their resets
    b.close()
    assert len(read_dive_log(b.log_path).data(topics.SIM_RESET)) >= 1


def test_episode_records_carry_the_real_reset(tmp_path):
    b, log = dive(tmp_path, "--episodes", "2", "--seed", "7")
    records = log.data(topics.EPISODE)
    assert [(e["event"], e["reset_seed"], e["reset"]) for e in records] == [
        ("start", 7, True), ("end", 7, True), ("start", 8, True), ("end", 8, True)]
    # each query carries its own query_id, for the vehicle to echo
    assert [{k: v for k, v in q.items() if k != "query_id"} for q in b.zenoh.queries] == [
        {"seed": 7}, {"seed": 8}]
    ids = [q["query_id"] for q in b.zenoh.queries]
    assert len(set(ids)) == 2 and all(isinstance(i, int) for i in ids)
    # events go on the link and learner topics, never into /agent/episode
    assert all(set(e) >= {"return", "steps"} for e in records)
    assert json.loads(log.data(topics.LINK)[-1]["detail"]) is not None


def test_a_stale_camera_holds_the_vehicle_neutral_in_real_time(tmp_path):
    """Real time, frames stop while MAVLink is up: after STALE_FRAME_S the agent commands
    neutral instead of acting on the last picture, learns nothing from those steps, says so
    once, and acts again when frames come back."""
    from garbi_hil.agent.control import NO_ACTION, STALE_FRAME_S
    from garbi_hil.agent.session import NEUTRAL

    b = bench(tmp_path, "--clock", "realtime", "--learn")
    control, vehicle = b.rooms.control, b.vehicle
    b.rooms.session.bring_up(first=True)
    control.start_episode()
    theta = control.learner.theta.copy()
    fresh = control.act()
    assert fresh.action != NO_ACTION and vehicle.commands[-1] != (0, 0)
    b.clock.advance(STALE_FRAME_S + 0.01)  # nothing pumped: no frame arrives
    stale = control.act()
    assert stale.action == NO_ACTION and vehicle.commands[-1] == tuple(
        int(1000 * v) for v in NEUTRAL)
    control.settle(stale)
    assert np.array_equal(control.learner.theta, theta)  # no update from a blind step
    control.act()
    assert b.tally.stale_steps == 2
    b.rooms.pump.pump(0.0)  # the frame of the first command arrives
    b.clock.advance(0.01)
    assert control.act().action != NO_ACTION
    b.close()
    events = [e["event"] for e in read_dive_log(b.log_path).data(topics.LINK)]
    assert events.count("camera_stale") == 1 and events.count("camera_fresh") == 1


def test_a_flood_of_replies_cannot_push_out_the_first():
    """Replies beyond the bound are dropped and counted, and the earliest are kept."""
    replies = Replies(None, capacity=3)
    for i in range(10):
        replies.add(b"%d" % i)
    assert replies.take_all() == [b"0", b"1", b"2"] and replies.overflowed == 7
    replies.add(b"late")
    assert replies.take_all() == [b"late"] and not replies.done
    replies.on_done()
    assert replies.done


def test_a_huge_reply_is_kept_only_long_enough_to_be_refused():
    replies = Replies(None)
    replies.add(b'{"reset_count": 1, "step": 0, "pad": "' + b"x" * 10_000_000 + b'"}')
    (kept,) = replies.take_all()
    assert len(kept) == MAX_JSON_BYTES + 1
    with pytest.raises(ContractError, match="bytes"):
        ResetReply.parse(kept)
