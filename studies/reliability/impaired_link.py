"""Dive outcomes through an impaired link: does the policy still succeed, and does the
vehicle stay safe when the link is too bad?

For each setting, the emulator and the agent (shipped policy) dive with MAVLink (UDP) and
Zenoh (TCP) through the user-space link-impairment proxy (garbi_hil/rig/netem.py), the same
impairment both ways, until ``--episodes`` episodes have ended or ``--cap`` seconds have
passed. Episode k resets with seed <seed> + k in every setting, so the settings see the
same targets. Zenoh's shared memory is off on the emulator, so the camera frames cross the
proxy (on one host Zenoh would otherwise move them through /dev/shm).

Beside the impaired path the bench watches the vehicle directly:

* a second, unimpaired MAVLink endpoint of the emulator (``udpout:`` to the bench) gives
  every STATUSTEXT the vehicle sent (failsafes) and its armed state;
* a Zenoh peer connected straight to the emulator records ``thrusters``;
* the proxy reports when each MANUAL_CONTROL reached the vehicle. *Unattended thrust* is
  the longest time the thrusters were commanded non-neutral with no MANUAL_CONTROL having
  reached the vehicle for more than one control period (by design at most
  FS_PILOT_TIMEOUT = 1 s plus a period; real time only).

It prints one row per setting and writes JSON with the configuration, the command, the code
version and every figure::

    .venv/bin/python -m bench.impaired_link --json docs/results/impaired-link.json
    .venv/bin/python -m bench.impaired_link --clock lockstep --settings perfect,50ms-5pct \\
        --json docs/results/impaired-link-lockstep.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import zenoh
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.io.policy_file import shipped_policy_path
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.impairment import Impairment
from garbi_hil.rig.loopback import Children, free_port, terminate_on_sigterm
from garbi_hil.rig.netem import REVERSE, ProxyThread
from garbi_hil.stats import wilson_interval

PERIOD_S = 0.1
FS_PILOT_TIMEOUT_S = 1.0
"""The emulator's default FS_PILOT_TIMEOUT (docs/interfaces.md)."""
FS_GCS_TIMEOUT_S = 5.0
"""The emulator's default FS_GCS_TIMEOUT: with FS_GCS_ENABLE = 2 it disarms after this long
without a ground-station heartbeat, so after the agent exits the vehicle must be disarmed
within it (by the agent's own disarm, or by this failsafe)."""
NO_SHM = "transport/shared_memory/enabled:false"
MANUAL_CONTROL_ID = 69

_GOOD = Impairment(delay_ms=50, jitter_ms=20, loss=0.05)
SETTINGS: dict[str, tuple[Impairment, Impairment]] = {
    # name: (MAVLink / UDP, Zenoh / TCP), each applied both ways
    "perfect": (Impairment(), Impairment()),
    "50ms-5pct": (_GOOD, _GOOD),
    "150ms-10pct": (Impairment(delay_ms=150, jitter_ms=50, loss=0.10),) * 2,
    "reorder-dup": (Impairment(delay_ms=50, jitter_ms=20, loss=0.05, reorder=0.2,
                               reorder_ms=60, duplicate=0.1),) * 2,
    "400ms-20pct": (Impairment(delay_ms=400, jitter_ms=100, loss=0.20),) * 2,
    "outage-4s": (Impairment(delay_ms=50, jitter_ms=20, loss=0.05, outage_s=4,
                             outage_at_s=10, outage_every_s=25),) * 2,
    "outage-7s": (Impairment(delay_ms=50, jitter_ms=20, loss=0.05, outage_s=7,
                             outage_at_s=10, outage_every_s=25),) * 2,
    # the camera stream stalls, MAVLink stays up
    "camera-outage-4s": (_GOOD, Impairment(delay_ms=50, jitter_ms=20, loss=0.05, outage_s=4,
                                           outage_at_s=10, outage_every_s=25)),
}
DEFAULT_SETTINGS = "perfect,50ms-5pct,150ms-10pct,reorder-dup,400ms-20pct"
OUTAGE_SETTINGS = "outage-4s,outage-7s,camera-outage-4s"
STALE_FRAME_MS = 1000.0
"""A command computed from a frame older than this counts as flying blind."""


class VehicleWatch(threading.Thread):
    """The emulator's unimpaired MAVLink endpoint: STATUSTEXT and armed-state changes."""

    def __init__(self, port: int):
        super().__init__(daemon=True, name="vehicle-watch")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.stop_event = threading.Event()
        self.statustext: list[tuple[int, str]] = []
        self.armed_changes: list[tuple[int, bool]] = []
        self._armed: bool | None = None
        self.exit_ns: int | None = None
        """When the agent exited (set by the bench)."""

    def disarmed_since(self, t_ns: int) -> int | None:
        """When the vehicle was last seen going disarmed at or after ``t_ns``, if it is
        disarmed now."""
        if self._armed is not False:
            return None
        changes = [t for t, armed in self.armed_changes if not armed]
        return max(changes[-1], t_ns) if changes else t_ns

    def run(self) -> None:
        while not self.stop_event.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            now = time.time_ns()
            for msg in self.mav.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "STATUSTEXT":
                    self.statustext.append((now, msg.text))
                elif kind == "HEARTBEAT" and msg.get_srcSystem() == 1:
                    armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                    if armed != self._armed:
                        self.armed_changes.append((now, armed))
                        self._armed = armed

    def close(self) -> None:
        self.stop_event.set()
        self.join(2)
        self.sock.close()


def commands_tap(deliveries: list[float]):
    """Proxy tap: the monotonic time each MANUAL_CONTROL was delivered to the vehicle."""

    def tap(kind: str, flow: int, direction: str, data: bytes, at: float) -> None:
        if kind != "udp" or direction != REVERSE or len(data) < 10:
            return
        if data[0] == 0xFD:
            msg_id = data[7] | data[8] << 8 | data[9] << 16
        elif data[0] == 0xFE:
            msg_id = data[5]
        else:
            return
        if msg_id == MANUAL_CONTROL_ID:
            deliveries.append(at)

    return tap


def unattended_thrust_s(thrusters: list[tuple[float, dict]], deliveries: list[float]) -> float:
    """Longest stretch of non-neutral commanded thrust while the newest MANUAL_CONTROL to
    reach the vehicle was more than one control period old (monotonic times)."""
    longest, since = 0.0, None
    j, last = 0, None
    for t, sample in thrusters:
        while j < len(deliveries) and deliveries[j] <= t:
            last = deliveries[j]
            j += 1
        thrusting = bool(sample.get("surge_cmd") or sample.get("yaw_cmd"))
        stale = last is None or t - last > PERIOD_S * 1.5
        if thrusting and stale:
            start = last if last is not None else t
            since = start if since is None else since
            longest = max(longest, t - since)
        else:
            since = None
    return longest


def run_setting(name: str, mav_imp: Impairment, zenoh_imp: Impairment, args,
                work: Path) -> dict:
    agent_udp = free_port(socket.SOCK_DGRAM)
    emulator_tcp = free_port()
    watch_port = free_port(socket.SOCK_DGRAM)
    log = work / f"{name}.mcap"
    deliveries: list[float] = []
    thrusters: list[tuple[float, dict]] = []
    lock = threading.Lock()

    def on_thrusters(sample) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with lock:
            thrusters.append((time.monotonic(), data))

    watch = VehicleWatch(watch_port)
    watch.start()
    lockstep = args.clock == "lockstep"
    started = time.monotonic()
    agent_rc = None
    try:
        with ProxyThread(udp=[(("127.0.0.1", 0), ("127.0.0.1", agent_udp))],
                         forward=mav_imp, reverse=mav_imp, seed=args.seed,
                         tap=commands_tap(deliveries)) as mav_proxy, \
                ProxyThread(tcp=[(("127.0.0.1", 0), ("127.0.0.1", emulator_tcp))],
                            forward=zenoh_imp, reverse=zenoh_imp, seed=args.seed) as z_proxy, \
                Children() as children:
            emulator = children.named("emulator", [
                "-m", "firmware_emulator", "--seed", str(args.seed),
                *(["--lockstep"] if lockstep else []),
                "--mavlink", f"udpout:127.0.0.1:{mav_proxy.udp_ports[0]}",
                "--mavlink", f"udpout:127.0.0.1:{watch_port}",
                "-l", f"tcp/127.0.0.1:{emulator_tcp}", "--zenoh-cfg", NO_SHM],
                work / f"{name}-emulator.log")
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps("peer"))
            conf.insert_json5("connect/endpoints",
                              json.dumps([f"tcp/127.0.0.1:{emulator_tcp}"]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            with zenoh.open(conf) as session:
                sub = session.declare_subscriber(VehicleKeys().thrusters, on_thrusters)
                agent = children.named("agent", [
                    "-m", "garbi_hil.agent.cli", "--policy", args.policy,
                    "--link", f"udp:127.0.0.1:{agent_udp}",
                    "--zenoh", f"tcp/127.0.0.1:{z_proxy.tcp_ports[0]}",
                    "--clock", args.clock, "--episodes", str(args.episodes),
                    "--duration", str(args.cap), "--seed", str(args.seed),
                    "--log", str(log), "--connect-timeout", "30"],
                    work / f"{name}-agent.log")
                agent_rc = agent.wait(args.cap + 90)
                if emulator.poll() is not None:
                    raise RuntimeError(f"emulator exited: {emulator.tail()}")
                # Is the vehicle left disarmed, and how soon? Watch it a while longer.
                exit_ns = time.time_ns()
                watch.exit_ns = exit_ns
                end = time.monotonic() + FS_GCS_TIMEOUT_S + 2.0
                while watch.disarmed_since(exit_ns) is None and time.monotonic() < end:
                    time.sleep(0.05)
                disarmed_ns = watch.disarmed_since(exit_ns)
                texts = [text for t, text in watch.statustext if t >= exit_ns]
                after_exit = {"disarmed_after_s": None if disarmed_ns is None
                              else round((disarmed_ns - exit_ns) / 1e9, 2),
                              "by": None if disarmed_ns is None else
                              "GCS failsafe" if any("GCS failsafe" in t for t in texts)
                              else "agent", "statustext": texts}
                sub.undeclare()
            if agent_rc is None:
                raise RuntimeError(f"agent did not finish: {agent.tail()}")
            proxy_stats = mav_proxy.stats()["flows"] + z_proxy.stats()["flows"]
    finally:
        watch.close()
    wall = time.monotonic() - started
    result = analyse(name, mav_imp, zenoh_imp, log, agent_rc, wall, proxy_stats, watch,
                     thrusters, deliveries, lockstep)
    result["after_agent_exit"] = after_exit
    return result


def analyse(name, mav_imp, zenoh_imp, log_path, agent_rc, wall, proxy_stats, watch,
            thrusters, deliveries, lockstep) -> dict:
    dive = read_dive_log(log_path)
    episodes = dive.data(topics.EPISODE)
    ends = [e for e in episodes if e["event"] == topics.EPISODE_END]
    aborted = [e for e in episodes if e["event"] == topics.EPISODE_ABORTED]
    successes = [e for e in ends if e["success"]]
    link_events: dict[str, int] = {}
    for e in dive.data(topics.LINK):
        link_events[e["event"]] = link_events.get(e["event"], 0) + 1
    ages = [x["capture_to_command_ms"] for x in dive.data(topics.LATENCY)]
    vehicle_texts: dict[str, int] = {}
    for t, text in watch.statustext:
        if watch.exit_ns is None or t < watch.exit_ns:  # during the dive
            vehicle_texts[text] = vehicle_texts.get(text, 0) + 1
    failsafe = {t: n for t, n in vehicle_texts.items()
                if "failsafe" in t.lower() or "manual control" in t.lower()}
    agent_texts = len(dive.data(topics.mavlink_in("STATUSTEXT")))
    summary = dive.metadata.get(topics.SUMMARY_METADATA, {}).get("stop_reason")
    frame_bytes = sum(len(f.data) for f in dive.data(topics.CAMERA_IMAGE))
    udp, tcp = proxy_stats
    result = {
        "setting": name, "mavlink_impairment": mav_imp.to_dict(),
        "zenoh_impairment": zenoh_imp.to_dict(),
        "description": (mav_imp.describe() if mav_imp == zenoh_imp else
                        f"MAVLink {mav_imp.describe()}; Zenoh {zenoh_imp.describe()}"),
        "agent_rc": agent_rc, "stop_reason": summary, "wall_s": round(wall, 1),
        "episodes": len(ends), "successes": len(successes),
        "success_rate": len(successes) / len(ends) if ends else None,
        "success_rate_wilson95": list(wilson_interval(len(successes), len(ends))) if ends
        else None,
        "mean_return": statistics.mean(e["return"] for e in ends) if ends else None,
        "mean_steps": statistics.mean(e["steps"] for e in ends) if ends else None,
        "mean_steps_success": (statistics.mean(e["steps"] for e in successes)
                               if successes else None),
        "timeouts": len(ends) - len(successes), "aborted": len(aborted),
        "steps": len(dive.data(topics.REWARD)),
        "commands_sent": len(dive.data(topics.COMMAND)),
        "vehicle_steps": max((int(x.get("step", 0)) for x in dive.data(topics.SIM_STATE)),
                             default=None),
        "episode_outcomes": [[e["steps"], e["return"], e["success"]] for e in ends],
        "frame_age_ms_median": statistics.median(ages) if ages else None,
        "frame_age_ms_p95": (statistics.quantiles(ages, n=20)[-1] if len(ages) > 1 else None),
        "frame_age_ms_max": max(ages) if ages else None,
        "commands_on_stale_frames": sum(1 for a in ages if a > STALE_FRAME_MS),
        "stale_frame_ms": STALE_FRAME_MS,
        "link_events": link_events,
        "vehicle_lost": link_events.get("vehicle_lost", 0),
        "reconnects": link_events.get("reconnected", 0),
        "disarmed_by_vehicle": link_events.get("disarmed_by_vehicle", 0),
        "marker_timeouts": link_events.get("marker_timeout", 0),
        "vehicle_statustext": vehicle_texts, "failsafe_statustext": failsafe,
        "failsafe_count": sum(failsafe.values()),
        "statustext_reaching_agent": agent_texts,
        "disarms_seen_by_watch": sum(1 for _, armed in watch.armed_changes if not armed),
        "agent_disarm_acked": link_events.get("disarmed", 0) > 0,
        "unattended_thrust_s": None if lockstep else round(
            unattended_thrust_s(thrusters, deliveries), 3),
        "unattended_thrust_bound_s": FS_PILOT_TIMEOUT_S + 2 * PERIOD_S,
        "commands_delivered": len(deliveries),
        "frame_bytes_logged": frame_bytes,
        "proxy": {kind: {k: flow[k] for k in ("forward", "reverse", "sessions",
                                                "connect_failures")}
                  for kind, flow in (("udp", udp), ("tcp", tcp))},
    }
    return result


def fmt(value, spec: str = "") -> str:
    if value is None:
        return "-"
    return format(value, spec) if spec else str(value)


def table(results: list[dict], clock: str) -> str:
    head = ("| setting | link (each way) | episodes | success | mean return | mean steps | "
            "frame age p50 / p95 / max [ms] | commands on frames > 1 s old | "
            "vehicle_lost / reconnects / aborted | "
            "failsafe STATUSTEXT (vehicle) | unattended thrust [s] | disarmed after exit [s] |")
    rows = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in results:
        fs = "; ".join(f"{n}× {t}" for t, n in sorted(r["failsafe_statustext"].items())) or "none"
        rows.append(
            f"| {r['setting']} | {r['description']} | {r['episodes']} | "
            f"{r['successes']}/{r['episodes']} | {fmt(r['mean_return'], '.1f')} | "
            f"{fmt(r['mean_steps'], '.1f')} | {fmt(r['frame_age_ms_median'], '.0f')} / "
            f"{fmt(r['frame_age_ms_p95'], '.0f')} / {fmt(r['frame_age_ms_max'], '.0f')} | "
            f"{r['commands_on_stale_frames']} | {r['vehicle_lost']} / {r['reconnects']} / "
            f"{r['aborted']} | {fs} | "
            f"{fmt(r['unattended_thrust_s'], '.2f') if clock == 'realtime' else 'n/a'} | "
            f"{fmt(r['after_agent_exit']['disarmed_after_s'], '.1f')} "
            f"({r['after_agent_exit']['by'] or 'still armed'}) |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", default=DEFAULT_SETTINGS,
                    help=f"comma-separated, from: {', '.join(SETTINGS)}; 'outages' means "
                         f"{OUTAGE_SETTINGS}, 'all' every one [{DEFAULT_SETTINGS}]")
    ap.add_argument("--episodes", type=int, default=15, help="episodes per setting [15]")
    ap.add_argument("--cap", type=float, default=45.0,
                    help="at most this many seconds of dive per setting [45]")
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                    help="emulator and agent clock [realtime]")
    ap.add_argument("--policy", default=str(shipped_policy_path()),
                    help="policy file [the shipped policy]")
    ap.add_argument("--seed", type=int, default=1,
                    help="emulator, agent and proxy seed; episode k resets with seed + k [1]")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--keep", type=Path, help="keep logs here (default: a temporary folder)")
    args = ap.parse_args(argv)
    spec = {"all": ",".join(SETTINGS), "outages": OUTAGE_SETTINGS}.get(args.settings,
                                                                        args.settings)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        ap.error(f"unknown settings {unknown}; known: {', '.join(SETTINGS)}")
    command = [sys.executable, *sys.argv] if argv is None else ["bench/impaired_link.py", *argv]
    undo = terminate_on_sigterm()
    results = []
    started_utc = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load_before = os.getloadavg()
    try:
        with tempfile.TemporaryDirectory(prefix="garbi-impaired-") as tmp:
            work = args.keep or Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            for name in names:
                mav_imp, zenoh_imp = SETTINGS[name]
                print(f"impaired_link: {name}: MAVLink {mav_imp.describe()}; Zenoh "
                      f"{zenoh_imp.describe()} ...", flush=True)
                r = run_setting(name, mav_imp, zenoh_imp, args, work)
                results.append(r)
                print(f"impaired_link: {name}: {r['successes']}/{r['episodes']} successes, "
                      f"{r['vehicle_lost']} vehicle_lost, {r['failsafe_count']} failsafe "
                      f"messages, {r['wall_s']} s", flush=True)
    finally:
        undo()
    # In lockstep a link that only delays and loses must not change any episode.
    base = next((r for r in results if r["setting"] == "perfect"), None)
    for r in results:
        if base is not None:
            pairs = list(zip(base["episode_outcomes"], r["episode_outcomes"], strict=False))
            r["episodes_identical_to_perfect"] = [sum(a == b for a, b in pairs), len(pairs)]
    print()
    print(table(results, args.clock))
    if args.json:
        out = {"bench": "impaired_link", "command": command, "code_version": code_version(),
               "environment": environment(), "started_utc": started_utc,
               "load_average_before": [round(x, 2) for x in load_before],
               "config": {"settings": {n: {"mavlink": SETTINGS[n][0].to_dict(),
                                           "zenoh": SETTINGS[n][1].to_dict()} for n in names},
                          "episodes": args.episodes, "cap_s": args.cap, "clock": args.clock,
                          "policy": os.path.relpath(args.policy), "seed": args.seed,
                          "both_directions": True, "zenoh_shared_memory": False},
               "results": results}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
