"""The floor's work hot and cold: in a tight loop, and after a pause as in a lockstep dive.

``bench/hil_floor.py`` times its floor (render + encode + decode + detect per frame) in a
tight loop, one frame after another, so each stage finds its code, tables and buffers
still in the CPU's caches and branch predictors. In a lockstep dive neither side runs
that way: the emulator renders and encodes after waiting for the agent's command, and the
agent decodes and detects after waiting for the emulator's frame, about 1 to 3 ms each
time, while other code ran. This bench times the same functions on the same scenes both
ways, in alternating rounds in one process (the machine's pace drifts):

* ``hot``: the tight loop of ``bench/hil_floor.py``;
* ``after a sleep``: a ``time.sleep(PAUSE)`` before render and again before decode (the
  CPU goes idle, as each side's does while it waits in ``select``);
* ``after a spin``: the same pause as a busy loop in Python (the CPU never goes idle and
  no other process runs; only this interpreter's own loop runs in between).

Work is CPU time (the thread clock), so neither the pause nor a busy machine is counted.
Prints the medians of the rounds and each cold figure over the hot one.

The same three ways also time a piece of a step's Python glue: the emulator's parse of one
MANUAL_CONTROL datagram with pymavlink (``garbi_hil.link.pymavlink_adapter``), which a
dive runs once per step, right after its wake-up.

    .venv/bin/python -m bench.cold_floor [--frames 300] [--rounds 4] [--pause-ms 2]
                                         [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from bench.bare_loop import _default_scenes
from bench.hil_floor import floor_per_frame, pauses
from garbi_hil.link import pymavlink_adapter as adapter
from garbi_hil.provenance import write_result

STAGES = ("render", "encode", "decode", "detect")


def mavlink_parse(n: int, pause) -> float:
    """Median CPU seconds to parse one MANUAL_CONTROL datagram, ``pause`` before each."""
    sender = adapter.new_parser(None, 255, 190)
    datagram = sender.manual_control_encode(1, 500, 0, 500, -300, 0).pack(sender)
    parser = adapter.new_parser(None, 1, 1)
    clock = time.thread_time_ns
    costs = []
    for _ in range(n):
        if pause is not None:
            pause()
        adapter.reset_parser(parser)
        t0 = clock()
        (msg,) = parser.parse_buffer(datagram)
        costs.append(clock() - t0)
        assert msg.get_type() == "MANUAL_CONTROL"
    return statistics.median(costs) / 1e9


def measure(frames: int, rounds: int, pause_s: float, seed: int = 1) -> dict:
    """Per way: the median over ``rounds`` of each stage's mean CPU seconds per frame, and
    of the MAVLink parse's median."""
    scenes = _default_scenes()
    frames_list = [scenes[i % len(scenes)] for i in range(frames)]
    ways = pauses(pause_s)
    floor_per_frame(frames_list[:50], seed)  # warm-up: imports, first-call costs
    runs: dict[str, list[dict]] = {way: [] for way in ways}
    for _ in range(rounds):
        for way, pause in ways.items():
            run = floor_per_frame(frames_list, seed, pause)
            run["mavlink_parse"] = mavlink_parse(frames, pause)
            runs[way].append(run)
    out = {}
    for way, results in runs.items():
        out[way] = {k: statistics.median(r[k] for r in results)
                    for k in (*STAGES, "total", "mavlink_parse")}
        out[way]["rounds_total"] = [r["total"] for r in results]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per round and way")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--pause-ms", type=float, default=2.0,
                    help="the pause before each side's work (a lockstep side waits 1-3 ms)")
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args()
    if args.frames < 1 or args.rounds < 1 or args.pause_ms < 0:
        ap.error("--frames and --rounds must be at least 1, --pause-ms not negative")
    result = measure(args.frames, args.rounds, args.pause_ms / 1e3)
    hot, hot_parse = result["hot"]["total"], result["hot"]["mavlink_parse"]
    for way, r in result.items():
        parts = " + ".join(f"{k} {1e6 * r[k]:.0f}" for k in STAGES)
        print(f"{way:14s} {parts} = {1e6 * r['total']:.0f} us of CPU per frame "
              f"({r['total'] / hot:.2f} x hot); a MAVLink parse {1e6 * r['mavlink_parse']:.1f}"
              f" us ({r['mavlink_parse'] / hot_parse:.2f} x hot)")
    if args.json:
        figures = [{"figure": f"the floor's work {way} ({args.pause_ms:g} ms) / in a tight "
                              "loop (CPU time per frame)",
                    "value": f"{result[way]['total'] / hot:.2f} ({1e6 * result[way]['total']:.0f}"
                             f" against {1e6 * hot:.0f} us)",
                    "target": "none: why the dive's floor work costs more than the floor"}
                   for way in ("after a sleep", "after a spin")]
        figures += [{"figure": f"a pymavlink parse of MANUAL_CONTROL {way} ({args.pause_ms:g} "
                               "ms) / in a tight loop (CPU time)",
                     "value": f"{result[way]['mavlink_parse'] / hot_parse:.2f} "
                              f"({1e6 * result[way]['mavlink_parse']:.1f} against "
                              f"{1e6 * hot_parse:.1f} us)",
                     "target": "none: the step's Python glue, cold"}
                    for way in ("after a sleep", "after a spin")]
        write_result(args.json, "cold_floor", sys.argv[1:],
                     {"pause_ms": args.pause_ms, "frames": args.frames,
                      "rounds": args.rounds, "ways": result}, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
