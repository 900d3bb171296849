"""The emulator's own faults, with an emulator in this process (so a test can break it on
purpose) and real peers on loopback: a state that becomes non-physical anyway is refused
and told, and the emulator's bugs are counted apart from a peer's bad input."""

from __future__ import annotations

import json
import math
import threading
from dataclasses import replace

import pytest
from _emulator_harness import GCS_SYSID, InProcessEmulator, mav_client, pump
from pymavlink import mavutil

from firmware_emulator.failsafe import FailsafeConfig
from garbi_hil.contract.messages import MAX_POSITION_M
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.core.vehicle import is_physical

m = mavutil.mavlink
K = VehicleKeys()


def gcs_heartbeat(conn):
    conn.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def connect(box):
    conn = mav_client(box.mav_port)
    assert pump(box, conn, "HEARTBEAT", 3.0, each=lambda: gcs_heartbeat(conn)) is not None
    return conn


def command(box, conn, cmd, *params):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return pump(box, conn, "COMMAND_ACK", 2.0, cond=lambda a: a.command == cmd)


def texts_until(box, conn, needle: str, seconds: float, each=None):
    return pump(box, conn, "STATUSTEXT", seconds, cond=lambda t: needle in t.text, each=each)


@pytest.mark.timeout(30)
def test_a_state_that_becomes_non_finite_anyway_is_refused_and_told():
    with InProcessEmulator() as box:
        emu = box.emu
        gcs = connect(box)
        assert command(box, gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0

        def drive():
            gcs.mav.manual_control_send(1, 800, 0, 500, 300, 0)

        assert pump(box, gcs, "SERVO_OUTPUT_RAW", 2.0, each=drive,
                    cond=lambda s: s.servo1_raw > 1500) is not None
        emu.sim.vehicle = replace(emu.sim.vehicle, surge_mps=float("nan"))  # "anyway"
        text = texts_until(box, gcs, "Physics fault", 2.0, each=drive)
        assert text is not None and text.severity == m.MAV_SEVERITY_CRITICAL
        hb = pump(box, gcs, "HEARTBEAT", 2.0, each=drive,
                  cond=lambda h: h.system_status == m.MAV_STATE_CRITICAL)
        assert hb is not None and hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
        status = pump(box, gcs, "SYS_STATUS", 2.0, each=drive)
        assert not status.onboard_control_sensors_health & m.MAV_SYS_STATUS_AHRS
        servo = pump(box, gcs, "SERVO_OUTPUT_RAW", 1.0, each=drive)
        servo = pump(box, gcs, "SERVO_OUTPUT_RAW", 1.0, each=drive)
        assert (servo.servo1_raw, servo.servo2_raw) == (1500, 1500)  # thrusters neutral
        pos = pump(box, gcs, "LOCAL_POSITION_NED", 1.0, each=drive)
        assert all(math.isfinite(v) for v in (pos.x, pos.y, pos.vx, pos.vy))
        assert is_physical(emu.sim.vehicle, emu.sim.params.vehicle, MAX_POSITION_M)
        assert emu.health.physics_faults == 1 and emu.stats()["physics_faults"] == 1
        assert emu.health.internal_errors == 0, emu.health.by_kind
        # arming is refused while the fault lasts; a disarm clears it
        assert command(box, gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == 0
        assert emu.arming.fault is None and emu.arming.status == "standby"
        assert command(box, gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        gcs.close()


@pytest.mark.timeout(30)
def test_in_lockstep_a_blow_up_is_refused_and_the_steps_go_on():
    """A model the parameter table would refuse, forced in directly: the yaw axis blows up
    at once; every step is still published and the state stays physical."""
    with InProcessEmulator(lockstep=True,
                           failsafe=FailsafeConfig(pilot_timeout_s=30.0)) as box:
        emu = box.emu
        emu.sim.params = emu.sim.params.replace(
            vehicle=replace(emu.sim.params.vehicle, yaw_inertia=0.01))
        gcs = connect(box)
        assert command(box, gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
        start = emu.sim.step_count
        for _ in range(20):
            gcs.mav.manual_control_send(1, 0, 0, 500, 1000, 0)
            box.run(0.02)
        box.run(0.1)
        assert emu.sim.step_count == start + 20
        assert emu.health.physics_faults >= 1 and emu.health.internal_errors == 0
        assert is_physical(emu.sim.vehicle, emu.sim.params.vehicle, MAX_POSITION_M)
        assert texts_until(box, gcs, "Physics fault", 1.0) is not None
        att = pump(box, gcs, "ATTITUDE", 1.0, each=lambda: gcs.mav.manual_control_send(
            1, 0, 0, 500, 0, 0))
        assert att is not None and math.isfinite(att.yawspeed)
        gcs.close()


@pytest.mark.timeout(30)
def test_the_emulators_own_bugs_are_counted_apart_from_a_peers_bad_input():
    with InProcessEmulator() as box:
        emu = box.emu
        gcs = connect(box)
        link = emu.mavlink.links[0]

        def broken_set_mode(number):
            raise RuntimeError("a bug in set_mode")

        emu.set_mode = broken_set_mode
        gcs.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0, 0, 0, 0)
        text = texts_until(box, gcs, "Internal error", 2.0)
        assert text is not None
        assert link.counters.internal == 1 and link.counters.invalid == 0
        assert emu.health.internal_errors == 1
        status = pump(box, gcs, "SYS_STATUS", 2.0, each=lambda: gcs_heartbeat(gcs))
        assert status.errors_comm == 0 and status.errors_count4 == 0  # not the peer's fault
        # still serving
        gcs.mav.param_request_read_send(1, 1, b"SYSID_MYGCS", -1)
        assert pump(box, gcs, "PARAM_VALUE", 2.0).param_value == GCS_SYSID

        # a bug while answering sim/reset: the asker hears so; it is not a refused request
        def broken_reset(request):
            raise RuntimeError("a bug in reset")

        emu.reset = broken_reset
        from _emulator_harness import zenoh_session

        replies = []
        with zenoh_session(box.zenoh_endpoint) as session:
            asker = threading.Thread(target=lambda: replies.extend(
                session.get(K.reset, payload=b'{"seed": 3}', timeout=5.0)))
            asker.start()
            while asker.is_alive():
                box.run(0.05)
            asker.join()
        assert len(replies) == 1 and replies[0].err is not None
        assert "internal error" in json.loads(replies[0].err.payload.to_bytes())["error"]
        assert emu.health.internal_errors == 2 and emu.resets_refused == 0

        # a reply that cannot be delivered is counted as such
        class GoneAsker:
            payload = b""
            key_expr = K.reset

            def reply(self, *a, **kw):
                raise RuntimeError("query already dropped")

            reply_err = reply

            def drop(self):
                pass

        emu.reset = lambda request: {"ok": True}
        emu.zenoh.queries.put((K.reset, GoneAsker()))
        box.run(0.05)
        assert emu.health.reply_failures == 1 and emu.health.internal_errors == 2
        stats = emu.stats()
        assert stats["internal_errors"] == 2 and stats["reply_failures"] == 1
        assert stats["links"][0]["internal"] == 1
        gcs.close()
