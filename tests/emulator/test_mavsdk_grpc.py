"""MAVSDK as most of its Python users meet it: ``mavsdk-grpc`` (the gRPC wrapper whose wheel
bundles ``mavsdk_server``), tried as a ground-station user would. The test starts the
bundled ``mavsdk_server`` itself on a free gRPC port, so it owns the process and stops it,
and talks to it through the wrapper's asyncio API: heading, position, battery, health (armable
when arming would succeed), the autopilot's version, arm, drive and disarm. A pymavlink peer
on a second link reads the vehicle's own figures to compare with. Skips when mavsdk-grpc is not
installed (the ``dev`` extra has it).
"""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
from importlib.resources import files

import pytest
from _emulator_harness import EmulatorProcess, drain, free_port, latest, mav_client, wait_msg

mavsdk_grpc = pytest.importorskip("mavsdk_grpc")

MAVSDK_SYSID = 245
ORIGIN = (41.3851, 2.1734)  # the emulator's default SIM_OPOS_LAT/LNG


async def first(stream, accept=lambda value: True, timeout: float = 15.0):
    """The first value of an async stream that ``accept`` takes, within ``timeout`` s."""
    async def scan():
        async for value in stream:
            if accept(value):
                return value
    return await asyncio.wait_for(scan(), timeout)


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


async def fly(drone, own) -> None:
    await asyncio.wait_for(drone.connect(), 20.0)
    await first(drone.core.connection_state(), lambda s: s.is_connected)
    health = await first(drone.telemetry.health(), lambda h: h.is_armable)
    assert health.is_local_position_ok and health.is_global_position_ok
    version = await drone.info.get_version()
    assert (version.flight_sw_major, version.flight_sw_minor) == (4, 1)
    position = await first(drone.telemetry.position(),
                           lambda p: finite(p.latitude_deg, p.longitude_deg))
    assert position.latitude_deg == pytest.approx(ORIGIN[0], abs=1e-4)
    assert position.longitude_deg == pytest.approx(ORIGIN[1], abs=1e-4)
    battery = await first(drone.telemetry.battery(),
                          lambda b: finite(b.voltage_v) and b.voltage_v > 12.0)
    await first(drone.telemetry.heading(), lambda h: finite(h.heading_deg))

    await drone.action.arm()
    await first(drone.telemetry.armed(), bool, 5.0)
    for _ in range(60):  # 3 s of surge and yaw as the pilot, from SYSID_MYGCS (245)
        await drone.manual_control.set_manual_control_input(0.8, 0.0, 0.5, 0.4)
        await asyncio.sleep(0.05)
    pushed = await first(drone.telemetry.battery(),
                         lambda b: finite(b.current_battery_a) and b.current_battery_a > 5.0,
                         5.0)
    assert pushed.current_battery_a > 5.0  # the battery model's current follows the thrust
    own.mav.heartbeat_send(6, 8, 0, 0, 0)  # the emulator now streams to this link too
    drain(own)  # what queued up while MAVSDK flew is stale
    att = None
    for _ in range(600):  # sticks centred until the turn has died away (< 0.5 deg/s)
        await drone.manual_control.set_manual_control_input(0.0, 0.0, 0.5, 0.0)
        att = latest(own, "ATTITUDE", 0.05)
        if att is not None and abs(att.yawspeed) < 0.01:
            break
        await asyncio.sleep(0.0)
    assert att is not None and abs(att.yawspeed) < 0.01, "the vehicle did not come to rest"
    heading = (await first(drone.telemetry.heading())).heading_deg
    gap = (heading - math.degrees(att.yaw)) % 360.0
    assert min(gap, 360.0 - gap) < 5.0, (heading, math.degrees(att.yaw))  # the vehicle's own
    moved = await first(drone.telemetry.position())
    assert abs(moved.latitude_deg - ORIGIN[0]) + abs(moved.longitude_deg - ORIGIN[1]) > 1e-5
    await drone.action.disarm()
    await first(drone.telemetry.armed(), lambda armed: not armed, 5.0)
    assert battery.voltage_v > 12.0


@pytest.mark.timeout(120)
def test_mavsdk_grpc_reads_heading_position_battery_health_and_info_and_drives():
    sdk_port, own_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    grpc_port = free_port()
    server_binary = files("mavsdk_grpc.bin").joinpath("mavsdk_server")
    emulator = EmulatorProcess("--gcs-sysid", str(MAVSDK_SYSID), mavlink=[
        f"udpout:127.0.0.1:{sdk_port}", f"udpin:127.0.0.1:{own_port}"])
    own = mav_client(own_port)
    server = subprocess.Popen(
        [str(server_binary), "-p", str(grpc_port), "--sysid", str(MAVSDK_SYSID),
         "--compid", "190", f"udpin://127.0.0.1:{sdk_port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        own.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert wait_msg(own, "HEARTBEAT", 10.0) is not None
        # the wrapper only talks to the server we started (an address given: it starts none)
        drone = mavsdk_grpc.System(mavsdk_server_address="127.0.0.1", port=grpc_port)
        try:
            asyncio.run(asyncio.wait_for(fly(drone, own), 90.0))
        finally:
            del drone  # its __del__ looks for a server of its own: run it now, not at exit
    finally:
        own.close()
        server.kill()
        server.wait(10)
        emulator.stop()
