"""Processing latency: a camera frame reaching the agent -> its MANUAL_CONTROL reaching the
vehicle, on loopback at 320x240.

Two measurements, both with full logging:

* ``probe``: bench/probe_vehicle.py plays the vehicle in lockstep and timestamps, on its
  own clock, the publication of each period's last frame and the arrival of the
  MANUAL_CONTROL that answers it. This includes the Zenoh hop, so it bounds the target
  quantity (frame arrival at the agent -> command arrival at the vehicle) from above.
* ``emulator``: the real emulator in lockstep; the agent's own record of frame arrival
  (stamped in the Zenoh callback) -> command sent (``/agent/latency``). A UDP send on
  loopback adds tens of microseconds to reach the emulator (docs/field-notes.md).

Targets (issue 4, section 7): median <= 5 ms, p99 <= 15 ms.

    .venv/bin/python -m bench.link_latency --episodes 40
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from garbi_hil.contract import log_topics as topics
from garbi_hil.loopback import Children as Processes
from garbi_hil.loopback import LoopbackLink as Link
from garbi_hil.loopback import run_agent
from garbi_hil.policy_file import save_policy, shipped_policy_path
from garbi_hil.provenance import write_result
from garbi_hil.review.reader import read_dive_log
from garbi_hil.train.evaluate import hand_rule_network

ROOT = Path(__file__).resolve().parent.parent


def stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"n": int(v.size), "median_ms": float(np.median(v)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(np.max(v))}


def probe(policy: str, episodes: int, tmp: Path) -> dict:
    link = Link()
    out = tmp / "probe.json"
    with Processes() as procs:
        vehicle = procs.start([str(ROOT / "bench" / "probe_vehicle.py"),
                               "--mavlink", f"udpout:127.0.0.1:{link.udp}",
                               "--zenoh-listen", f"tcp/127.0.0.1:{link.tcp}",
                               "--out", str(out)], log=tmp / "probe.log")
        done = run_agent(link, "--policy", policy, "--episodes", str(episodes),
                         "--log", str(tmp / "probe.mcap"), timeout=300)
        vehicle.wait(timeout=30)
    assert done.returncode == 0, done.stderr
    samples = json.loads(out.read_text())["frame_publish_to_command_arrival_ms"]
    return {"setup": "probe vehicle: frame published -> MANUAL_CONTROL arrived",
            **stats(samples[1:])}


def emulator(policy: str, episodes: int, tmp: Path) -> dict:
    link = Link()
    log = tmp / "emu.mcap"
    with Processes() as procs:
        procs.emulator(link, "--lockstep", "--seed", "1", log=tmp / "emu.log")
        done = run_agent(link, "--policy", policy, "--episodes", str(episodes),
                         "--seed", "1", "--log", str(log), timeout=300)
    assert done.returncode == 0, done.stderr
    lat = read_dive_log(log).data(topics.LATENCY)
    return {"setup": "emulator: frame arrival at agent -> MANUAL_CONTROL sent",
            **stats([x["arrival_to_command_ms"] for x in lat])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=str(shipped_policy_path()),
                    help="policy file, or 'rule' for docs/task.md's hand-written rule encoded in "
                         "the 4-3-4 net (garbi_hil.train.evaluate.hand_rule_network)")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--json", type=Path, default=None,
                    help="also write the results and headline figures here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.policy == "rule":
            args.policy = str(save_policy(Path(tmp) / "rule.npz", hand_rule_network()))
        results = [probe(args.policy, args.episodes, Path(tmp)),
                   emulator(args.policy, args.episodes, Path(tmp))]
    for result in results:
        print(json.dumps(result))
    if args.json:
        figures = [{"figure": f"agent latency, {r['setup']} (median / p99)",
                    "value": f"{r['median_ms']:.2f} / {r['p99_ms']:.2f} ms (n = {r['n']})",
                    "target": "median <= 5 ms, p99 <= 15 ms"} for r in results]
        write_result(args.json, "link_latency", sys.argv[1:], results, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
