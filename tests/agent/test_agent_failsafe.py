"""Who disarmed the vehicle, when the agent could not watch (the soak's freeze): the agent is
SIGSTOPped longer than FS_GCS_TIMEOUT while a third peer floods its MAVLink port, so the
vehicle's GCS failsafe fires and its STATUSTEXT and CRITICAL heartbeats are dropped at the
agent's full socket. And a STATUSTEXT forged from another component of the vehicle's
system must not turn a pilot's disarm into a failsafe's. Real processes: the emulator and
the agent as subprocesses, the peers as real pymavlink connections over UDP loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from _emulator_harness import command, connect_client, wait_msg
from rule_dive import real_time_rule_dive

from garbi_hil.contract import log_topics as topics
from garbi_hil.link.pymavlink_adapter import mavlink2 as m
from garbi_hil.review.reader import read_dive_log
from garbi_hil.review.summary import summarize

PEER_SYSID = 77
"""Not the vehicle's SYSID_MYGCS (255, the agent's): its heartbeats feed no failsafe."""
FS_GCS_TIMEOUT_S = 2.0
JUNK_DATAGRAMS = 3000
"""More than the agent's socket holds (the default 208 KiB buffer: a few hundred)."""


def events(log, name: str) -> list[dict]:
    return [json.loads(e["detail"]) for e in log.data(topics.LINK) if e["event"] == name]


def armed(hb) -> bool:
    return bool(hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)


def vehicle_heartbeats(peer, seconds: float, provoke: bool = False) -> list:
    """The vehicle's HEARTBEATs for ``seconds``; ``provoke``: meanwhile a PARAM_SET of
    SYSID_MYGCS every 50 ms, which the vehicle refuses with a STATUSTEXT to every link (as
    the soak's attacker does)."""
    out, end, next_set = [], time.monotonic() + seconds, 0.0
    while (now := time.monotonic()) < end:
        if provoke and now >= next_set:
            peer.mav.param_set_send(1, 1, b"SYSID_MYGCS", float(PEER_SYSID),
                                    m.MAV_PARAM_TYPE_REAL32)
            next_set = now + 0.05
        msg = peer.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        if msg is not None and msg.get_srcSystem() == 1 and msg.get_srcComponent() == 1:
            out.append(msg)
    return out


@contextmanager
def dive_with_peer(tmp_path: Path, *agent_args: str):
    """A real-time dive, and a third peer (system 77) on its own emulator link once the
    agent has armed the vehicle."""
    with real_time_rule_dive(tmp_path, *agent_args) as (agent, link, peer_port, log_path, out):
        peer = connect_client(peer_port, source_system=PEER_SYSID, source_component=1)
        try:
            assert wait_msg(peer, "HEARTBEAT", 10.0, cond=armed) is not None
            yield agent, peer, link, log_path, out
        finally:
            peer.close()


FAILSAFES = {
    # the GCS failsafe: the vehicle clears it at the agent's first heartbeat back
    "gcs": ((("FS_GCS_TIMEOUT", FS_GCS_TIMEOUT_S),), "no GCS heartbeat"),
    # the pilot-input failsafe set to disarm, the GCS one off: the vehicle clears it at the
    # agent's first command back, with "Manual control regained", no word of a failsafe
    "pilot": ((("FS_GCS_ENABLE", 0.0), ("FS_PILOT_INPUT", 2.0), ("FS_PILOT_TIMEOUT", 1.0)),
              "no MANUAL_CONTROL"),
}


@pytest.mark.timeout(150)
@pytest.mark.parametrize("kind, rearm", [("gcs", False), ("pilot", False), ("pilot", True)])
def test_a_failsafe_the_agent_could_not_see_is_still_the_failsafes(tmp_path, kind, rearm):
    """The vehicle reports its failsafe, but to a frozen agent whose socket is full; it
    clears it (status back to STANDBY) as soon as the agent speaks again. The agent knows
    its own silence outlasted the vehicle's timeout (FS_* as the vehicle reported them):
    that failsafe disarmed it. Meanwhile the peer provokes STATUSTEXT replies, as the
    soak's attacker does; they decide nothing."""
    settings, why = FAILSAFES[kind]
    extra = ("--rearm-after-failsafe",) if rearm else ()
    with dive_with_peer(tmp_path, *extra) as (agent, peer, link, log_path, out):
        for name, value in settings:
            peer.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
            assert wait_msg(peer, "PARAM_VALUE", 3.0, cond=lambda p, n=name, v=value:
                            p.param_id == n and abs(p.param_value - v) < 1e-6) is not None
        vehicle_heartbeats(peer, 2.0)  # mid-dive
        os.kill(agent.pid, signal.SIGSTOP)
        try:
            time.sleep(0.3)  # some of the vehicle's telemetry in the agent's buffer first
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
                for _ in range(JUNK_DATAGRAMS):  # then the buffer is full: the rest is lost
                    junk.sendto(b"\0" * 256, ("127.0.0.1", link.udp))
            during = vehicle_heartbeats(peer, FS_GCS_TIMEOUT_S + 1.7, provoke=True)
        finally:
            os.kill(agent.pid, signal.SIGCONT)
        assert during and not armed(during[-1]), "the failsafe did not disarm"
        assert during[-1].system_status == m.MAV_STATE_CRITICAL
        after = vehicle_heartbeats(peer, 5.0, provoke=True)
        assert any(armed(hb) for hb in after) == rearm
        if rearm:
            agent.send_signal(signal.SIGINT)
        assert agent.wait(timeout=20) == 0, out.read_text()
    log = read_dive_log(log_path)
    failsafe = events(log, "disarmed_by_failsafe")
    assert len(failsafe) == 1 and not events(log, "disarmed_by_pilot"), out.read_text()
    assert why in failsafe[0]["why"]
    summary = summarize(log_path)
    assert summary["link"]["failsafe_disarms"] == 1 and summary["link"]["pilot_disarms"] == 0
    if not rearm:
        assert summary["dive"]["stop_reason"].startswith("disarmed by a vehicle failsafe")
        assert "SYSID_MYGCS" not in summary["dive"]["stop_reason"]  # not the peer's texts


@pytest.mark.timeout(120)
def test_a_forged_failsafe_statustext_does_not_make_a_pilot_disarm_a_failsafe(tmp_path):
    """STATUSTEXT "GCS failsafe" from the vehicle's system id but not its autopilot
    (component 2), then a disarm by command: the pilot's. With --rearm-after-failsafe a
    forged failsafe would have the agent arm the vehicle again under the pilot."""
    with dive_with_peer(tmp_path, "--rearm-after-failsafe") as (agent, peer, link, log_path,
                                                                  out):
        forger = m.MAVLink(None, srcSystem=1, srcComponent=2)
        text = forger.statustext_encode(m.MAV_SEVERITY_CRITICAL,
                                        b"GCS failsafe: no GCS heartbeat").pack(forger)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for _ in range(5):
                sock.sendto(text, ("127.0.0.1", link.udp))
                time.sleep(0.05)
            ack = command(peer, m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
            for _ in range(5):
                sock.sendto(text, ("127.0.0.1", link.udp))
                time.sleep(0.05)
        assert ack is not None and ack.result == m.MAV_RESULT_ACCEPTED
        after = vehicle_heartbeats(peer, 5.0)
        assert len(after) >= 3 and not any(armed(hb) for hb in after[1:]), \
            "the agent re-armed the vehicle after the pilot's disarm"
        assert agent.wait(timeout=20) == 0, out.read_text()
    log = read_dive_log(log_path)
    assert len(events(log, "disarmed_by_pilot")) == 1 and not events(log,
                                                                     "disarmed_by_failsafe")
    assert summarize(log_path)["dive"]["stop_reason"].startswith("disarmed by the pilot")


@pytest.mark.timeout(120)
def test_a_frozen_agent_does_not_lose_a_vehicle_that_kept_talking(tmp_path):
    """Frozen past its link time-out (not past any failsafe's), with a truncated MAVLink
    packet first in its socket and the vehicle's messages behind it: the agent was not
    listening, the vehicle was talking. It must neither call the vehicle lost (whose
    recovery arms it again, whatever disarmed it) nor stop reading at the broken packet."""
    with dive_with_peer(tmp_path, "--link-timeout", "1.5") as (agent, peer, link, log_path,
                                                                 out):
        vehicle_heartbeats(peer, 1.0)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            os.kill(agent.pid, signal.SIGSTOP)
            try:
                # a MAVLink 2 header that promises 20 bytes of payload, and stops
                sock.sendto(b"\xfd\x14\x00\x00\x07", ("127.0.0.1", link.udp))
                time.sleep(2.5)
            finally:
                os.kill(agent.pid, signal.SIGCONT)
        after = vehicle_heartbeats(peer, 3.0)
        assert after and all(armed(hb) for hb in after)
        agent.send_signal(signal.SIGINT)
        assert agent.wait(timeout=20) == 0, out.read_text()
    log = read_dive_log(log_path)
    assert not events(log, "vehicle_lost"), out.read_text()
    assert not events(log, "disarmed_by_pilot") and not events(log, "disarmed_by_failsafe")
