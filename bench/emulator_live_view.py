"""What the emulator's ``--foxglove`` ground-truth view costs the sim loop.

One in-process lockstep emulator (``firmware_emulator.emulator.Emulator``) is stepped
through :meth:`Emulator.manual_control` as its MAVLink handler does, rendering, JPEG and
Zenoh publishing included, in three set-ups timed in alternation for ``--rounds`` rounds:

* ``off``: no view (``live`` is None, as without ``--foxglove``);
* ``idle``: the view is served but nobody watches;
* ``watched``: a WebSocket client (the ``websockets`` package, in a process of its own as
  Foxglove would be) is subscribed to every ``/truth/*`` channel and receives all of it.

It prints the best wall and CPU time per step of each (CPU: the whole process, the view's
and the SDK's threads included), the ratios to ``off`` and the messages the viewer
received, and writes them with ``--json FILE`` (``garbi_hil.provenance.result_record``).
The view's thread shares the GIL with the loop, so its work shows up in the loop's wall
time too. On a loaded machine the CPU ratio is the steadier figure.

    .venv/bin/python -m bench.emulator_live_view [--steps 400] [--rounds 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from firmware_emulator import live_view
from firmware_emulator.emulator import Emulator, EmulatorConfig
from firmware_emulator.zenoh_io import ZenohOptions
from garbi_hil.loopback import free_port
from garbi_hil.provenance import write_result

VIEWER = r"""
import asyncio, json, sys
from websockets.asyncio.client import connect

async def main(port):
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                       close_timeout=0.5, max_size=None) as ws:
        channels = {}
        while len(channels) < 7:
            m = json.loads(await ws.recv())
            if m["op"] == "advertise":
                channels.update({c["topic"]: c for c in m["channels"]})
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in enumerate(channels.values())]}))
        await asyncio.sleep(0.3)
        print("ready", flush=True)
        stop = asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
        received = 0
        while not stop.done():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            received += isinstance(frame, bytes) and frame[0] == 0x01
        print(received, flush=True)

asyncio.run(main(int(sys.argv[1])))
"""


class Viewer:
    """A Foxglove WebSocket client in a process of its own (as Foxglove would be),
    subscribed to every channel; it stops, and says how many messages it got, when its
    stdin closes."""

    def __init__(self, port: int):
        self.proc = subprocess.Popen([sys.executable, "-c", VIEWER, str(port)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], 15)
        if not ready or self.proc.stdout.readline().strip() != "ready":
            self.proc.kill()
            raise SystemExit("the viewer did not subscribe")

    def close(self) -> int:
        self.proc.stdin.close()
        try:
            return int(self.proc.stdout.readline() or -1)
        finally:
            self.proc.wait(10)


def step_time(emu: Emulator, steps: int) -> tuple[float, float]:
    """Wall time and the process's CPU time (every thread: the loop, the view's, the SDK's)
    per step."""
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        emu.manual_control(0.5, 0.3 if k % 20 < 10 else -0.3, time.monotonic())
    return (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400, help="lockstep steps per timing")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    config = EmulatorConfig(mavlink=[f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"],
                            zenoh=ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]),
                            lockstep=True, seed=1)
    emu = Emulator(config)
    view = live_view.start("127.0.0.1:0", emu.sim.nominal.camera, emu.sim.nominal.task)
    viewer = None
    # "off" is timed beside each set-up, in its own phase: the machine's load drifts
    times: dict[str, list[tuple[float, float]]] = {"off-idle": [], "idle": [],
                                                   "off-watched": [], "watched": []}
    try:
        emu.live = view
        step_time(emu, 50)  # every channel advertised, caches warm
        for phase in ("idle", "watched"):  # nobody watching, then a subscribed viewer
            if phase == "watched":
                viewer = Viewer(view.live.port)
            for _ in range(args.rounds):
                for mode in (f"off-{phase}", phase):
                    emu.live = None if mode.startswith("off") else view
                    times[mode].append(step_time(emu, args.steps))
        received = viewer.close()
        viewer = None
    finally:
        if viewer is not None:
            viewer.close()
        stats = view.stats()
        view.close()
        emu.close()
    best = {m: min(w for w, _ in t) for m, t in times.items()}
    cpu = {m: min(c for _, c in t) for m, t in times.items()}
    ratio = {m: best[m] / best[f"off-{m}"] for m in ("idle", "watched")}
    cpu_ratio = {m: cpu[m] / cpu[f"off-{m}"] for m in ("idle", "watched")}
    results = {"steps": args.steps, "rounds": args.rounds,
               "best_ms_per_step": {m: 1e3 * t for m, t in best.items()},
               "best_cpu_ms_per_step": {m: 1e3 * t for m, t in cpu.items()},
               "ratio_to_off": ratio, "cpu_ratio_to_off": cpu_ratio,
               "viewer_messages": received, "view": stats}
    for m in ratio:
        print(f"{m:8s} {1e3 * best[m]:.3f} ms/step against {1e3 * best['off-' + m]:.3f} "
              f"without the view: x{ratio[m]:.3f}; CPU {1e3 * cpu[m]:.3f} against "
              f"{1e3 * cpu['off-' + m]:.3f} ms/step: x{cpu_ratio[m]:.3f}")
    print(f"view: sent {stats['sent']}, dropped {stats['dropped']}, errors {stats['errors']}; "
          f"the viewer received {received}")
    if args.json:
        figures = [{"figure": f"emulator {what}, ground-truth view {m}, relative to none",
                    "value": round(results[key][m], 3),
                    "target": "idle about 1; watched: the view's own work, no stall"}
                   for what, key in (("step time", "ratio_to_off"),
                                     ("CPU per step", "cpu_ratio_to_off"))
                   for m in ("idle", "watched")]
        write_result(args.json, "emulator_live_view", sys.argv[1:], results, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
