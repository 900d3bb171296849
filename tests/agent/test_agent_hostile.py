"""Hostile peers on a real link: forged MAVLink, bad Zenoh samples on the agent's keys, a
second sim/reset queryable. Each must be refused and counted, and never end the dive."""

from __future__ import annotations

import json
import signal
import time

import pytest
from agent_harness import Link, Processes, wait_for
from agent_peers import (
    BAD_FRAMES,
    BAD_JSON,
    BAD_MARKERS,
    FORGED_FRAME,
    forged_signed_heartbeat,
    peer_session,
    send_udp,
)

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.io.policy_file import shipped_policy_path
from garbi_hil.review.reader import read_dive_log

KEYS = VehicleKeys()


def start(procs, link, tmp_path, *agent_args, emulator_args=(), peer=None):
    """Emulator and agent; with ``peer`` (a Zenoh session), the agent starts only once that
    peer has met the emulator, and returns once it has met the agent too."""
    out = tmp_path / "agent.log"
    procs.emulator(link, "--lockstep", "--seed", "3", *emulator_args, log=tmp_path / "emu.log")
    if peer is not None:
        assert wait_for(lambda: len(list(peer.info.peers_zid())) >= 1, 20)
    agent = procs.agent(link, "--policy", str(shipped_policy_path()), "--seed", "3",
                        "--log", str(tmp_path / "d.mcap"), *agent_args, log=out)
    assert wait_for(lambda: "logging to" in out.read_text() or agent.poll() is not None, 30), \
        out.read_text()
    if peer is not None:
        assert wait_for(lambda: len(list(peer.info.peers_zid())) >= 2, 10)
    return agent, out


def summary(log) -> dict:
    return {k: json.loads(v) for k, v in log.metadata[topics.SUMMARY_METADATA].items()
            if k != "stop_reason"}


def ended_safely(log) -> None:
    assert log.complete and log.undecodable == 0
    last = log.data(topics.mavlink_out("MANUAL_CONTROL"))[-1]
    assert (last["x"], last["r"], last["z"]) == (0, 0, 500)
    assert log.data(topics.mavlink_out("COMMAND_LONG"))[-1]["param1"] == 0.0


@pytest.mark.timeout(120)
def test_bad_zenoh_samples_are_counted_and_dropped(tmp_path):
    link = Link()
    with Processes() as procs, peer_session(f"tcp/127.0.0.1:{link.tcp}") as z:
        agent, out = start(procs, link, tmp_path, "--episodes", "30", peer=z)
        rounds = 0
        while agent.poll() is None and rounds < 20:
            for payload, att in [*BAD_FRAMES, FORGED_FRAME]:
                z.put(KEYS.image, payload, attachment=att)
            for payload in BAD_JSON:
                for key in (KEYS.state, KEYS.thrusters, KEYS.info):
                    z.put(key, payload)
            for payload in BAD_MARKERS:
                z.put(KEYS.step, payload)
            rounds += 1
            time.sleep(0.05)
        assert agent.wait(60) == 0, out.read_text()
    log = read_dive_log(tmp_path / "d.mcap")
    ended_safely(log)
    assert len([e for e in episodes(log) if e.ended]) == 30
    s = summary(log)
    bad = s["bad_input"]
    for what in ("frame attachment", "camera frame", "sim/state", "thrusters", "camera/info",
                 "sim/step marker"):
        assert bad.get(what, 0) > 0, (what, bad)
    # the forged seq 1e9 adds no drops (the flood may push a few genuine frames out of the
    # newest-wins ring: those are real drops)
    assert s["frames_dropped"] < 50
    assert s["log_bad_times"] == 0
    events = [e for e in log.data(topics.LINK) if e["event"] == "bad_input"]
    assert {json.loads(e["detail"])["what"] for e in events} >= set(bad)
    # no forged frame was acted on: every feature comes from a frame the tracker took, and
    # none from the forged one. (Before the first episode's reset count is known, the flood
    # can put a forged frame into the tracker, as seen in CI; the tracker starts again at
    # the episode's first frame, whose reset count differs, so it never reaches a feature.)
    tracked = {d["seq"] for d in log.data(topics.DETECTION) if d["used"]}
    acted_on = {f["frame_seq"] for f in log.data(topics.FEATURES)}
    assert acted_on and 10**9 not in acted_on
    assert acted_on <= tracked


@pytest.mark.timeout(120)
def test_second_reset_queryable_is_ignored(tmp_path):
    """Wrong-shaped replies are dropped, the vehicle's is taken, and a queryable that never
    finishes its reply (then leaves) costs no reset the full time-out."""
    held = []

    def hostile(query):
        for body in (b"[1]", b"7", b'"reset"', b'{"reset_count": "1", "step": 0}',
                     b'{"reset_count": 1, "step": null}', b"{"):
            query.reply(query.key_expr, body)
        held.append(query)  # never finalised while it is held: the query stays open

    link = Link()
    with Processes() as procs, peer_session(f"tcp/127.0.0.1:{link.tcp}") as z:
        queryable = z.declare_queryable(KEYS.reset, hostile)
        started = time.monotonic()
        agent, out = start(procs, link, tmp_path, "--episodes", "8", "--progress", peer=z)
        assert wait_for(lambda: "episode 3 " in out.read_text() or agent.poll() is not None, 30)
        queryable.undeclare()
        held.clear()
        assert agent.wait(60) == 0, out.read_text()
        took = time.monotonic() - started
    log = read_dive_log(tmp_path / "d.mcap")
    ended_safely(log)
    eps = [e for e in episodes(log) if e.ended]
    assert len(eps) == 8 and all(e.reset for e in eps)
    assert [e.reset_seed for e in eps] == list(range(3, 11))
    # Bad replies that arrive before the vehicle's are counted; those after it are never
    # read (the agent stops at the first valid one), so how many depends on timing.
    assert summary(log)["bad_input"]["sim/reset reply"] >= 1
    assert took < 8 * 3.0 / 2, f"resets waited for the hostile queryable ({took:.1f} s)"


@pytest.mark.timeout(90)
def test_forged_signed_packet_does_not_lock_out_the_vehicle(tmp_path):
    """A packet claiming system 1 / component 1 / link 0 with time stamp 2^48-1 and a junk
    signature: pymavlink's own check would record the time stamp first and then refuse
    every genuine packet as replayed."""
    key = tmp_path / "key.txt"
    key.write_text("garbi hil test passphrase\n")
    link = Link()
    with Processes() as procs:
        agent, out = start(procs, link, tmp_path, "--episodes", "10", "--signing-key",
                           str(key), "--link-timeout", "1",
                           emulator_args=("--signing-key", str(key)))
        for _ in range(3):
            send_udp(link.udp, forged_signed_heartbeat())
            time.sleep(0.2)
        assert agent.wait(60) == 0, out.read_text()
    log = read_dive_log(tmp_path / "d.mcap")
    ended_safely(log)
    assert "vehicle_lost" not in [e["event"] for e in log.data(topics.LINK)]
    s = summary(log)
    assert s["reconnects"] == 0 and s["signing"]["badsig"] >= 3


FORGED_RESET = json.dumps({"reset_count": 10**9, "step": 10**12}).encode()
"""Well formed, far ahead: a reply that, once adopted, made every genuine marker look old."""


@pytest.mark.timeout(120)
def test_forged_reset_reply_cannot_stall_a_lockstep_dive(tmp_path):
    """A third peer answers sim/reset with a well-formed, far-ahead reply for a few seconds,
    then leaves. Its replies are refused and counted, and the dive goes on stepping (it used
    to stay in marker time-outs for good)."""
    answered = []

    def forger(query):
        query.reply(query.key_expr, FORGED_RESET)
        answered.append(time.monotonic())

    link = Link()
    with Processes() as procs, peer_session(f"tcp/127.0.0.1:{link.tcp}") as z:
        queryable = z.declare_queryable(KEYS.reset, forger)
        agent, out = start(procs, link, tmp_path, "--duration", "40", "--progress", peer=z)
        time.sleep(6.0)
        queryable.undeclare()
        left_ns = time.time_ns()
        # Episodes of the shipped policy last a few hundred steps: give the dive time to
        # reach the next reset and to step on
        time.sleep(8.0)
        agent.send_signal(signal.SIGINT)
        assert agent.wait(60) == 0, out.read_text()
    log = read_dive_log(tmp_path / "d.mcap")
    ended_safely(log)
    after = [m for m in log.on(topics.ACTION) if m.log_time_ns > left_ns]
    assert len(after) >= 20, f"{len(after)} steps in 8 s after the forger left"
    s = summary(log)
    assert answered and s["bad_input"].get("sim/reset reply", 0) >= 1, s["bad_input"]
    # no forged count reached the episode records or the frames' episode filter
    assert all(e["reset_count"] < 10**9 for e in log.data(topics.SIM_STEP))
