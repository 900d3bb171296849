"""The adversary's soak, bounded: the agent's memory over emulator restarts, and its log
records against its steps.

One agent dives on loopback (shipped policy, real time unless ``--clock lockstep``) while
the emulator is SIGKILLed and started again ``--restarts`` times, as a vehicle whose link
flaps all day. After each reconnect (and the first connect), once the new vehicle has been
up ``--settle`` seconds, the bench samples the agent's RSS and counts its ``/dev/shm``
mappings (``/proc/<pid>/maps``). At the end it reads the agent's dive log back and sets its
records against the steps it took: a log that keeps to a bounded number of records per step
is one that a long dive cannot fill with junk.

It runs the whole thing once per ``--shm`` setting, side by side in one run: ``default``
(the agent as shipped), ``on`` (the agent with ``transport/shared_memory/enabled:true``)
and ``off``. The emulator keeps Zenoh's default in every run.

    .venv/bin/python bench/soak_restarts.py                      # 5 restarts, both ways
    GARBI_SOAK_RESTARTS=30 .venv/bin/python bench/soak_restarts.py \
        --json docs/results/bench/soak-restarts.json

Prints one line per sample and a table; with ``--json`` writes the figures through
``garbi_hil.provenance.write_result``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from garbi_hil.contract import log_topics as topics
from garbi_hil.loopback import Children, LoopbackLink
from garbi_hil.provenance import write_result
from garbi_hil.review.reader import read_log

SHM_KEY = "transport/shared_memory/enabled"
SETTINGS = {"default": [], "on": ["--zenoh-cfg", f"{SHM_KEY}:true"],
            "off": ["--zenoh-cfg", f"{SHM_KEY}:false"]}
DEFAULT_RESTARTS = int(os.environ.get("GARBI_SOAK_RESTARTS", "5"))


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def shm_mappings(pid: int) -> tuple[int, int]:
    """(mappings, KiB mapped) of ``/dev/shm`` files in the process."""
    count = kib = 0
    try:
        with open(f"/proc/{pid}/maps") as f:
            for line in f:
                parts = line.split(maxsplit=5)
                if len(parts) == 6 and parts[5].startswith("/dev/shm/"):
                    lo, hi = (int(x, 16) for x in parts[0].split("-"))
                    count += 1
                    kib += (hi - lo) // 1024
    except OSError:
        pass
    return count, kib


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def run_one(setting: str, restarts: int, settle_s: float, clock: str, work: Path,
            say=print) -> dict:
    """One agent over ``restarts`` emulator restarts: its samples and its log's counts."""
    link = LoopbackLink()
    log_path = work / f"{setting}.mcap"
    out = work / f"agent-{setting}.log"
    samples: list[dict] = []
    with Children() as children:
        emulator = children.emulator(link, "--seed", "1", *(["--lockstep"] if clock ==
                                                             "lockstep" else []),
                                     log=work / f"emulator-{setting}-0.log")
        agent = children.agent(link, "--seed", "1", "--log", str(log_path), "--clock", clock,
                               "--connect-timeout", "30", *SETTINGS[setting], log=out)

        def said(text: str) -> bool:
            return text in out.read_text(errors="replace") or agent.poll() is not None

        if not wait_for(lambda: said("logging to"), 60) or agent.poll() is not None:
            raise SystemExit(f"agent did not come up ({setting}): {agent.tail(3)}")
        for k in range(restarts + 1):
            if k:
                os.kill(emulator.pid, signal.SIGKILL)
                emulator.wait(5.0)
                emulator = children.emulator(link, "--seed", "1",
                                             *(["--lockstep"] if clock == "lockstep" else []),
                                             log=work / f"emulator-{setting}-{k}.log")
                if not wait_for(lambda k=k: said(f"(reconnect {k})"), 60):
                    raise SystemExit(f"agent did not reconnect ({setting}, restart {k}): "
                                     f"{agent.tail(3)}")
            time.sleep(settle_s)
            if agent.poll() is not None:
                raise SystemExit(f"agent exited ({setting}): {agent.tail(3)}")
            maps, shm_kib = shm_mappings(agent.pid)
            sample = {"restarts": k, "rss_kib": rss_kb(agent.pid), "shm_mappings": maps,
                      "shm_kib": shm_kib}
            samples.append(sample)
            say(f"{setting:>7}: after {k} restarts agent RSS {sample['rss_kib'] / 1024:6.1f} "
                f"MiB, {maps} /dev/shm mappings ({shm_kib / 1024:.1f} MiB)")
        agent.send_signal(signal.SIGINT)
        rc = agent.wait(60.0)
    log = read_log(log_path)
    per_topic: dict[str, int] = {}
    for m in log.messages:
        per_topic[m.topic] = per_topic.get(m.topic, 0) + 1
    summary = {k: json.loads(v) for k, v in
               log.metadata.get(topics.SUMMARY_METADATA, {}).items() if k != "stop_reason"}
    steps = int(summary.get("steps") or 0)
    records = len(log.messages)
    first, last = samples[0]["rss_kib"], samples[-1]["rss_kib"]
    return {"setting": setting, "agent_exit": rc, "samples": samples,
            "rss_growth_kib": last - first,
            "rss_growth_per_restart_kib": round((last - first) / max(1, restarts), 1),
            "shm_mappings_growth": samples[-1]["shm_mappings"] - samples[0]["shm_mappings"],
            "steps": steps, "records": records,
            "records_per_step": round(records / steps, 2) if steps else None,
            "records_by_topic": dict(sorted(per_topic.items())),
            "log_complete": log.report.complete,
            "reconnects": summary.get("reconnects"), "bad_input": summary.get("bad_input")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--restarts", type=int, default=DEFAULT_RESTARTS,
                    help="emulator restarts per setting [GARBI_SOAK_RESTARTS, else 5]")
    ap.add_argument("--settle", type=float, default=4.0,
                    help="seconds each new vehicle is up before the sample [4]")
    ap.add_argument("--shm", default="default,off",
                    help="comma-separated agent settings: default, on, off [default,off]")
    ap.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"))
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the logs in this folder (default: a temporary one)")
    args = ap.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    settings = [s.strip() for s in args.shm.split(",") if s.strip()]
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        ap.error(f"unknown --shm settings {unknown}: use {', '.join(SETTINGS)}")
    work = args.keep or Path(tempfile.mkdtemp(prefix="garbi-soak-restarts-"))
    work.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    runs = [run_one(s, args.restarts, args.settle, args.clock, work) for s in settings]
    print(f"\n{'agent setting':>13} | RSS first / last [MiB] | per restart [MiB] | "
          "/dev/shm maps first / last | steps | log records | per step")
    for r in runs:
        s0, s1 = r["samples"][0], r["samples"][-1]
        print(f"{r['setting']:>13} | {s0['rss_kib'] / 1024:8.1f} / {s1['rss_kib'] / 1024:6.1f}"
              f"      | {r['rss_growth_per_restart_kib'] / 1024:17.1f} | "
              f"{s0['shm_mappings']:14d} / {s1['shm_mappings']:<4d}   | {r['steps']:5d} | "
              f"{r['records']:11d} | {r['records_per_step']}")
    result = {"restarts": args.restarts, "settle_s": args.settle, "clock": args.clock,
              "runs": runs, "wall_s": round(time.monotonic() - started, 1),
              "work_dir": str(work)}
    if args.json:
        figures = []
        for r in runs:
            s0, s1 = r["samples"][0], r["samples"][-1]
            figures += [
                {"figure": f"agent RSS over {args.restarts} emulator restarts "
                 f"(agent Zenoh shared memory: {r['setting']})",
                 "value": f"{s0['rss_kib'] / 1024:.0f} -> {s1['rss_kib'] / 1024:.0f} MiB "
                 f"({r['rss_growth_per_restart_kib'] / 1024:+.1f} MiB per restart)",
                 "target": "flat"},
                {"figure": f"agent /dev/shm mappings after 0 / {args.restarts} restarts "
                 f"({r['setting']})", "value": f"{s0['shm_mappings']} / {s1['shm_mappings']}",
                 "target": "flat"},
                {"figure": f"dive log records per step ({r['setting']})",
                 "value": f"{r['records']} / {r['steps']} = {r['records_per_step']}",
                 "target": ""}]
        write_result(args.json, "soak_restarts", argv, result, figures, indent=2)
    return 0 if all(r["agent_exit"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
