"""MAVSDK, a peer this project did not write, tried as a ground-station user would: the
native ``mavsdk`` binding (4.x, its wheel carries the MAVSDK library; nothing is fetched at
run time) reads heading, position, battery, health and the autopilot's version, arms, and
drives with its manual-control plugin (from its default system id, 245, which the
emulator is told is SYSID_MYGCS). A pymavlink peer on a second link reads the vehicle's
own figures to compare with. Skips when mavsdk is not installed (the ``dev`` extra has it).
"""

from __future__ import annotations

import math
import socket
import time

import pytest
from _emulator_harness import EmulatorProcess, free_port, latest, mav_client, wait_msg

mavsdk = pytest.importorskip("mavsdk", minversion="4.0")

from mavsdk.plugins.action.action import Action  # noqa: E402
from mavsdk.plugins.info.info import Info  # noqa: E402
from mavsdk.plugins.manual_control.manual_control import ManualControl  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import Telemetry  # noqa: E402

MAVSDK_SYSID = 245
ORIGIN = (41.3851, 2.1734)  # the emulator's default SIM_OPOS_LAT/LNG


def until(predicate, timeout: float, every: float = 0.1):
    """The first truthy ``predicate()`` within ``timeout`` s, else the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(every)


@pytest.mark.timeout(90)
def test_mavsdk_reads_heading_position_battery_health_and_info_and_drives():
    sdk_port, own_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    emulator = EmulatorProcess("--gcs-sysid", str(MAVSDK_SYSID), mavlink=[
        f"udpout:127.0.0.1:{sdk_port}", f"udpin:127.0.0.1:{own_port}"])
    sdk = None
    own = mav_client(own_port)
    try:
        sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.GROUND_STATION))
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{sdk_port}") == \
            mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(15.0)
        assert system is not None and system.get_system_id() == 1
        telemetry, info = Telemetry(system), Info(system)
        action, manual = Action(system), ManualControl(system)
        # health: armable because arming would succeed (SYS_STATUS PREARM_CHECK)
        health = until(lambda: telemetry.health().is_armable and telemetry.health(), 15.0)
        assert health and health.is_armable, telemetry.health()
        assert health.is_local_position_ok and health.is_global_position_ok
        # info is the autopilot's: ArduSub 4.1, vendor and product ids, a uid
        version = info.get_version()
        assert (version.flight_sw_major, version.flight_sw_minor) == (4, 1)
        product = info.get_product()
        assert product.vendor_id and product.product_id
        assert info.get_identification().legacy_uid
        # position and heading: present at once, at the origin, facing north
        def known_position():  # MAVSDK reports NaN (truthy) until a position has come
            p = telemetry.position()
            return p if math.isfinite(p.latitude_deg) and math.isfinite(p.longitude_deg) \
                else None

        position = until(known_position, 10.0)
        assert position is not None, "no position from MAVSDK within 10 s"
        assert position.latitude_deg == pytest.approx(ORIGIN[0], abs=1e-4)
        assert position.longitude_deg == pytest.approx(ORIGIN[1], abs=1e-4)
        idle_current = until(lambda: (lambda a: a if math.isfinite(a) and a > 0 else None)(
            telemetry.battery().current_battery_a), 5.0)
        assert idle_current is not None, "no battery current from MAVSDK within 5 s"
        assert idle_current > 0 and telemetry.battery().voltage_v > 12.0
        # arm and drive as the pilot (MANUAL_CONTROL from sysid 245, SYSID_MYGCS)
        action.arm()
        assert until(telemetry.armed, 5.0)
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            manual.set_manual_control_input(0.8, 0.0, 0.5, 0.4)
            time.sleep(0.05)
        assert telemetry.battery().current_battery_a > idle_current + 5.0  # follows thrust
        own.mav.heartbeat_send(6, 8, 0, 0, 0)  # the emulator now answers this link too
        assert wait_msg(own, "HEARTBEAT", 5.0) is not None

        def at_rest():  # sticks centred until the turn has died away (< 0.5 deg/s)
            manual.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
            att = latest(own, "ATTITUDE", 0.2)
            return att is not None and abs(att.yawspeed) < 0.01 and att

        att = until(at_rest, 30.0, every=0.0)
        assert att, "the vehicle did not come to rest"
        moved = telemetry.position()
        assert abs(moved.latitude_deg - ORIGIN[0]) + abs(moved.longitude_deg - ORIGIN[1]) \
            > 1e-5  # about a metre
        heading = telemetry.heading().heading_deg
        assert abs(heading) > 5.0
        # ... and they are the vehicle's own figures, as a pymavlink peer reads them
        gap = (heading - math.degrees(att.yaw)) % 360.0
        assert min(gap, 360.0 - gap) < 3.0, (heading, math.degrees(att.yaw))
        glob = latest(own, "GLOBAL_POSITION_INT", 1.0)
        assert telemetry.position().latitude_deg == pytest.approx(glob.lat / 1e7, abs=2e-6)
        action.disarm()
        assert until(lambda: not telemetry.armed(), 5.0)
        assert telemetry.health().is_armable
    finally:
        own.close()
        if sdk is not None:
            sdk.destroy()
        emulator.stop()
