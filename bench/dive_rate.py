"""Dive throughput and log size: the emulator in lockstep (and in real time) plus the agent.

Lockstep: steps per second of wall time with full logging, measured in the agent's own
dive log from the first episode start to the last episode end (start-up excluded), and the
log's size per minute of dive (one step = 0.1 s of dive). Real time (``--realtime S``):
the age of the frame behind each command (capture -> command sent) and the log size per
minute of a real-time dive.

    .venv/bin/python -m bench.dive_rate --episodes 60 --realtime 20
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.episodes import episodes as pair_episodes
from garbi_hil.loopback import Children as Processes
from garbi_hil.loopback import LoopbackLink as Link
from garbi_hil.policy_file import (
    save_policy,
    shipped_policy_path,
)
from garbi_hil.provenance import write_result
from garbi_hil.review.reader import read_dive_log
from garbi_hil.train.evaluate import hand_rule_network


def wait_rusage(proc, timeout: float):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return usage
        time.sleep(0.02)
    raise TimeoutError("process did not finish")


def lockstep(policy: str, episodes: int, seed: int, tmp: Path) -> dict:
    link = Link()
    log = tmp / "lockstep.mcap"
    with Processes() as procs:
        emu = procs.emulator(link, "--lockstep", "--seed", str(seed), log=tmp / "emu.log")
        agent = procs.agent(link, "--policy", policy, "--episodes", str(episodes),
                            "--seed", str(seed), "--log", str(log), log=tmp / "agent.log")
        usage = wait_rusage(agent.proc, 600)
        emu_cpu_before = None
        try:
            with open(f"/proc/{emu.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            tick = os.sysconf("SC_CLK_TCK")
            emu_cpu_before = (int(fields[11]) + int(fields[12])) / tick
        except OSError:
            pass
    d = read_dive_log(log)
    eps = pair_episodes(d)
    t0 = min(e.start_wall_ns for e in eps if e.start_wall_ns is not None)
    t1 = max(e.end_wall_ns for e in eps if e.end_wall_ns is not None)
    steps = len(d.data(topics.COMMAND)) - 1  # the final neutral command is not a step
    wall = (t1 - t0) / 1e9
    dive_min = steps * 0.1 / 60.0
    lat = np.array([x["arrival_to_command_ms"] for x in d.data(topics.LATENCY)])
    ends = [e for e in eps if e.ended]
    return {"mode": "lockstep", "agent_rc": agent.returncode, "episodes": len(ends),
            "successes": sum(e.success for e in ends), "steps": steps,
            "wall_s": wall, "steps_per_s": steps / wall,
            "agent_cpu_s": usage.ru_utime + usage.ru_stime, "emulator_cpu_s": emu_cpu_before,
            "log_bytes": log.stat().st_size, "dive_minutes": dive_min,
            "log_mb_per_dive_minute": log.stat().st_size / 1e6 / dive_min,
            "frames": len(d.data(topics.CAMERA_IMAGE)),
            "arrival_to_command_ms_median": float(np.median(lat)),
            "arrival_to_command_ms_p99": float(np.percentile(lat, 99))}


def realtime(policy: str, seconds: float, seed: int, tmp: Path) -> dict:
    link = Link()
    log = tmp / "realtime.mcap"
    with Processes() as procs:
        procs.emulator(link, "--seed", str(seed), log=tmp / "emu_rt.log")
        agent = procs.agent(link, "--policy", policy, "--duration", str(seconds),
                            "--seed", str(seed), "--log", str(log), log=tmp / "agent_rt.log")
        wait_rusage(agent.proc, seconds + 60)
    d = read_dive_log(log)
    lat = d.data(topics.LATENCY)
    age = np.array([x["capture_to_command_ms"] for x in lat])
    cmds = d.data(topics.COMMAND)
    sent = np.array([c["sent_ns"] for c in cmds[:-1]], dtype=float) / 1e9
    periods = np.diff(sent) * 1e3
    frames = d.data(topics.CAMERA_IMAGE)
    span = (d.messages[-1].log_time_ns - d.messages[0].log_time_ns) / 1e9
    return {"mode": "realtime", "agent_rc": agent.returncode, "steps": len(lat),
            "frame_age_ms_median": float(np.median(age)),
            "frame_age_ms_p99": float(np.percentile(age, 99)),
            "frame_age_ms_max": float(np.max(age)),
            "command_period_ms_median": float(np.median(periods)),
            "command_period_ms_p99": float(np.percentile(periods, 99)),
            "frames": len(frames), "log_span_s": span, "log_bytes": log.stat().st_size,
            "log_mb_per_minute": log.stat().st_size / 1e6 / (span / 60.0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=str(shipped_policy_path()),
                    help="policy file, or 'rule' for docs/task.md's hand-written rule encoded in "
                         "the 4-3-4 net (garbi_hil.train.evaluate.hand_rule_network)")
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--realtime", type=float, default=0.0, metavar="S",
                    help="also run a real-time dive of S seconds (0 = skip)")
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.policy == "rule":
            args.policy = str(save_policy(Path(tmp) / "rule.npz", hand_rule_network()))
        results = [lockstep(args.policy, args.episodes, args.seed, Path(tmp))]
        if args.realtime > 0:
            results.append(realtime(args.policy, args.realtime, args.seed, Path(tmp)))
    for r in results:
        print(json.dumps(r, indent=1))
    if args.json:
        lock = results[0]
        figures = [
            {"figure": "lockstep dive with full logging", "value":
             f"{lock['steps_per_s']:.0f} steps/s ({lock['episodes']} episodes, "
             f"{lock['steps']} steps; agent {1e3 * lock['agent_cpu_s'] / lock['steps']:.1f} ms "
             "CPU per step)", "target": ">= 300 steps/s"},
            {"figure": "dive log size, lockstep", "value":
             f"{lock['log_mb_per_dive_minute']:.1f} MB per minute of dive", "target": ""}]
        if len(results) > 1:
            rt = results[1]
            figures += [
                {"figure": "real-time frame age at command (median / p99 / max)", "value":
                 f"{rt['frame_age_ms_median']:.1f} / {rt['frame_age_ms_p99']:.1f} / "
                 f"{rt['frame_age_ms_max']:.1f} ms", "target": "<= one camera period + "
                 "processing"},
                {"figure": "dive log size, real time", "value":
                 f"{rt['log_mb_per_minute']:.1f} MB per minute", "target": ""}]
        write_result(args.json, "dive_rate", sys.argv[1:], results, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
