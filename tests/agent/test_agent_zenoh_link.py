"""The agent's MAVLink on Zenoh (``--link zenoh``) against a real Zenoh peer standing in for
BlueOS's mavlink-server: frames both ways, its wake-up fd, and hostile samples on
``mavlink_raw/out`` counted and dropped without touching the good ones."""

from __future__ import annotations

import json
import select
import time

import pytest
import zenoh
from pymavlink import mavutil

from garbi_hil.agent.link import MAX_RAW_SAMPLE_BYTES, ZenohMavLink
from garbi_hil.contract import zenoh_keys as zk
from garbi_hil.rig.loopback import free_port

mavlink = mavutil.mavlink


def session(listen: str | None = None, connect: str | None = None) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return zenoh.open(conf)


def poll_until(link: ZenohMavLink, count: int, timeout: float = 5.0) -> list:
    got: list = []
    end = time.monotonic() + timeout
    while len(got) < count and time.monotonic() < end:
        select.select([link.fileno()], [], [], 0.1)  # the loop's own wait
        got.extend(link.poll())
    return got


@pytest.mark.timeout(30)
def test_frames_both_ways_and_hostile_samples_are_counted_drops():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with session(listen=endpoint) as server, session(connect=endpoint) as agent_side:
        to_vehicle = []
        server.declare_subscriber(zk.BLUEOS_RAW_IN,
                                  lambda s: to_vehicle.append(s.payload.to_bytes()))
        link = ZenohMavLink(agent_side)
        try:
            vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            heartbeat = vehicle.heartbeat_encode(mavlink.MAV_TYPE_SUBMARINE,
                                                 mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 81, 19, mavlink.MAV_STATE_STANDBY, 3)
            frame = heartbeat.pack(vehicle)
            # BLOCK: the default DROP may lose a small put queued behind a large one
            out = server.declare_publisher(zk.BLUEOS_RAW_OUT,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
            # until the subscriptions have met (no fixed sleep: the machine may be loaded)
            end = time.monotonic() + 10.0
            while not link.poll() and time.monotonic() < end:
                out.put(frame)
                select.select([link.fileno()], [], [], 0.1)
            before = dict(link.drop_counts())
            status = vehicle.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            good = status.pack(vehicle)
            for payload in (b"\xfd\x09\x00junk", frame[:-3], b"\x00" * (MAX_RAW_SAMPLE_BYTES + 1),
                            frame[:-1] + bytes([frame[-1] ^ 0xFF]), good):
                out.put(payload)
            got = [m for m in poll_until(link, 1) if m.get_type() != "HEARTBEAT"]
            assert [m.get_type() for m in got] == ["SYS_STATUS"]  # samples keep their order
            drops = link.drop_counts()
            assert drops["oversize"] - before["oversize"] == 1
            assert drops["bad_frame"] - before["bad_frame"] >= 3  # junk, truncated, bad CRC
            # and the agent's frames reach the vehicle side, parsed by pymavlink's own parser
            end = time.monotonic() + 10.0
            while not to_vehicle and time.monotonic() < end:
                link.send(link.manual_control(0.5, -0.25))
                time.sleep(0.1)
            msgs = mavlink.MAVLink(None).parse_buffer(to_vehicle[0])
            assert [m.get_type() for m in msgs] == ["MANUAL_CONTROL"]
            assert (msgs[0].x, msgs[0].r, msgs[0].target) == (500, -250, 1)
            assert (msgs[0].get_srcSystem(), msgs[0].get_srcComponent()) == (255, 190)
        finally:
            link.close()
            link.close()  # twice is fine
        assert link.fileno() is None and link.poll() == []
