"""Soak: a real-time dive under attack, with the vehicle killed and restarted.

The emulator (real time) and the agent run on loopback for ``--duration`` seconds. A third
party on the same machine, all the while:

* sends garbage and mutated datagrams to the agent's MAVLink port and to a second MAVLink
  endpoint of the emulator (``udpin:``, where a ground-station radio would be);
* floods that endpoint with PARAM_SET from another system id (rendering parameters, which
  used to stall the loop, and an unstable SIM_YAW_INERTIA, which used to kill it);
* publishes hostile Zenoh samples on the vehicle's keys (bad attachments, junk JPEGs,
  out-of-range times, wrong-shape markers) from a third Zenoh peer;
* SIGKILLs the emulator every ``--restart-every`` seconds and starts a new one on the same
  ports, and freezes the agent (SIGSTOP / SIGCONT) for ``--freeze`` seconds once (at
  mid-dive unless ``--freeze-at`` says otherwise).

The freeze is longer than FS_PILOT_TIMEOUT (3 s) and shorter than FS_GCS_TIMEOUT (5 s) less
one heartbeat period (1 s): the pilot-input failsafe holds the thrusters neutral, and the
dive must survive it (the agent
ends the dive after any disarm it did not ask for: "the pilot comes first"). A freeze past
FS_GCS_TIMEOUT disarms the vehicle by design. ``--long-freeze`` adds one (at three
quarters of the dive unless ``--long-freeze-at``) and runs the agent with
``--rearm-after-failsafe``: the agent must put that disarm down to the GCS failsafe (it may
never see the failsafe's STATUSTEXT: its socket overflows while it is frozen), re-arm, and
dive on to the end.

An observer (a fourth Zenoh peer) records the emulator's ``thrusters`` and ``sim/state``.
At the end it prints, and writes as JSON:

* crashes: agent and emulator exits that the soak did not cause (target 0);
* missed control deadlines: commands more than 1.5 control periods after the previous one,
  outside the restart gaps and the freeze;
* the longest time the thrusters were not neutral while no command had come from the agent
  (target: at most FS_PILOT_TIMEOUT plus one control period);
* ground-truth messages the agent's log lost outside the restart gaps (target 0);
* RSS of the agent and of each emulator, first and last sample;
* whether the dive survived to ``--duration``, and every disarm the agent did not ask for,
  by cause, with the freeze it followed.

    .venv/bin/python -m studies.reliability.soak --duration 600 --json docs/results/soak.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import zenoh  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from firmware_emulator.failsafe import FailsafeConfig  # noqa: E402
from garbi_hil.agent.pump import GCS_HEARTBEAT_S  # noqa: E402
from garbi_hil.contract import log_topics as topics  # noqa: E402
from garbi_hil.contract.zenoh_keys import VehicleKeys  # noqa: E402
from garbi_hil.io.provenance import code_version, environment, write_result  # noqa: E402
from garbi_hil.review.reader import read_log  # noqa: E402
from garbi_hil.rig.loopback import Children, LoopbackLink, free_port  # noqa: E402

PERIOD_S = 0.1
FS_PILOT_TIMEOUT_S = FailsafeConfig().pilot_timeout_s
"""The emulator's default FS_PILOT_TIMEOUT (docs/interfaces.md; ArduSub's 3 s)."""
FS_GCS_TIMEOUT_S = FailsafeConfig().gcs_timeout_s
"""The emulator's default FS_GCS_TIMEOUT (ArduSub's 5 s): a longer freeze disarms."""
SAFE_FREEZE_S = FS_GCS_TIMEOUT_S - GCS_HEARTBEAT_S
"""A freeze the dive survives is shorter than this: the vehicle counts FS_GCS_TIMEOUT from
the agent's last heartbeat, up to one heartbeat period before the freeze began (a 4 s
freeze disarmed the vehicle: docs/reliability.md)."""
DIVE_SURVIVED = "duration reached"
"""The agent's stop reason when the dive ran to ``--duration``."""
GAP_BEFORE_S, GAP_AFTER_S = 1.0, 8.0
"""Around each restart (and the freeze) the link is down by design: excluded from the
deadline and lost-message counts."""
RSS_WARM_UP_S = 20.0
"""RSS growth is counted from this long after a process starts (imports, first frames)."""


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class Attacker(threading.Thread):
    """Garbage datagrams and a PARAM_SET flood, at a bounded rate, until stopped."""

    def __init__(self, agent_port: int, radio_port: int, rate_hz: float, seed: int):
        super().__init__(daemon=True, name="attacker")
        self.targets = [("127.0.0.1", agent_port), ("127.0.0.1", radio_port)]
        self.radio = ("127.0.0.1", radio_port)
        self.rate_hz = rate_hz
        self.rng = random.Random(seed)
        self.stop_event = threading.Event()
        self.sent = {"garbage": 0, "mutated": 0, "param_set": 0}
        self.mav = mavlink2.MAVLink(None, srcSystem=77, srcComponent=1)

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        names = [b"CAM_NOISE", b"CAM_BLUR", b"CAM_TURBIDITY", b"CAM_LIGHT",
                 b"SIM_YAW_INERTIA", b"SYSID_MYGCS"]
        good = self.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(self.mav)
        try:
            while not self.stop_event.wait(1.0 / self.rate_hz):
                r = self.rng.random()
                try:
                    if r < 0.4:
                        data = self.rng.randbytes(self.rng.randint(1, 300))
                        sock.sendto(data, self.rng.choice(self.targets))
                        self.sent["garbage"] += 1
                    elif r < 0.7:
                        data = bytearray(good)
                        for _ in range(self.rng.randint(1, 4)):
                            data[self.rng.randrange(len(data))] = self.rng.randrange(256)
                        sock.sendto(bytes(data), self.rng.choice(self.targets))
                        self.sent["mutated"] += 1
                    else:
                        name = self.rng.choice(names)
                        value = {b"SIM_YAW_INERTIA": 0.1, b"SYSID_MYGCS": 77.0}.get(
                            name, self.rng.uniform(0.0, 2.0))
                        msg = self.mav.param_set_encode(1, 1, name, value, 9)
                        sock.sendto(msg.pack(self.mav), self.radio)
                        self.sent["param_set"] += 1
                except OSError:
                    pass
        finally:
            sock.close()


def hostile_samples(rng: random.Random) -> tuple[bytes, bytes | None]:
    """(payload, attachment) of one hostile camera/image sample."""
    attachments = [b"", b"[1,2]", b"42", b"null", b"[" * 5000,
                   json.dumps({"seq": "1", "sim_time_s": 0, "wall_time_ns": 0,
                               "reset_count": 0, "width": 320, "height": 240}).encode(),
                   json.dumps({"seq": 10**9, "sim_time_s": 1e300, "wall_time_ns": 1e30,
                               "reset_count": 0, "width": 320, "height": 240}).encode(),
                   json.dumps({"seq": 5, "sim_time_s": -1e12, "wall_time_ns": 1,
                               "reset_count": 0, "width": 1, "height": 1}).encode()]
    payloads = [b"", b"\xff\xd8\xff\xd9", rng.randbytes(200), b"\xff\xd8" + rng.randbytes(64)]
    return rng.choice(payloads), rng.choice(attachments)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of dive [600]")
    ap.add_argument("--restart-every", type=float, default=120.0,
                    help="SIGKILL and restart the emulator this often [120 s]")
    ap.add_argument("--freeze", type=float, default=3.5,
                    help="freeze the agent once for this long, at mid-dive: longer than "
                    f"FS_PILOT_TIMEOUT ({FS_PILOT_TIMEOUT_S:g} s), shorter than FS_GCS_TIMEOUT "
                    f"less one heartbeat period ({SAFE_FREEZE_S:g} s), so the dive must "
                    "survive it [3.5 s]; 0: never")
    ap.add_argument("--long-freeze", type=float, default=0.0,
                    help="also freeze the agent once for this long (more than FS_GCS_TIMEOUT), "
                    "at three quarters of the dive, with --rearm-after-failsafe: the GCS "
                    "failsafe disarms, the agent re-arms [0: never]")
    ap.add_argument("--freeze-at", type=float, default=0.5, metavar="FRACTION",
                    help="when the freeze comes, as a fraction of --duration [0.5]")
    ap.add_argument("--long-freeze-at", type=float, default=0.75, metavar="FRACTION",
                    help="when the long freeze comes, as a fraction of --duration [0.75]")
    ap.add_argument("--attack-hz", type=float, default=200.0,
                    help="datagrams per second from the attacker [200]")
    ap.add_argument("--zenoh-attack-hz", type=float, default=20.0,
                    help="hostile Zenoh samples per second [20]")
    ap.add_argument("--policy", default=None, help="policy file [the shipped policy]")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the logs in this folder (default: a temporary one)")
    args = ap.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    if args.freeze >= SAFE_FREEZE_S:
        ap.error(f"--freeze {args.freeze:g} is not shorter than FS_GCS_TIMEOUT less one "
                 f"heartbeat period ({SAFE_FREEZE_S:g} s): the GCS failsafe could end the "
                 "dive; use --long-freeze for that")
    for name in ("freeze_at", "long_freeze_at"):
        if not 0.0 <= getattr(args, name) < 1.0:
            ap.error(f"--{name.replace('_', '-')} must be in [0, 1)")
    if 0 < args.long_freeze <= FS_GCS_TIMEOUT_S:
        ap.error(f"--long-freeze {args.long_freeze:g} is not longer than FS_GCS_TIMEOUT "
                 f"({FS_GCS_TIMEOUT_S:g} s)")

    work = args.keep or Path(tempfile.mkdtemp(prefix="garbi-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    link = LoopbackLink()
    radio = free_port(socket.SOCK_DGRAM)
    keys = VehicleKeys()
    emulator_args = ["--mavlink", f"udpin:127.0.0.1:{radio}",
                     "--seed", str(args.seed)]
    agent_log = work / "soak.mcap"
    agent_args = ["--log", str(agent_log), "--duration", str(args.duration),
                  "--seed", str(args.seed), "--clock", "realtime", "--connect-timeout", "30"]
    if args.policy:
        agent_args += ["--policy", args.policy]
    if args.long_freeze:
        agent_args.append("--rearm-after-failsafe")

    observed: list[tuple[int, str, dict]] = []
    observed_lock = threading.Lock()

    def observe(kind: str):
        def callback(sample) -> None:
            try:
                data = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            with observed_lock:
                observed.append((time.time_ns(), kind, data))
        return callback

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{link.tcp}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    rss: dict[str, list[tuple[float, int]]] = {"agent": []}
    crashes: list[str] = []
    restarts: list[int] = []
    freezes: list[tuple[int, int]] = []
    attacker = Attacker(link.udp, radio, args.attack_hz, args.seed)
    hostile_sent = 0
    rng = random.Random(args.seed + 1)
    started = time.monotonic()
    with Children() as children, zenoh.open(conf) as session:
        subs = [session.declare_subscriber(keys.thrusters, observe("thrusters")),
                session.declare_subscriber(keys.state, observe("state"))]
        emulators = [children.emulator(link, *emulator_args, log=work / "emulator-0.log")]
        agent = children.agent(link, *agent_args, log=work / "agent.log")
        publisher = session.declare_publisher(keys.image)
        attacker.start()
        next_restart = started + args.restart_every
        # (when, how long) of each freeze still to come
        planned = sorted([(started + args.duration * args.freeze_at, args.freeze)]
                         * (args.freeze > 0)
                         + [(started + args.duration * args.long_freeze_at, args.long_freeze)]
                         * (args.long_freeze > 0))
        next_hostile = started
        next_rss = started
        while agent.poll() is None and time.monotonic() - started < args.duration + 60:
            now = time.monotonic()
            current = emulators[-1]
            if current.poll() is not None:
                crashes.append(f"emulator {len(emulators) - 1} exited by itself with "
                               f"{current.poll()}: {current.tail(3)}")
                emulators.append(children.emulator(
                    link, *emulator_args, log=work / f"emulator-{len(emulators)}.log"))
            if now >= next_restart and now - started < args.duration - 10:
                os.kill(current.pid, signal.SIGKILL)
                current.wait(5.0)
                restarts.append(time.time_ns())
                emulators.append(children.emulator(
                    link, *emulator_args, log=work / f"emulator-{len(emulators)}.log"))
                next_restart += args.restart_every
            if planned and now >= planned[0][0]:
                t0 = time.time_ns()
                os.kill(agent.pid, signal.SIGSTOP)
                time.sleep(planned.pop(0)[1])
                os.kill(agent.pid, signal.SIGCONT)
                freezes.append((t0, time.time_ns()))
            if args.zenoh_attack_hz > 0 and now >= next_hostile:
                payload, attachment = hostile_samples(rng)
                try:
                    publisher.put(payload, attachment=attachment)
                    hostile_sent += 1
                except Exception:  # noqa: BLE001 - the soak goes on whatever Zenoh says
                    pass
                next_hostile += 1.0 / args.zenoh_attack_hz
            if now >= next_rss:
                for name, child in (("agent", agent), (f"emulator-{len(emulators) - 1}",
                                                       emulators[-1])):
                    kb = rss_kb(child.pid)
                    if kb is not None:
                        rss.setdefault(name, []).append((round(now - started, 1), kb))
                next_rss += 10.0
            time.sleep(0.01)
        attacker.stop_event.set()
        attacker.join(2.0)
        agent_rc = agent.wait(30.0)
        if agent_rc is None:
            crashes.append("agent did not stop after --duration")
        elif agent_rc != 0:
            crashes.append(f"agent exited with {agent_rc}: {agent.tail(3)}")
        if emulators[-1].poll() is not None:
            crashes.append(f"last emulator exited by itself with {emulators[-1].poll()}")
        for sub in subs:
            sub.undeclare()
    wall = time.monotonic() - started
    result = analyse(agent_log, observed, restarts, freezes)
    result.update({
        "command": "python -m studies.reliability.soak " + " ".join(argv), "argv": argv,
        "code_version": code_version(), "environment": environment(),
        "duration_s": args.duration, "wall_s": round(wall, 1),
        "restarts": len(restarts), "freezes": len(freezes), "crashes": crashes,
        "attack": {**attacker.sent, "zenoh_hostile": hostile_sent},
        "rss_kb": {name: {"first_after_warm_up": warm[0][1], "last": v[-1][1],
                          "at_s": [warm[0][0], v[-1][0]], "samples": len(v), "series": v}
                   for name, v in rss.items() if v
                   for warm in [[x for x in v if x[0] >= v[0][0] + RSS_WARM_UP_S] or v[-1:]]},
        "work_dir": str(work),
    })
    print(json.dumps(result, indent=2))
    if args.json:
        rss_agent = result["rss_kb"].get("agent", {})
        figures = [
            {"figure": f"soak ({args.duration:g} s real time, {len(restarts)} emulator "
             f"restarts, agent frozen {len(freezes)}x): crashes", "value": str(len(crashes)),
             "target": "0"},
            {"figure": f"soak: the dive survived (a {args.freeze:g} s freeze"
             + (f"; a {args.long_freeze:g} s one > FS_GCS_TIMEOUT, re-armed"
                if args.long_freeze else "")
             + ")", "value": f"{result['dive_survived']} ({result['stop_reason']})",
             "target": "True"},
            {"figure": "soak: disarms the agent did not ask for (cause, freeze it followed)",
             "value": ", ".join(f"{d['cause']} after freeze {d['freeze']}"
                                + (" (re-armed)" if d["rearmed"] else "")
                                for d in result["disarms"]) or "none",
             "target": "a failsafe after the long freeze only" if args.long_freeze
             else "none"},
            {"figure": "soak: missed control deadlines (outside restarts and the freeze)",
             "value": f"{result['missed_deadlines']} of {result['commands']} commands",
             "target": ""},
            {"figure": "soak: longest thrust with no command from the agent",
             "value": f"{result['longest_unattended_thrust_s']:.2f} s",
             "target": f"<= FS_PILOT_TIMEOUT + one period = "
             f"{result['unattended_thrust_limit_s']:.1f} s"},
            {"figure": "soak: ground-truth messages missing from the dive log (outside gaps)",
             "value": f"{result['ground_truth_lost']} of {result['ground_truth_expected']}",
             "target": "0"},
            {"figure": f"soak: agent RSS {RSS_WARM_UP_S:g} s in / at the end",
             "value": f"{rss_agent.get('first_after_warm_up', 0) / 1024:.0f} / "
             f"{rss_agent.get('last', 0) / 1024:.0f} MiB", "target": ""}]
        write_result(args.json, "soak", argv, result, figures, indent=2,
                     module="studies.reliability.soak")
    return 0 if not crashes else 1


def _excluded(t_ns: int, restarts: list[int], freezes: list[tuple[int, int]]) -> bool:
    for r in restarts:
        if r - GAP_BEFORE_S * 1e9 <= t_ns <= r + GAP_AFTER_S * 1e9:
            return True
    for a, b in freezes:
        if a - GAP_BEFORE_S * 1e9 <= t_ns <= b + GAP_AFTER_S * 1e9:
            return True
    return False


def _detail(event: dict) -> dict:
    try:
        detail = json.loads(event.get("detail") or "{}")
    except (TypeError, ValueError):
        return {}
    return detail if isinstance(detail, dict) else {}


def disarms(log, freezes: list[tuple[int, int]]) -> list[dict]:
    """Every disarm the agent did not ask for: its cause as the agent saw it, the freeze it
    followed (index, seconds after its end; None: none before it), and whether the agent
    armed the vehicle again afterwards."""
    link = [(m.log_time_ns, m.data["event"], _detail(m.data)) for m in log.on(topics.LINK)
            if isinstance(m.data, dict) and "event" in m.data]
    out = []
    for i, (t_ns, event, detail) in enumerate(link):
        if event not in ("disarmed_by_failsafe", "disarmed_by_pilot"):
            continue
        before = [k for k, (a, _b) in enumerate(freezes) if a <= t_ns]
        k = before[-1] if before else None
        out.append({"cause": event.removeprefix("disarmed_by_"),
                    "why": detail.get("why") or detail.get("statustext"),
                    "freeze": k,
                    "s_after_freeze": None if k is None
                    else round((t_ns - freezes[k][1]) / 1e9, 2),
                    "rearmed": any(e == "armed" and d.get("accepted") is True
                                   for _t, e, d in link[i + 1:])})
    return out


def analyse(agent_log: Path, observed: list[tuple[int, str, dict]], restarts: list[int],
            freezes: list[tuple[int, int]]) -> dict:
    log = read_log(agent_log, [topics.COMMAND, topics.SIM_STATE, topics.LINK,
                               topics.mavlink_out("MANUAL_CONTROL")])
    sent = sorted(m.log_time_ns for m in log.on(topics.mavlink_out("MANUAL_CONTROL")))
    # deadlines: a real-time agent commands every control period
    missed, worst = 0, 0.0
    for a, b in zip(sent, sent[1:], strict=False):
        gap = (b - a) / 1e9
        if gap > 1.5 * PERIOD_S and not _excluded(a, restarts, freezes):
            missed += 1
            worst = max(worst, gap)
    # thrust with nobody commanding: time since the agent's last command
    import bisect
    unattended = 0.0
    for t_ns, kind, data in observed:
        if kind != "thrusters" or not isinstance(data, dict):
            continue
        if data.get("surge_cmd", 0.0) == 0.0 and data.get("yaw_cmd", 0.0) == 0.0:
            continue
        i = bisect.bisect_right(sent, t_ns)
        last = sent[i - 1] if i else None
        if last is not None:
            unattended = max(unattended, (t_ns - last) / 1e9)
    # ground truth the agent's log should hold, outside the gaps
    logged = {(d.get("step"), d.get("wall_time_ns")) for d in log.data(topics.SIM_STATE)
              if isinstance(d, dict)}
    # the agent logs from its first command to its exit; the observer runs longer
    first, last = (sent[0], sent[-1]) if sent else (0, 0)
    expected = [(d.get("step"), d.get("wall_time_ns")) for t, kind, d in observed
                if kind == "state" and isinstance(d, dict) and first <= t <= last
                and not _excluded(t, restarts, freezes)]
    lost = sum(1 for key in expected if key not in logged)
    events: dict[str, int] = {}
    for e in log.data(topics.LINK):
        if isinstance(e, dict):
            events[str(e.get("event"))] = events.get(str(e.get("event")), 0) + 1
    stop_reason = log.metadata.get(topics.SUMMARY_METADATA, {}).get("stop_reason")
    return {"commands": len(sent), "missed_deadlines": missed,
            "stop_reason": stop_reason, "dive_survived": stop_reason == DIVE_SURVIVED,
            "disarms": disarms(log, freezes),
            "worst_command_gap_s": round(worst, 3),
            "longest_unattended_thrust_s": round(unattended, 3),
            "unattended_thrust_limit_s": FS_PILOT_TIMEOUT_S + PERIOD_S,
            "ground_truth_expected": len(expected), "ground_truth_lost": lost,
            "log_complete": log.report.complete, "link_events": events}


if __name__ == "__main__":
    sys.exit(main())
