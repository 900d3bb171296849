"""Lockstep dive rate with MAVLink over UDP against MAVLink over BlueOS's Zenoh keys, side by side.

Each run is one lockstep dive, the emulator and the agent as processes, with the same
policy, seed and episodes:

* ``udp``: the default set-up (``udpout:`` from the emulator, ``udp:`` at the agent);
* ``zenoh``: ``garbi-emulator --blueos`` and ``garbi-agent --link zenoh``, with no MAVLink
  socket between them (the emulator's only socket link is a ``udpin:`` nobody talks to);
* ``zenoh+json``: the same, with a third process subscribed to ``mavlink/**``, so the
  emulator also encodes and publishes every message as JSON.

The rate is the steps per second of wall time in the agent's own dive log, from the first
episode start to the last episode end. The runs alternate (udp, zenoh, zenoh+json, udp, ...),
so a load change on the machine hits all three alike. Prints the median rate of each, and the
ratios to UDP.

    .venv/bin/python -m bench.blueos_link [--episodes 20] [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from garbi_hil.contract import log_topics as topics
from garbi_hil.io.policy_file import save_policy
from garbi_hil.io.provenance import write_result
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import PYTHON, Children, LoopbackLink, environment, free_port
from garbi_hil.train.evaluate import hand_rule_network

JSON_LISTENER = """
import json, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", json.dumps("peer"))
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
seen = [0]
with zenoh.open(conf) as s:
    s.declare_subscriber("mavlink/**", lambda sample: seen.__setitem__(0, seen[0] + 1))
    print("ready", flush=True)
    sys.stdin.read()
print(seen[0], flush=True)
"""


def steps_per_s(log: Path) -> tuple[float, int]:
    dive = read_dive_log(log)
    eps = dive.data(topics.EPISODE)
    start = min(e["wall_time_ns"] for e in eps if e["event"] == "start")
    end = max(e["wall_time_ns"] for e in eps if e["event"] == "end")
    steps = sum(e["steps"] for e in eps if e["event"] == "end")
    return steps / ((end - start) / 1e9), steps


def run(kind: str, policy: Path, episodes: int, seed: int, tmp: Path) -> dict:
    log = tmp / f"{kind}.mcap"
    common = ["--policy", str(policy), "--episodes", str(episodes), "--seed", str(seed),
              "--log", str(log)]
    listener = None
    with Children() as procs:
        if kind == "udp":
            link = LoopbackLink()
            procs.emulator(link, "--lockstep", "--seed", str(seed))
            agent_args = [*link.agent_args(), *common]
        else:
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            procs.start(["-m", "firmware_emulator", "--blueos", "--lockstep", "--seed",
                         str(seed), "--mavlink",
                         f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                         "--zenoh-listen", endpoint], name="emulator")
            agent_args = ["--link", "zenoh", "--zenoh", endpoint, *common]
            if kind == "zenoh+json":
                listener = subprocess.Popen([PYTHON, "-c", JSON_LISTENER, endpoint],
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                            text=True, env=environment())
                assert listener.stdout.readline().strip() == "ready"
        try:
            done = subprocess.run([PYTHON, "-m", "garbi_hil.agent.cli", *agent_args],
                                  env=environment(), capture_output=True, text=True,
                                  timeout=300)
        except subprocess.TimeoutExpired as exc:
            if listener is not None:
                listener.kill()
            raise RuntimeError(f"{kind}: the agent did not finish in 300 s; its output: "
                               f"{exc.stdout!r}") from None
    json_messages = None
    if listener is not None:
        out, _ = listener.communicate(timeout=30)
        json_messages = int(out.split()[-1])
    if done.returncode != 0:
        raise RuntimeError(f"{kind}: agent exited {done.returncode}: {done.stderr.strip()}")
    rate, steps = steps_per_s(log)
    return {"kind": kind, "steps_per_s": rate, "steps": steps, "json_messages": json_messages}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args()
    kinds = ("udp", "zenoh", "zenoh+json")
    runs: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        policy = save_policy(Path(tmp) / "rule.npz", hand_rule_network())
        for _ in range(args.repeats):
            for kind in kinds:
                t0 = time.monotonic()
                r = run(kind, policy, args.episodes, args.seed, Path(tmp))
                r["wall_s"] = time.monotonic() - t0
                runs.append(r)
                print(json.dumps(r), flush=True)
    median = {k: statistics.median(r["steps_per_s"] for r in runs if r["kind"] == k)
              for k in kinds}
    for k in kinds:
        print(f"{k:>10}: {median[k]:7.1f} steps/s (median of {args.repeats}), "
              f"{median[k] / median['udp']:.2f} x udp")
    if args.json:
        figures = [{"figure": f"lockstep dive rate, MAVLink {k}",
                    "value": f"{median[k]:.0f} steps/s, {median[k] / median['udp']:.2f} x UDP",
                    "target": ""} for k in kinds]
        write_result(args.json, "blueos_link", sys.argv[1:], runs, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
