"""Two hosts for real: the emulator in one network namespace, the Zenoh router and the agent
in another, joined by a veth pair, so MAVLink (UDP) and Zenoh (TCP) cross a real network
interface instead of loopback.

    namespace "vehicle"  10.200.0.1/30 ==veth== 10.200.0.2/30  namespace "shore"
    garbi-emulator --lockstep                               garbi-router -l tcp/0.0.0.0:7447
      --mavlink udpout:10.200.0.2:14550                     garbi-agent --link udp:10.200.0.2:14550
      -m client -e tcp/10.200.0.2:7447                        --zenoh tcp/127.0.0.1:7447

The addresses exist only inside the two namespaces the test creates; nothing is sent
anywhere else. It needs root and ``ip netns`` (iproute2) and is skipped with the reason
otherwise. :class:`TwoHosts` removes the namespaces (which destroys the veth pair) on the
way out, whatever happened, after the processes in them have been stopped; namespaces left
by an earlier run that was SIGKILLed are removed when the next run starts.

The router itself is also tested on loopback, which needs no root.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest

from garbi_hil.contract import log_topics as topics
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import Children, free_port, running_children_pids, wait_for_exit

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable
NS_PREFIX = "garbi-t"
VEHICLE_IP, SHORE_IP, PREFIX_LEN = "10.200.0.1", "10.200.0.2", 30
MAVLINK_PORT, ZENOH_PORT = 14550, 7447
EPISODES = 3
NO_SHM = "transport/shared_memory/enabled:false"
"""Zenoh 1.x moves payloads over 3 kB through shared memory between processes on one host
(``transport/shared_memory/transport_optimization``), and network namespaces share
/dev/shm: without this the camera frames would not cross the veth at all. Off on the
emulator and the router (the agent has no flag for it; SHM needs both ends)."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done


def namespaces() -> list[str]:
    out = ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists()


def sweep_stale() -> None:
    """Remove namespaces of earlier runs whose pytest process is gone and which hold no
    process (a SIGKILLed run cannot clean up; its children died with it, PDEATHSIG)."""
    for name in namespaces():
        m = re.fullmatch(rf"{NS_PREFIX}(\d+)-\d+-(vehicle|shore)", name)
        if m and not _pid_alive(int(m.group(1))):
            if not ip("netns", "pids", name, check=False).stdout.strip():
                ip("netns", "del", name, check=False)


def netns_unavailable() -> str | None:
    """Why namespaces cannot be used here, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    if shutil.which("ip") is None:
        return "no 'ip' command (iproute2)"
    probe = f"{NS_PREFIX}{os.getpid()}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"'ip netns add' failed: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


class TwoHosts:
    """Two fresh network namespaces joined by a veth pair with a /30 between them."""

    _count = 0

    def __init__(self) -> None:
        TwoHosts._count += 1
        tag = f"{os.getpid()}-{TwoHosts._count}"
        self.vehicle, self.shore = f"{NS_PREFIX}{tag}-vehicle", f"{NS_PREFIX}{tag}-shore"
        short = f"{os.getpid() % 100000}{TwoHosts._count % 10}"
        self.vehicle_dev, self.shore_dev = f"gv{short}", f"gs{short}"  # <= 15 characters

    def __enter__(self) -> TwoHosts:
        sweep_stale()
        try:
            ip("netns", "add", self.vehicle)
            ip("netns", "add", self.shore)
            # Created directly inside the namespaces: the pair never appears in ours.
            ip("link", "add", self.vehicle_dev, "netns", self.vehicle, "type", "veth",
               "peer", "name", self.shore_dev, "netns", self.shore)
            for ns, dev, addr in ((self.vehicle, self.vehicle_dev, VEHICLE_IP),
                                  (self.shore, self.shore_dev, SHORE_IP)):
                ip("-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", dev)
                ip("-n", ns, "link", "set", dev, "up")
                ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.cleanup()
            raise
        return self

    def cleanup(self) -> None:
        for ns in (self.vehicle, self.shore):
            ip("netns", "del", ns, check=False)  # deleting a namespace destroys its veth end

    def __exit__(self, *exc) -> None:
        self.cleanup()

    @staticmethod
    def prefix(ns: str) -> list[str]:
        """Run a command inside ``ns`` with our environment passed explicitly."""
        env = [f"PYTHONPATH={REPO}" + (os.pathsep + os.environ["PYTHONPATH"]
                                       if os.environ.get("PYTHONPATH") else ""),
               "PYTHONUNBUFFERED=1", "MAVLINK20=1"]
        return ["ip", "netns", "exec", ns, "env", *env]

    def counters(self, ns: str, dev: str) -> dict[str, int]:
        out = {}
        for name in ("rx_packets", "tx_packets", "rx_bytes", "tx_bytes"):
            done = subprocess.run([*self.prefix(ns), "cat",
                                   f"/sys/class/net/{dev}/statistics/{name}"],
                                  capture_output=True, text=True, timeout=10)
            out[name] = int(done.stdout.strip() or -1)
        return out


def waiter(pattern: str) -> tuple[threading.Event, callable]:
    seen = threading.Event()

    def on_line(line: str) -> None:
        if pattern in line:
            seen.set()

    return seen, on_line


needs_netns = pytest.mark.skipif(bool(reason := netns_unavailable()),
                                 reason=f"network namespaces unavailable: {reason}")


@needs_netns
@pytest.mark.timeout(90)
def test_lockstep_dive_across_two_namespaces(tmp_path):
    log = tmp_path / "dive.mcap"
    started = time.monotonic()
    with TwoHosts() as net:
        with Children() as children:
            listening, on_line = waiter("listening on")
            children.named("router", ["-m", "garbi_hil.rig.router", "-l",
                                      f"tcp/0.0.0.0:{ZENOH_PORT}", "--cfg", NO_SHM],
                           tmp_path / "router.log", on_line, prefix=net.prefix(net.shore))
            assert listening.wait(20), "router never said it was listening"
            emulator = children.named("emulator", [
                "-m", "firmware_emulator", "--lockstep", "--seed", "5",
                "--mavlink", f"udpout:{SHORE_IP}:{MAVLINK_PORT}",
                "-m", "client", "-e", f"tcp/{SHORE_IP}:{ZENOH_PORT}", "--zenoh-cfg", NO_SHM],
                tmp_path / "emulator.log", prefix=net.prefix(net.vehicle))
            agent = children.named("agent", [
                "-m", "garbi_hil.agent.cli", "--link", f"udp:{SHORE_IP}:{MAVLINK_PORT}",
                "--zenoh", f"tcp/127.0.0.1:{ZENOH_PORT}", "--clock", "lockstep",
                "--episodes", str(EPISODES), "--seed", "5", "--log", str(log),
                "--connect-timeout", "20"], tmp_path / "agent.log",
                prefix=net.prefix(net.shore))
            code = wait_for_exit(agent, time.monotonic() + 60, also=[emulator])
            assert code == 0, (f"agent: {code}; {agent.tail()} / emulator: {emulator.tail()}"
                               f" / router: {children.children[0].tail()}")
            # the two ends are read one after the other: read until a packet still on
            # its way (a last acknowledgement, a heartbeat) has landed on both
            for _ in range(20):
                shore = net.counters(net.shore, net.shore_dev)
                vehicle = net.counters(net.vehicle, net.vehicle_dev)
                if (vehicle["tx_bytes"], vehicle["rx_bytes"]) == (shore["rx_bytes"],
                                                                  shore["tx_bytes"]):
                    break
                time.sleep(0.1)
            pids = [c.pid for c in children.children]
        assert not running_children_pids(pids), "processes left in the namespaces"
        names = (net.vehicle, net.shore)
    # The namespaces and both veth ends are gone.
    assert not set(names) & set(namespaces())
    assert ip("link", "show", "dev", net.vehicle_dev, check=False).returncode != 0
    assert ip("link", "show", "dev", net.shore_dev, check=False).returncode != 0

    dive = read_dive_log(log)
    ends = [e for e in dive.data(topics.EPISODE) if e["event"] == topics.EPISODE_END]
    assert len(ends) == EPISODES
    assert [e["episode"] for e in ends] == list(range(EPISODES))
    assert all(e["steps"] >= 1 for e in ends)
    # What the agent got and sent went through the veth: the camera frames came in on the
    # shore's end, the commands went out of it, and the two ends agree.
    frame_bytes = sum(len(f.data) for f in dive.data(topics.CAMERA_IMAGE))
    commands = len(dive.data(topics.COMMAND))
    assert frame_bytes > 10_000
    assert shore["rx_bytes"] >= frame_bytes, (shore, frame_bytes)
    assert shore["tx_packets"] >= commands, (shore, commands)
    assert vehicle["tx_bytes"] == shore["rx_bytes"] and vehicle["rx_bytes"] == shore["tx_bytes"]
    assert time.monotonic() - started < 60


@needs_netns
@pytest.mark.timeout(60)
def test_namespaces_and_processes_removed_on_failure(tmp_path):
    pids = []
    with pytest.raises(RuntimeError, match="boom"):
        with TwoHosts() as net:
            names = (net.vehicle, net.shore)
            assert set(names) <= set(namespaces())
            with Children() as children:
                listening, on_line = waiter("listening on")
                router = children.named("router", ["-m", "garbi_hil.rig.router", "-l",
                                                   f"tcp/{SHORE_IP}:{ZENOH_PORT}"],
                                        tmp_path / "router.log", on_line,
                                        prefix=net.prefix(net.shore))
                pids.append(router.pid)
                assert listening.wait(20), router.tail()
                raise RuntimeError("boom")
    assert not running_children_pids(pids)
    assert not set(names) & set(namespaces())
    assert ip("link", "show", "dev", net.shore_dev, check=False).returncode != 0


def test_stale_namespaces_of_dead_runs_are_swept():
    if netns_unavailable():
        pytest.skip(f"network namespaces unavailable: {netns_unavailable()}")
    dead = 2**22 + 1  # above the default pid_max: no such process
    while _pid_alive(dead):
        dead += 1
    name = f"{NS_PREFIX}{dead}-1-vehicle"
    ip("netns", "add", name)
    try:
        sweep_stale()
        assert name not in namespaces()
    finally:
        ip("netns", "del", name, check=False)


# ---------------------------------------------------------------------- the router alone
@pytest.mark.timeout(60)
def test_router_on_loopback_carries_a_lockstep_dive(tmp_path):
    """Emulator (client) -> garbi-router <- agent (peer), all on 127.0.0.1."""
    port, mav = free_port(), free_port(__import__("socket").SOCK_DGRAM)
    log = tmp_path / "dive.mcap"
    with Children() as children:
        listening, on_line = waiter(f"listening on tcp/127.0.0.1:{port}")
        children.named("router", ["-m", "garbi_hil.rig.router", "-l", f"tcp/127.0.0.1:{port}"],
                       tmp_path / "router.log", on_line)
        assert listening.wait(20), children.children[0].tail()
        emulator = children.named("emulator", [
            "-m", "firmware_emulator", "--lockstep", "--seed", "3",
            "--mavlink", f"udpout:127.0.0.1:{mav}", "-m", "client",
            "-e", f"tcp/127.0.0.1:{port}"], tmp_path / "emulator.log")
        agent = children.named("agent", [
            "-m", "garbi_hil.agent.cli", "--link", f"udp:127.0.0.1:{mav}",
            "--zenoh", f"tcp/127.0.0.1:{port}", "--episodes", "2", "--seed", "3",
            "--log", str(log)], tmp_path / "agent.log")
        code = wait_for_exit(agent, time.monotonic() + 40, also=[emulator])
        assert code == 0, f"{agent.tail()} / {emulator.tail()}"
    ends = [e for e in read_dive_log(log).data(topics.EPISODE) if e["event"] == "end"]
    assert len(ends) == 2


def test_router_help_and_bad_endpoint():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    helped = subprocess.run([PYTHON, "-m", "garbi_hil.rig.router", "--help"], env=env,
                            capture_output=True, text=True, timeout=30)
    assert helped.returncode == 0
    for flag in ("--listen", "--connect", "--config", "--cfg", "--multicast-scouting",
                 "--duration", "Exit codes"):
        assert flag in helped.stdout
    bad = subprocess.run([PYTHON, "-m", "garbi_hil.rig.router", "-l", "nonsense/x:1",
                          "--duration", "1"], env=env, capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 2
    assert bad.stderr.startswith("garbi-router: error:") and len(bad.stderr.splitlines()) == 1


def test_router_stops_on_sigterm_with_a_clean_exit(tmp_path):
    port = free_port()
    with Children() as children:
        listening, on_line = waiter("listening on")
        router = children.named("router", ["-m", "garbi_hil.rig.router", "-l",
                                           f"tcp/127.0.0.1:{port}"], tmp_path / "r.log",
                                on_line)
        assert listening.wait(20)
        router.proc.terminate()
        assert router.wait(10) == 0


def test_commands_are_declared_in_pyproject():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["garbi-router"] == "garbi_hil.rig.router:main"
    assert scripts["garbi-netem"] == "garbi_hil.rig.netem:main"
