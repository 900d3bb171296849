"""A fleet: three vehicles, each an emulator with its own vehicle id and MAVLink system id,
each flown by its own agent, all through one Zenoh router, in lockstep at the same time.

No cross-talk: every vehicle's dive equals the same vehicle flown alone (same seeds), frame
for frame and command for command, and every log holds only its own vehicle's messages.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import Children, free_port, wait_for_exit

FLEET = ((1, "auv-1", 21), (2, "auv-2", 22), (3, "auv-3", 23))
"""(MAVLink system id, vehicle id, seed) of each vehicle."""
EPISODES = 4


def start_router(children: Children, tmp_path, port: int) -> None:
    listening = threading.Event()

    def on_line(line: str) -> None:
        if "listening on" in line:
            listening.set()

    children.named("router", ["-m", "garbi_hil.rig.router", "-l", f"tcp/127.0.0.1:{port}"],
                   tmp_path / "router.log", on_line)
    assert listening.wait(20), children.children[-1].tail()


def fly(children: Children, tmp_path, router: int, vehicles) -> dict[str, object]:
    """Start every vehicle and its agent at once; wait for the agents; return the logs."""
    agents, emulators = {}, []
    for sysid, vid, seed in vehicles:
        mav = free_port(socket.SOCK_DGRAM)
        emulators.append(children.named(f"emulator-{vid}", [
            "-m", "firmware_emulator", "--lockstep", "--seed", str(seed), "--sysid", str(sysid),
            "--vehicle-id", vid, "--mavlink", f"udpout:127.0.0.1:{mav}", "-m", "client",
            "-e", f"tcp/127.0.0.1:{router}"], tmp_path / f"emulator-{vid}.log"))
        log = tmp_path / f"{vid}.mcap"
        agent = children.named(f"agent-{vid}", [
            "-m", "garbi_hil.agent.cli", "--link", f"udp:127.0.0.1:{mav}",
            "--target-system", str(sysid), "--vehicle-id", vid,
            "--zenoh-connect", f"tcp/127.0.0.1:{router}", "--episodes", str(EPISODES),
            "--seed", str(seed), "--log", str(log)], tmp_path / f"agent-{vid}.log")
        agents[vid] = (agent, log)
    logs = {}
    for vid, (agent, log) in agents.items():
        code = wait_for_exit(agent, time.monotonic() + 90)
        assert code == 0, f"{vid}: {agent.tail()}"
        logs[vid] = read_dive_log(log)
    for emulator in emulators:  # gone before the next flight uses the same vehicle ids
        assert emulator.stop() == 0, emulator.tail()
    return logs


def fingerprint(log) -> dict[str, object]:
    eps = episodes(log)
    end = eps[-1].end_ns
    # The start-up frames (reset count 0) depend on when the agent subscribed, and the one
    # after the shutdown command on how soon the agent closes its log: neither is a step.
    return {"episodes": [(e.episode_return, e.steps, e.success) for e in eps],
            "frames": [(m.data["seq"], m.data["sim_time_s"], m.data["reset_count"])
                       for m in log.on(topics.DETECTION)
                       if m.data["reset_count"] > 0 and m.log_time_ns <= end],
            "actions": [a["action"] for a in log.data(topics.ACTION)],
            "targets": [r["target"] for r in log.data(topics.SIM_RESET)]}


@pytest.mark.timeout(240)
def test_three_vehicles_through_one_router_without_cross_talk(tmp_path):
    router = free_port()
    with Children() as children:
        start_router(children, tmp_path, router)
        together = fly(children, tmp_path / "fleet", router, FLEET)
        alone = {}
        for vehicle in FLEET:  # the same vehicles one by one, through the same router
            alone.update(fly(children, tmp_path / f"alone-{vehicle[1]}", router, [vehicle]))
    for sysid, vid, _seed in FLEET:
        log = together[vid]
        mine, solo = fingerprint(log), fingerprint(alone[vid])
        # the last step's frame may be logged just before or just after the episode's end
        # record (its own subscriber callback): compare the frames both logs hold
        a, b = mine.pop("frames"), solo.pop("frames")
        assert abs(len(a) - len(b)) <= 1 and a[:len(b)] == b[:len(a)], vid
        assert mine == solo, vid
        assert len(episodes(log)) == EPISODES
        # every MAVLink message it heard came from its own vehicle (or was our own echo)
        sources = {m["_header"]["srcSystem"] for topic in log.topics if
                   topic.startswith(topics.MAVLINK_IN_PREFIX) for m in log.data(topic)}
        assert sources == {sysid}, (vid, sources)
    # and the vehicles really differ, so equality above means something
    assert len({str(fingerprint(together[vid])["targets"]) for _, vid, _ in FLEET}) == 3
    # the fleet review: one table for the folder of the fleet's logs
    from garbi_hil.review import cli
    from garbi_hil.review.summary import summarize_folder
    review = summarize_folder(tmp_path / "fleet")
    assert sorted(d["dive"]["vehicle_id"] for d in review["dives"]) == [v for _, v, _ in FLEET]
    t = review["totals"]
    assert (t["logs"], t["read"], t["episodes"]) == (3, 3, 3 * EPISODES)
    assert t["successes"] == sum(e.success for log in together.values() for e in episodes(log))
    assert cli.main(["summary", str(tmp_path / "fleet")]) == 0
    assert cli.main(["summary", str(tmp_path / "empty-folder-that-is-not-there")]) == 2
