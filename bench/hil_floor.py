"""The lockstep dive against its serial floor, measured in one run on one machine.

In lockstep the emulator and the agent take turns: a step's frames are rendered and JPEG
encoded by the emulator, then decoded and measured by the agent, before the agent can send
the next command. That work cannot overlap, so its cost is the floor under a step's time:

    floor per step = (render + encode + decode + detect per frame) x frames per step

This bench runs a real lockstep dive (``garbi-emulator --lockstep`` and ``garbi-agent``
as processes on 127.0.0.1, full MCAP logging, as ``bench/dive_rate.py``), then measures the
floor in this process with the same functions on that dive's own pictures: for every frame
in the dive log, the emulator's ``Renderer`` (default options, the dive's seed) draws the
scene at the latest logged ground truth (``/sim/state``) of that episode, ``encode`` makes
the JPEG, and the agent's ``perception.decode_jpeg`` and ``perception.detect`` measure it.
Frames per step is the dive's own (frames logged / steps). The floor is the CPU time of
that work (the thread's clock), timed before and after the dives, the smaller of the two:
on a shared machine a single-threaded floor timed by the wall clock slows down with the
load while the dive's two processes get two shares of the cores, which would flatter the
ratio; a CPU-time floor does not slow down, so the ratio can only look worse under load.
The wall-clock floor is reported too (``floor_wall_steps_per_s``).

Between the dives it also runs ``bench/bare_loop.py`` on the same pictures, twice over the
contract's transports and twice with the frame as a UDP datagram: the same loop with nothing
in it but the floor's work and the two hops, one frame per step. Its best rate against the
floor of one frame is the ceiling that any dive over these transports can approach here.
And it times the floor's work hot and cold side by side (two alternating rounds; cold is
with a 2 ms pause before each side's part, as each side of the dive waits for the other:
``bench/cold_floor.py``), and reports the dive and the bare loop against the cold floor
too, beside the target's ratio, not instead of it.

Prints dive steps/s, floor steps/s and their ratio (the target is >= 0.7), and the bare
loop's ratios. The machine is shared, so only ratios measured in one run compare across
runs.

    .venv/bin/python -m bench.hil_floor [--episodes 60] [--dives 2] [--bare-steps 1500]
                                        [--json out.json]
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import tempfile
import time
from bisect import bisect_left
from pathlib import Path

from bench.bare_loop import bare_loop
from bench.dive_rate import lockstep
from firmware_emulator.renderer import Renderer, RenderOptions
from garbi_hil.agent import perception
from garbi_hil.contract import log_topics as topics
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.policy_file import save_policy, shipped_policy_path
from garbi_hil.provenance import write_result
from garbi_hil.review.reader import read_dive_log, read_log
from garbi_hil.train.evaluate import hand_rule_network

TARGET_RATIO = 0.7
COLD_PAUSE_S = 0.002  # about how long each lockstep side waits for the other


def scenes(log_path: Path) -> list[tuple[VehicleState, tuple[float, float]]]:
    """(vehicle, target) for every logged frame: the latest ground truth of its episode at
    or before its capture time (the ground truth is logged once per step)."""
    d = read_dive_log(log_path)
    truths = {}
    for s in d.data(topics.SIM_STATE):
        truths.setdefault(s["reset_count"], []).append(s)
    out = []
    for det in d.data(topics.DETECTION):
        series = truths.get(det["reset_count"])
        if not series:
            continue
        before = [s for s in series if s["sim_time_s"] <= det["sim_time_s"] + 1e-9]
        s = before[-1] if before else series[0]
        r = s["robot"]
        out.append((VehicleState(r["x_m"], r["y_m"], r["heading_rad"], r["surge_mps"],
                                 r["yaw_rate_rps"]), (s["target"]["x_m"], s["target"]["y_m"])))
    return out


def step_breakdown(log_path: Path) -> dict:
    """Where a one-frame lockstep step's wall time goes, from the dive's own log (medians).

    The agent logs when each command went out, and for each frame when the emulator stamped
    it (after rendering and encoding), when it reached the agent's Zenoh callback, and how
    long the agent took over it; both processes read the same host clock. A step runs from
    one command to the next:

    * ``command_to_frame``: MAVLink to the emulator, the vehicle step, render and encode;
    * ``frame_to_agent``: the Zenoh put and delivery to the agent's callback;
    * ``agent_frame``: decode, detect and tracking in the agent;
    * ``rest``: from the frame handled to the next command out (the wait for the step's
      marker, the policy, the MAVLink encode).

    Only steps with exactly one frame, inside one episode, are counted (about 70 %); for
    steps with two frames (the camera runs at 12.5 Hz, a step is 0.1 s) only the step and
    the gap between the two frames' stamps are given, and for steps with a ``sim/reset`` in
    them (a new episode: the query, the vehicle's reset and its frame, the reply) the step
    and their share of the dive's time."""
    d = read_log(log_path, (topics.COMMAND, topics.DETECTION, topics.SIM_RESET))
    sent = [c["sent_ns"] for c in d.data(topics.COMMAND)]
    resets = sorted(m.log_time_ns for m in d.messages if m.topic == topics.SIM_RESET)
    dets = sorted(d.data(topics.DETECTION), key=lambda x: x["capture_ns"])
    captures = [x["capture_ns"] for x in dets]
    parts: dict[str, list[float]] = {"step": [], "command_to_frame": [], "frame_to_agent": [],
                                     "agent_frame": [], "rest": []}
    two: dict[str, list[float]] = {"step": [], "first_to_second": []}
    with_reset: list[int] = []
    for t0, t1 in itertools.pairwise(sent):
        i, j = bisect_left(captures, t0), bisect_left(captures, t1)
        k = bisect_left(resets, t0)
        if k < len(resets) and resets[k] < t1:
            with_reset.append(t1 - t0)
            continue
        if j - i == 2:
            a, b = dets[i], dets[i + 1]
            two["step"].append(t1 - t0)
            two["first_to_second"].append(b["capture_ns"] - a["capture_ns"])
        if j - i != 1:
            continue
        f = dets[i]
        handled = f["arrival_ns"] + 1e3 * f["processing_us"]
        parts["step"].append(t1 - t0)
        parts["command_to_frame"].append(f["capture_ns"] - t0)
        parts["frame_to_agent"].append(f["arrival_ns"] - f["capture_ns"])
        parts["agent_frame"].append(1e3 * f["processing_us"])
        parts["rest"].append(t1 - handled)
    out = {f"{k}_ms": median_ms(v) for k, v in parts.items()}
    out["steps"] = len(parts["step"])
    out["reset_steps"] = len(with_reset)
    out["reset_step_ms"] = median_ms(with_reset)
    total = sent[-1] - sent[0] if len(sent) > 1 else 0
    out["reset_share_of_time"] = sum(with_reset) / total if total else None
    out["two_frame_steps"] = len(two["step"])
    out["two_frame_step_ms"] = median_ms(two["step"])
    out["two_frame_capture_gap_ms"] = median_ms(two["first_to_second"])
    return out


def median_ms(ns: list[float]) -> float | None:
    return statistics.median(ns) / 1e6 if ns else None


def pauses(pause_s: float) -> dict:
    """The ways ``floor_per_frame`` can run: hot (no pause), or cold after an idle sleep or
    a busy spin of ``pause_s`` before each side's part."""
    def sleep() -> None:
        time.sleep(pause_s)

    def spin() -> None:
        end = time.perf_counter() + pause_s
        while time.perf_counter() < end:
            pass

    return {"hot": None, "after a sleep": sleep, "after a spin": spin}


def hot_and_cold(frames: list, seed: int, rounds: int = 2) -> dict:
    """The floor's work hot and cold (after a ``COLD_PAUSE_S`` sleep before each side's
    part), in alternating rounds: the machine's pace drifts by tens of percent within a
    minute, so only timings taken side by side give their ratio. Medians of the rounds."""
    sleep = pauses(COLD_PAUSE_S)["after a sleep"]
    runs: dict[str, list[float]] = {"hot": [], "cold": []}
    for _ in range(rounds):
        runs["hot"].append(floor_per_frame(frames, seed)["total"])
        runs["cold"].append(floor_per_frame(frames, seed, sleep)["total"])
    hot, cold = statistics.median(runs["hot"]), statistics.median(runs["cold"])
    return {"hot_s_per_frame": hot, "cold_s_per_frame": cold, "cold_over_hot": cold / hot,
            "rounds": runs, "pause_s": COLD_PAUSE_S}


def floor_per_frame(frames: list, seed: int, pause=None) -> dict:
    """Seconds per frame of each stage, over all ``frames``, serially in this process.

    ``pause`` (a function, or None for none) runs before render and again before decode,
    where in a lockstep dive each side has waited for the other: it makes the floor's
    work run cold, as it must in the dive (``bench/cold_floor.py``). The wall-clock total
    then includes the pauses."""
    params = GarbiParams()
    renderer = Renderer(params.camera, params.task, RenderOptions(), seed)
    config = perception.PerceptionConfig()
    cost = {"render": 0, "encode": 0, "decode": 0, "detect": 0}
    clock = time.thread_time_ns  # CPU time: a busy machine cannot inflate it
    wall0 = time.perf_counter_ns()
    for vehicle, target in frames:
        if pause is not None:
            pause()
        t0 = clock()
        image = renderer.render(vehicle, target)
        t1 = clock()
        jpeg = renderer.encode(image)
        t2 = clock()
        if pause is not None:
            pause()
        t3 = clock()  # a spinning pause is CPU time too: not the decode's
        decoded = perception.decode_jpeg(jpeg)
        t4 = clock()
        perception.detect(decoded, params.camera, params.task, config)
        t5 = clock()
        cost["render"] += t1 - t0
        cost["encode"] += t2 - t1
        cost["decode"] += t4 - t3
        cost["detect"] += t5 - t4
    n = max(1, len(frames))
    out = {k: v / 1e9 / n for k, v in cost.items()}
    out["total"] = sum(out.values())
    out["wall_total"] = (time.perf_counter_ns() - wall0) / 1e9 / n
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=str(shipped_policy_path()),
                    help="policy file, or 'rule' for the hand-written rule network")
    ap.add_argument("--episodes", type=int, default=60, help="episodes per dive")
    ap.add_argument("--dives", type=int, default=2, help="lockstep dives in this run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--bare-steps", type=int, default=1500,
                    help="steps of each bare loop (bench/bare_loop.py), run twice")
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args()
    try:
        return run(args)
    except RuntimeError as exc:  # a failed bare loop says why; the run must be made again
        print(f"hil_floor: {exc}", file=sys.stderr)
        return 1


def run(args: argparse.Namespace) -> int:
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        policy = args.policy
        if policy == "rule":
            policy = str(save_policy(tmp / "rule.npz", hand_rule_network()))
        # The floor's pictures come from a first dive; the floor is timed around the dives.
        dives = [lockstep(policy, args.episodes, args.seed, tmp / "d0")]
        breakdowns = [step_breakdown(tmp / "d0" / "lockstep.mcap")]
        frames = scenes(tmp / "d0" / "lockstep.mcap")
        floor_runs = [floor_per_frame(frames, args.seed)]
        bare_runs = [bare_loop(frames, args.seed, args.bare_steps)]
        bare_udp_runs = [bare_loop(frames, args.seed, args.bare_steps, "udp")]
        for i in range(1, args.dives):
            dives.append(lockstep(policy, args.episodes, args.seed, tmp / f"d{i}"))
            breakdowns.append(step_breakdown(tmp / f"d{i}" / "lockstep.mcap"))
        floor_runs.append(floor_per_frame(frames, args.seed))
        hot_cold = hot_and_cold(frames, args.seed)
        bare_runs.append(bare_loop(frames, args.seed, args.bare_steps))
        bare_udp_runs.append(bare_loop(frames, args.seed, args.bare_steps, "udp"))
    floor = min(floor_runs, key=lambda f: f["total"])
    rates = [d["steps_per_s"] for d in dives]
    frames_per_step = statistics.mean(d["frames"] / d["steps"] for d in dives)
    floor_step_s = floor["total"] * frames_per_step
    floor_rate = 1.0 / floor_step_s
    best, median = max(rates), statistics.median(rates)
    # The bare loop has one frame per step: its ceiling is against the floor of one frame.
    bare_best = max(b["steps_per_s"] for b in bare_runs)
    bare_ratio = bare_best * floor["total"]
    bare_udp_best = max(b["steps_per_s"] for b in bare_udp_runs)
    bare_udp_ratio = bare_udp_best * floor["total"]
    result = {
        "dives": dives, "step_breakdowns": breakdowns, "floor_runs": floor_runs,
        "floor_frames": len(frames),
        "frames_per_step": frames_per_step, "floor_ms_per_frame": 1e3 * floor["total"],
        "floor_ms_per_step": 1e3 * floor_step_s, "floor_steps_per_s": floor_rate,
        "floor_wall_steps_per_s": 1.0 / (min(f["wall_total"] for f in floor_runs)
                                         * frames_per_step),
        "hot_and_cold": hot_cold,
        # the target's floor made cold by the side-by-side ratio, not by a lone timing
        "ratio_median_to_cold_floor": median / floor_rate * hot_cold["cold_over_hot"],
        "bare_ratio_best_to_cold_floor": bare_ratio * hot_cold["cold_over_hot"],
        "bare_runs": bare_runs, "bare_steps_per_s_best": bare_best,
        "bare_ratio_best": bare_ratio, "bare_udp_runs": bare_udp_runs,
        "bare_udp_steps_per_s_best": bare_udp_best, "bare_udp_ratio_best": bare_udp_ratio,
        "dive_steps_per_s": rates, "ratio_median": median / floor_rate,
        "ratio_best": best / floor_rate, "ratio_worst": min(rates) / floor_rate,
        "load_average_before": list(load_before), "load_average_after": list(os.getloadavg()),
        "agent_cpu_ms_per_step": [1e3 * d["agent_cpu_s"] / d["steps"] for d in dives],
        "emulator_cpu_ms_per_step": [1e3 * d["emulator_cpu_s"] / d["steps"]
                                     if d["emulator_cpu_s"] is not None else None
                                     for d in dives]}
    parts = " + ".join(f"{k} {1e3 * floor[k]:.2f}" for k in ("render", "encode", "decode",
                                                             "detect"))
    print(f"floor: {parts} = {1e3 * floor['total']:.2f} ms per frame x "
          f"{frames_per_step:.3f} frames per step = {1e3 * floor_step_s:.2f} ms per step "
          f"-> {floor_rate:.0f} steps/s (CPU time; by the wall clock "
          f"{result['floor_wall_steps_per_s']:.0f} steps/s)")
    for d, b in zip(dives, breakdowns, strict=True):
        print(f"dive: {d['steps']} steps, {d['steps_per_s']:.0f} steps/s "
              f"(ratio {d['steps_per_s'] / floor_rate:.2f}), agent "
              f"{1e3 * d['agent_cpu_s'] / d['steps']:.2f} ms CPU per step, all successes: "
              f"{d['successes'] == d['episodes']}")
        if b["steps"]:
            print(f"  a one-frame step ({b['steps']} of them), medians in ms: "
                  f"command -> frame rendered and encoded {b['command_to_frame_ms']:.2f} "
                  f"(floor render + encode {1e3 * (floor['render'] + floor['encode']):.2f}), "
                  f"-> at the agent {b['frame_to_agent_ms']:.2f}, agent's frame "
                  f"{b['agent_frame_ms']:.2f} (floor decode + detect "
                  f"{1e3 * (floor['decode'] + floor['detect']):.2f}), -> next command "
                  f"{b['rest_ms']:.2f}; step {b['step_ms']:.2f} (floor "
                  f"{1e3 * floor['total']:.2f}); a two-frame step ({b['two_frame_steps']}) "
                  f"{b['two_frame_step_ms']:.2f} (floor {2e3 * floor['total']:.2f}; frames "
                  f"{b['two_frame_capture_gap_ms']:.2f} apart); a step with a reset "
                  f"({b['reset_steps']}) {b['reset_step_ms']:.2f}, "
                  f"{100 * b['reset_share_of_time']:.0f} % of the dive's time")
    bare_ms = 1e3 / bare_best
    bare_rates = ", ".join(f"{b['steps_per_s']:.0f}" for b in bare_runs)
    inside_us = bare_runs[-1]["render_encode_cpu_us"] + bare_runs[-1]["decode_detect_cpu_us"]
    one_frame = [b["step_ms"] for b in breakdowns if b["steps"]]
    print(f"bare loop (UDP command, render, encode, Zenoh put of frame and marker, decode, "
          f"detect; one frame per step): {bare_rates} steps/s; best {bare_ms:.2f} ms per "
          f"step = ratio {bare_ratio:.2f} of the floor of one frame "
          f"({1e3 * floor['total']:.2f} ms); the floor's work inside it {inside_us:.0f} us of "
          "CPU per frame" + (f"; the dive's one-frame step {statistics.median(one_frame):.2f} "
                             "ms" if one_frame else ""))
    udp_rates = ", ".join(f"{b['steps_per_s']:.0f}" for b in bare_udp_runs)
    print(f"bare loop with the frame and marker as UDP datagrams (not the contract): "
          f"{udp_rates} steps/s; best ratio {bare_udp_ratio:.2f}")
    print(f"the floor's work after a {1e3 * COLD_PAUSE_S:g} ms pause before each side's "
          f"part, as in the dive (bench/cold_floor.py): {hot_cold['cold_over_hot']:.2f} x "
          f"its cost in a tight loop ({1e3 * hot_cold['cold_s_per_frame']:.2f} against "
          f"{1e3 * hot_cold['hot_s_per_frame']:.2f} ms per frame, side by side); against a "
          f"floor that cold the dive's median is {result['ratio_median_to_cold_floor']:.2f} "
          f"and the bare loop's best {result['bare_ratio_best_to_cold_floor']:.2f} (not the "
          "target's measure)")
    print(f"ratio dive / floor: median {median / floor_rate:.2f} (range "
          f"{min(rates) / floor_rate:.2f}-{best / floor_rate:.2f}), target >= {TARGET_RATIO}; "
          f"load {load_before[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    if args.json:
        figures = [
            {"figure": "lockstep dive / serial floor (render + encode + decode + detect)",
             "value": f"{median / floor_rate:.2f} (dives {', '.join(f'{r:.0f}' for r in rates)}"
                      f" steps/s; floor {floor_rate:.0f} steps/s = "
                      f"{1e3 * floor['total']:.2f} ms per frame x {frames_per_step:.2f} "
                      "frames per step)",
             "target": f">= {TARGET_RATIO}"},
            {"figure": "bare loop / floor of one frame (the transports and the floor's work "
                       "only: the ratio's ceiling here)",
             "value": f"{bare_ratio:.2f} ({bare_best:.0f} steps/s)",
             "target": "none: the bound the dive can approach"},
            {"figure": "bare loop with the frame as a UDP datagram / floor of one frame (not "
                       "the contract: what the Zenoh hop costs the ceiling)",
             "value": f"{bare_udp_ratio:.2f} ({bare_udp_best:.0f} steps/s)",
             "target": "none: a comparison"},
            {"figure": f"the floor's work after a {1e3 * COLD_PAUSE_S:g} ms pause before each "
                       "side's part (cold, as in the dive) / in a tight loop",
             "value": f"{hot_cold['cold_over_hot']:.2f} ({1e3 * hot_cold['cold_s_per_frame']:.2f}"
                      f" against {1e3 * hot_cold['hot_s_per_frame']:.2f} ms per frame); dive / "
                      f"cold floor {result['ratio_median_to_cold_floor']:.2f}, bare loop / "
                      f"cold floor {result['bare_ratio_best_to_cold_floor']:.2f}",
             "target": "none: what the floor's work costs when run as the dive runs it"}]
        write_result(args.json, "hil_floor", sys.argv[1:], result, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
