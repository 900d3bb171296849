"""The telemetry's own CPU time per control step, old code against new, side by side.

The lockstep rate (``bench/stream_cost.py``) includes rendering, Zenoh and the client, and
on a loaded machine it moves by tens of percent from run to run; this times only what the
telemetry does each step (``Telemetry.send_due``: encode and send the streams due) in a
fresh process per checkout, with the process's CPU clock, best of five blocks of 3,000
steps. Cases: ``default`` (what a lockstep link gets without asking), ``agent`` (the agent's
five messages at 10 Hz), ``all`` (this checkout only: every group at the real ArduSub's
rates).

    git worktree add --detach /tmp/base main
    .venv/bin/python -m bench.telemetry_cost --base /tmp/base [--rounds 3]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
AGENT = (30, 32, 36, 1, 2)
"""The agent's messages: ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW, SYS_STATUS, SYSTEM_TIME
(the base checkout has no contract.mavlink to take them from)."""
ASK_ALL = {"RAW_SENS": 2, "EXT_STAT": 2, "RC_CHAN": 2, "POSITION": 3, "EXTRA1": 20,
           "EXTRA2": 10, "EXTRA3": 3}
STEPS, BLOCKS = 3000, 5


def worker(repo: Path, case: str) -> float:
    """us of CPU per step in this process, with ``repo``'s emulator."""
    sys.path.insert(0, str(repo))
    import firmware_emulator
    assert firmware_emulator.__file__.startswith(str(repo)), firmware_emulator.__file__
    from firmware_emulator.emulator import Emulator, EmulatorConfig
    from firmware_emulator.zenoh_io import ZenohOptions

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    zport = probe.getsockname()[1]
    probe.close()
    emu = Emulator(EmulatorConfig(mavlink=[f"udpout:127.0.0.1:{sink.getsockname()[1]}"],
                                  lockstep=True,
                                  zenoh=ZenohOptions(listen=[f"tcp/127.0.0.1:{zport}"])))
    tel = emu.mavlink.telemetry
    if case == "agent":
        for msg_id in AGENT:
            tel.set_interval(0, msg_id, 100_000)
    elif case == "all":
        for name, hz in ASK_ALL.items():
            tel.set_group_rate(0, name, hz)
    t_us, best = emu.sim.time_us, []
    try:
        for _ in range(BLOCKS):
            t0 = time.process_time()
            for k in range(STEPS):
                t_us += emu.sim.period_us
                emu.sim.time_us = t_us
                tel.send_due(t_us)
                if k % 50 == 0:
                    try:
                        while sink.recv(65536):
                            pass
                    except BlockingIOError:
                        pass
            best.append((time.process_time() - t0) / STEPS * 1e6)
    finally:
        emu.close()
        sink.close()
    return min(best)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, help="baseline checkout")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--worker", nargs=2, metavar=("REPO", "CASE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(f"{worker(Path(args.worker[0]), args.worker[1]):.2f}")
        return 0
    if args.base is None:
        ap.error("--base is required")
    runs: dict[str, list[float]] = {}
    for r in range(args.rounds):
        for case in ("default", "agent", "all"):
            for label, repo in (("base", args.base), ("this", REPO)):
                if case == "all" and label == "base":
                    continue
                out = subprocess.run([sys.executable, __file__, "--worker", str(repo), case],
                                     capture_output=True, text=True, check=True)
                us = float(out.stdout.strip().splitlines()[-1])
                runs.setdefault(f"{label}/{case}", []).append(us)
                print(f"round {r + 1} {label} {case:7s} {us:7.1f} us CPU/step", flush=True)
    med = {k: statistics.median(v) for k, v in runs.items()}
    for case in ("default", "agent"):
        print(f"{case}: this {med['this/' + case]:.1f} vs base {med['base/' + case]:.1f} us "
              f"CPU/step (medians of {args.rounds}), ratio "
              f"{med['this/' + case] / med['base/' + case]:.3f}")
    print(f"all (this only): {med['this/all']:.1f} us CPU/step, "
          f"{med['this/all'] / med['base/default']:.2f}x base default")
    return 0


if __name__ == "__main__":
    sys.exit(main())
