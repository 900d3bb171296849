"""What one flooding subscribe costs a live view (issue 16, defect 4).

A ``LiveView`` serves one channel in a child process. A client sends one ``subscribe``
listing ``--ids`` unknown channel ids (200,000: about 7 MB, as in the issue); then a fresh
viewer connects, subscribes to the real channel, and the time until its first message
arrives is taken. It prints that time and how many lines and bytes the child wrote on
stderr (the SDK logs a line per unknown channel id it is sent).

    .venv/bin/python -m bench.live_view_flood [--ids 200000] [--module garbi_hil.view.live_view]

``--module`` names the module that provides ``LiveView`` (a copy of an older one, on
``PYTHONPATH``, to measure it side by side).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = r"""
import asyncio, importlib, json, sys, time
from garbi_hil.contract import log_topics as topics
live = importlib.import_module(sys.argv[1]).LiveView(port=0)
live.write_json(topics.REWARD, {"step": 1, "reward": -1.0}, 1)

async def main(ids):
    from websockets.asyncio.client import connect
    url = f"ws://127.0.0.1:{live.port}"
    async with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as flood:
        await flood.recv()
        await flood.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": 1_000_000 + i} for i in range(ids)]}))
        t0 = time.monotonic()
        async with connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=120) as ws:
            channel = None
            while channel is None:
                m = json.loads(await ws.recv())
                if m["op"] == "advertise":
                    channel = m["channels"][0]["id"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channel}]}))
            async def feed():
                while True:
                    live.write_json(topics.REWARD, {"step": 2, "reward": -1.0}, 2)
                    await asyncio.sleep(0.05)
            feeding = asyncio.create_task(feed())
            while not isinstance(await ws.recv(), bytes):
                pass
            feeding.cancel()
        print(f"{time.monotonic() - t0:.2f}", flush=True)

asyncio.run(main(int(sys.argv[2])))
live.close()
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ids", type=int, default=200_000, help="unknown channel ids sent")
    ap.add_argument("--module", default="garbi_hil.view.live_view", help="where LiveView is")
    args = ap.parse_args()
    done = subprocess.run([sys.executable, "-c", CHILD, args.module, str(args.ids)],
                          capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        print(f"live_view_flood: the child failed: {done.stderr.strip()[-300:]}",
              file=sys.stderr)
        return 1
    print(f"{args.module}: {args.ids} unknown ids; a fresh viewer's first message after "
          f"{float(done.stdout.strip()):.2f} s; stderr {len(done.stderr.splitlines())} lines, "
          f"{len(done.stderr.encode())} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
