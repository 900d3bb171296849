"""What the richer telemetry costs the agent's lockstep link, measured side by side.

Runs ``emulator_rate.bench_lockstep`` (lockstep control steps per second: MANUAL_CONTROL,
the step's marker and frames on Zenoh, the telemetry drained by the client) alternately on
a baseline checkout (``--base``, e.g. a ``git worktree`` of main) and on this one, for the
stream sets a link can have:

* ``default``: what a link gets without asking;
* ``agent``: what the agent asks for (SET_MESSAGE_INTERVAL, its five messages at 10 Hz);
* ``all`` (this checkout only): a GCS asking for every stream at the real ArduSub's rates.

Prints steps/s per round, the medians, and this/base ratios.

    git worktree add --detach /tmp/base main
    .venv/bin/python -m bench.stream_cost --base /tmp/base [--steps 1500] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from pymavlink import mavutil

from bench import emulator_rate
from garbi_hil.contract.mavlink import AGENT_TELEMETRY

m = mavutil.mavlink
ASK_ALL = {m.MAV_DATA_STREAM_RAW_SENSORS: 2, m.MAV_DATA_STREAM_EXTENDED_STATUS: 2,
           m.MAV_DATA_STREAM_RC_CHANNELS: 2, m.MAV_DATA_STREAM_POSITION: 3,
           m.MAV_DATA_STREAM_EXTRA1: 20, m.MAV_DATA_STREAM_EXTRA2: 10,
           m.MAV_DATA_STREAM_EXTRA3: 3}


def ask_agent(conn) -> None:
    for msg_id in AGENT_TELEMETRY.values():
        conn.mav.command_long_send(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 100_000,
                                   0, 0, 0, 0, 0)


def ask_all(conn) -> None:
    for stream, hz in ASK_ALL.items():
        conn.mav.request_data_stream_send(1, 1, stream, hz, 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="baseline checkout")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    here = emulator_rate.REPO
    cases = [("default", None), ("agent", ask_agent)]
    figures = ("steps_per_s", "emulator_cpu_us_per_step", "client_cpu_us_per_step")
    runs: dict[str, dict[str, list[float]]] = {}

    def one(label: str, name: str, repo: Path, ask, r: int) -> None:
        res = emulator_rate.bench_lockstep(args.steps, repo, ask)
        row = runs.setdefault(f"{label}/{name}", {f: [] for f in figures})
        for f in figures:
            row[f].append(res[f])
        print(f"round {r + 1} {label:4s} {name:7s} {res['steps_per_s']:6.0f} steps/s, "
              f"emulator {res['emulator_cpu_us_per_step']:6.0f} us CPU/step, client "
              f"{res['client_cpu_us_per_step']:6.0f} us CPU/step", flush=True)

    for r in range(args.rounds):
        for name, ask in cases:
            for label, repo in (("base", args.base), ("this", here)):
                one(label, name, repo, ask, r)
        one("this", "all", here, ask_all, r)
    med = {k: {f: statistics.median(v[f]) for f in figures} for k, v in runs.items()}
    for name in ("default", "agent", "all"):
        b, t = med["base/" + ("default" if name == "all" else name)], med["this/" + name]
        print(f"{name:7s} (this vs base {'default' if name == 'all' else name}, medians of "
              f"{args.rounds}): " + ", ".join(
                  f"{f} {t[f]:.0f} vs {b[f]:.0f} (ratio {t[f] / b[f]:.3f})" for f in figures))
    print(json.dumps({"runs": runs, "median": med}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
