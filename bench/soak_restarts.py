"""The adversary's soak, bounded: the agent's memory over emulator restarts, and its log
records against its steps.

One agent dives on loopback (shipped policy, real time unless ``--clock lockstep``) while
the emulator is SIGKILLed and started again ``--restarts`` times, as a vehicle whose link
flaps all day. After each reconnect (and the first connect), once the new vehicle has been
up ``--settle`` seconds, the bench samples the agent's RSS and counts its ``/dev/shm``
mappings (``/proc/<pid>/maps``). At the end it reads the agent's dive log back and sets its
records against the steps it took: a log that keeps to a bounded number of records per step
is one that a long dive cannot fill with junk.

With ``--attack`` (on by default) an adversary is on the vehicle network the whole time: a
third Zenoh peer answers every ``sim/reset`` query with a well-formed reply far ahead
(``reset_count`` 1e9, ``step`` 1e12, the reply that used to stall a lockstep dive for good)
and publishes hostile camera frames and forged ``sim/step`` markers at ``--attack-hz``.

It runs the whole thing once per ``--shm`` setting, side by side in one run: ``default``
(the agent as shipped), ``on`` (the agent with ``transport/shared_memory/enabled:true``,
as it was before issue 16) and ``off``. The emulator keeps Zenoh's default in every run.

    .venv/bin/python -m bench.soak_restarts --shm on,default     # 5 restarts, both ways
    GARBI_SOAK_RESTARTS=30 .venv/bin/python -m bench.soak_restarts \
        --json docs/results/bench/soak-restarts.json

Prints one line per sample and a table; with ``--json`` writes the figures through
``garbi_hil.io.provenance.write_result``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.io.provenance import write_result
from garbi_hil.review.reader import read_log
from garbi_hil.rig.loopback import Children, LoopbackLink
from studies.reliability.soak import hostile_samples, rss_kb

SHM_KEY = "transport/shared_memory/enabled"
SETTINGS = {"default": [], "on": ["--zenoh-cfg", f"{SHM_KEY}:true"],
            "off": ["--zenoh-cfg", f"{SHM_KEY}:false"]}
DEFAULT_RESTARTS = int(os.environ.get("GARBI_SOAK_RESTARTS", "5"))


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


FORGED_RESET = json.dumps({"reset_count": 10**9, "step": 10**12}).encode()
FORGED_MARKERS = [json.dumps({"step": step, "sim_time_s": 1.0, "reset_count": count,
                              "frame_seq": 1}).encode()
                  for step, count in ((10**12, 1), (0, 10**9), (7, 0))]


class Adversary:
    """A third Zenoh peer: forged sim/reset replies, hostile frames and markers."""

    def __init__(self, endpoint: str, rate_hz: float, seed: int):
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("listen/endpoints", json.dumps([]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        keys = VehicleKeys()
        self.sent = {"reset_replies": 0, "frames": 0, "markers": 0}
        self.queryable = self.session.declare_queryable(keys.reset, self._answer)
        self.frames = self.session.declare_publisher(keys.image)
        self.markers = self.session.declare_publisher(keys.step)
        self.rate_hz = rate_hz
        self.rng = random.Random(seed)
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="adversary")
        self.thread.start()

    def _answer(self, query) -> None:  # a Zenoh thread: the reply is all it does
        try:
            query.reply(query.key_expr, FORGED_RESET)
            self.sent["reset_replies"] += 1
        except Exception:  # noqa: BLE001 - the asker may be gone
            pass

    def _run(self) -> None:
        while not self.stop_event.wait(1.0 / self.rate_hz):
            try:
                payload, attachment = hostile_samples(self.rng)
                self.frames.put(payload, attachment=attachment)
                self.sent["frames"] += 1
                self.markers.put(self.rng.choice(FORGED_MARKERS))
                self.sent["markers"] += 1
            except Exception:  # noqa: BLE001 - the soak goes on whatever Zenoh says
                pass

    def __enter__(self) -> Adversary:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.stop_event.set()
        self.thread.join(2.0)
        for entity in (self.queryable, self.frames, self.markers):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        self.session.close()


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def run_one(setting: str, restarts: int, settle_s: float, clock: str, work: Path,
            attack_hz: float, say=print) -> dict:
    """One agent over ``restarts`` emulator restarts: its samples and its log's counts."""
    link = LoopbackLink()
    log_path = work / f"{setting}.mcap"
    out = work / f"agent-{setting}.log"
    samples: list[dict] = []
    adversary = None
    with contextlib.ExitStack() as stack:  # the adversary's session closes first, always
        children = stack.enter_context(Children())
        emulator = children.emulator(link, "--seed", "1", *(["--lockstep"] if clock ==
                                                             "lockstep" else []),
                                     log=work / f"emulator-{setting}-0.log")
        if attack_hz > 0:
            adversary = stack.enter_context(
                Adversary(f"tcp/127.0.0.1:{link.tcp}", attack_hz, 1))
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
            "reconnects": summary.get("reconnects"), "bad_input": summary.get("bad_input"),
            "marker_timeouts": summary.get("marker_timeouts"),
            "attack": adversary.sent if adversary is not None else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--restarts", type=int, default=DEFAULT_RESTARTS,
                    help="emulator restarts per setting [GARBI_SOAK_RESTARTS, else 5]")
    ap.add_argument("--settle", type=float, default=4.0,
                    help="seconds each new vehicle is up before the sample [4]")
    ap.add_argument("--shm", default="on,default",
                    help="comma-separated agent settings: default, on, off [on,default]")
    ap.add_argument("--clock", default="lockstep", choices=("realtime", "lockstep"),
                    help="the dive's clock [lockstep]")
    ap.add_argument("--attack-hz", type=float, default=20.0,
                    help="hostile frames and markers per second from the adversary, which "
                    "also answers every sim/reset with a forged reply; 0: no adversary [20]")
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
    runs = [run_one(s, args.restarts, args.settle, args.clock, work, args.attack_hz)
            for s in settings]
    print(f"\n{'agent setting':>13} | RSS first / last [MiB] | per restart [MiB] | "
          "/dev/shm maps first / last | steps | marker time-outs | log records | per step")
    for r in runs:
        s0, s1 = r["samples"][0], r["samples"][-1]
        print(f"{r['setting']:>13} | {s0['rss_kib'] / 1024:8.1f} / {s1['rss_kib'] / 1024:6.1f}"
              f"      | {r['rss_growth_per_restart_kib'] / 1024:17.1f} | "
              f"{s0['shm_mappings']:14d} / {s1['shm_mappings']:<4d}   | {r['steps']:5d} | "
              f"{r['marker_timeouts']!s:>16} | {r['records']:11d} | {r['records_per_step']}")
    result = {"restarts": args.restarts, "settle_s": args.settle, "clock": args.clock,
              "attack_hz": args.attack_hz,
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
