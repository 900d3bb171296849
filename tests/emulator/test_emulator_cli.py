"""``garbi-emulator`` as a command: start-up line, clean exit on signals, one-line errors."""

from __future__ import annotations

import signal
import socket
import subprocess

import pytest
from _emulator_harness import REPO, EmulatorProcess, emulator_command, free_port

from garbi_hil.contract import zenoh_keys
from garbi_hil.contract.zenoh_keys import VehicleKeys


def run(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run(emulator_command(*args), cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_start_up_line_and_clean_exit_on_signal(sig):
    emu = EmulatorProcess("--vehicle-id", "garbi2", "--lockstep")
    line = emu.startup_line
    assert f"udpin:127.0.0.1:{emu.mav_port}" in line
    assert f"listening on tcp/127.0.0.1:{emu.zenoh_port}" in line
    keys = VehicleKeys("garbi2")
    assert keys.prefix + "/" in line and zenoh_keys.IMAGE in line and "lockstep" in line
    assert zenoh_keys.STEP in line and keys.reset in line
    rc = emu.stop(sig)
    assert rc == 0
    assert emu.proc.stdout is None or emu.proc.stdout.closed


@pytest.mark.timeout(30)
def test_help_lists_the_flags():
    out = run("--help")
    assert out.returncode == 0
    for flag in ("--mavlink", "--lockstep", "--speed", "--mismatch", "--signing-key",
                 "--zenoh-listen", "--zenoh-connect", "--vehicle-id", "--seed", "--gcs-sysid"):
        assert flag in out.stdout


@pytest.mark.timeout(60)
@pytest.mark.parametrize("args", [
    ("--speed", "-2"),
    ("--sysid", "300"),
    ("--lockstep", "--speed", "3"),
    ("--mismatch", "no-such-preset"),
    ("--mavlink", "serial:/dev/null"),
    ("--mavlink", "udpin:127.0.0.1:notaport"),
    ("--signing-key", "/nonexistent/key"),
    ("--zenoh-listen", "bogus/endpoint"),
    ("--frobnicate",),
    ("--params", "UNSTABLE"),
    ("--vehicle-id", "a/b"),
])
def test_bad_arguments_give_one_line_and_exit_2(args, tmp_path):
    if "UNSTABLE" in args:  # a model the integrator cannot handle: refused at start-up
        unstable = tmp_path / "unstable.json"
        unstable.write_text('{"vehicle": {"yaw_inertia": 0.05}}')
        args = tuple(str(unstable) if a == "UNSTABLE" else a for a in args)
    out = run("--mavlink", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
              "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", *args)
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("garbi-emulator: error:"), out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


@pytest.mark.timeout(60)
def test_ports_in_use_give_one_line_and_exit_2():
    busy_tcp = socket.socket()
    busy_tcp.bind(("127.0.0.1", 0))
    busy_tcp.listen()
    busy_udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy_udp.bind(("127.0.0.1", 0))
    try:
        tcp_port, udp_port = busy_tcp.getsockname()[1], busy_udp.getsockname()[1]
        cases = [
            ("--mavlink", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
             "--zenoh-listen", f"tcp/127.0.0.1:{tcp_port}"),
            ("--mavlink", f"tcpin:127.0.0.1:{tcp_port}",
             "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"),
            ("--mavlink", f"udpin:127.0.0.1:{udp_port}",
             "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"),
        ]
        for args in cases:
            out = run(*args)
            assert out.returncode == 2, (args, out)
            lines = out.stderr.strip().splitlines()
            assert len(lines) == 1 and "error" in lines[0], out.stderr
            assert "Traceback" not in out.stderr
    finally:
        busy_tcp.close()
        busy_udp.close()


@pytest.mark.timeout(40)
def test_several_endpoints_at_once_udpout_and_tcpin():
    """Two clients on two kinds of endpoint see the same vehicle."""
    import os

    os.environ["MAVLINK20"] = "1"
    from _emulator_harness import gcs_heartbeat, wait_msg
    from pymavlink import mavutil

    out_port = free_port(socket.SOCK_DGRAM)
    tcp_port = free_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{out_port}", source_system=255)
    emu = EmulatorProcess(mavlink=[f"udpout:127.0.0.1:{out_port}", f"tcpin:127.0.0.1:{tcp_port}"])
    try:
        assert wait_msg(listener, "HEARTBEAT", 5.0) is not None
        tcp = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=255,
                                         source_component=190)
        gcs_heartbeat(tcp)
        assert wait_msg(tcp, "HEARTBEAT", 5.0) is not None
        tcp.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
        assert wait_msg(tcp, "PARAM_VALUE", 3.0).param_value == 5.0
        tcp.close()
        # a second TCP client after the first left is served too
        tcp = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=255,
                                         source_component=190)
        assert wait_msg(tcp, "HEARTBEAT", 5.0) is not None
        tcp.close()
        assert wait_msg(listener, "ATTITUDE", 3.0) is not None
    finally:
        assert emu.stop() == 0
        listener.close()
