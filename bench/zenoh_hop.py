"""One frame's hop between two processes: a Zenoh put against a UDP datagram, side by side.

In lockstep every step's frame crosses from the emulator to the agent before the agent
can act, so the time a put takes to reach the other process's callback sits on every
step's critical path (``bench/hil_floor.py`` shows it as "-> at the agent"). This bench
measures that hop alone, with nothing else running: a second process echoes each message
back, and the one-way time is half the round trip, read on one clock.

* ``zenoh``: two peer sessions over TCP on 127.0.0.1, the emulator's frame size (13.7 kB,
  with an attachment), the reply a small put back; Python callbacks as the agent uses them;
* ``zenoh lowlatency``: the same with Zenoh's ``transport/unicast/lowlatency`` (QoS off) on
  both sides (every peer and router on the network must then use it);
* ``udp``: the same bytes as one UDP datagram, echoed by a blocking ``recvfrom``.

Each round trip starts 2 ms after the last one ended, as a lockstep step leaves the link
idle while the agent decodes. Prints the median and p90 one-way time of each, and the
ratio of Zenoh's to UDP's.

    .venv/bin/python -m bench.zenoh_hop [--rounds 600] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time

import zenoh

from garbi_hil.loopback import free_port
from garbi_hil.provenance import write_result

FRAME_BYTES = 13_700
"""About one 320 x 240 JPEG frame of the emulator's."""
GAP_S = 0.002
LOWLATENCY = {"transport/unicast/lowlatency": "true", "transport/unicast/qos/enabled": "false"}


def session(listen: str | None, connect: str | None, extra: dict[str, str]) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([connect]))
    for key, value in extra.items():
        conf.insert_json5(key, value)
    return zenoh.open(conf)


def echo_zenoh(endpoint: str, extra: dict[str, str], seconds: float) -> None:
    """The far side: every frame put is answered with a small put."""
    with session(None, endpoint, extra) as s:
        back = s.declare_publisher("hop/ack")
        s.declare_subscriber("hop/frame", lambda sample: back.put(b"1"))
        time.sleep(seconds)


def echo_udp(port: int, rounds: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        sock.settimeout(10.0)
        for _ in range(rounds + 1):
            try:
                _, addr = sock.recvfrom(65535)
            except TimeoutError:
                return
            sock.sendto(b"1", addr)


def one_way_us(round_trips_ns: list[int]) -> dict[str, float]:
    half = sorted(t / 2e3 for t in round_trips_ns[len(round_trips_ns) // 10:])  # warm-up out
    return {"median_us": statistics.median(half), "p90_us": half[int(0.9 * len(half))],
            "n": len(half)}


def zenoh_hop(rounds: int, extra: dict[str, str]) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    seconds = 5.0 + rounds * (GAP_S + 0.002)
    with session(endpoint, None, extra) as s:
        acked = threading.Event()
        s.declare_subscriber("hop/ack", lambda sample: acked.set())
        pub = s.declare_publisher("hop/frame")
        child = subprocess.Popen([sys.executable, __file__, "--echo-zenoh", endpoint,
                                  "--seconds", str(seconds), "--extra", json.dumps(extra)])
        try:
            payload = os.urandom(FRAME_BYTES)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:  # until the echo is connected and answering
                acked.clear()
                pub.put(payload)
                if acked.wait(0.2):
                    break
            else:
                raise SystemExit("zenoh_hop: the echo process never answered")
            trips = []
            for i in range(rounds):
                time.sleep(GAP_S)
                acked.clear()
                t0 = time.perf_counter_ns()
                pub.put(payload, attachment=str(i).encode())
                if not acked.wait(1.0):
                    continue  # lost: not a hop time
                trips.append(time.perf_counter_ns() - t0)
        finally:
            child.terminate()
            child.wait(10)
    return one_way_us(trips)


def udp_hop(rounds: int) -> dict[str, float]:
    port = free_port(socket.SOCK_DGRAM)
    child = subprocess.Popen([sys.executable, __file__, "--echo-udp", str(port),
                              "--rounds", str(rounds)])
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(1.0)
            payload = os.urandom(FRAME_BYTES)
            deadline = time.monotonic() + 10.0
            while True:  # until the echo is bound
                sock.sendto(payload, ("127.0.0.1", port))
                try:
                    sock.recvfrom(16)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise SystemExit("zenoh_hop: the UDP echo never answered") from None
            trips = []
            for _ in range(rounds):
                time.sleep(GAP_S)
                t0 = time.perf_counter_ns()
                sock.sendto(payload, ("127.0.0.1", port))
                try:
                    sock.recvfrom(16)
                except TimeoutError:
                    continue
                trips.append(time.perf_counter_ns() - t0)
    finally:
        child.terminate()
        child.wait(10)
    return one_way_us(trips)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=600, help="round trips per transport")
    ap.add_argument("--json", help="write the results here too")
    ap.add_argument("--echo-zenoh", help=argparse.SUPPRESS)
    ap.add_argument("--echo-udp", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    ap.add_argument("--extra", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo_zenoh:
        echo_zenoh(args.echo_zenoh, json.loads(args.extra), args.seconds)
        return 0
    if args.echo_udp:
        echo_udp(args.echo_udp, args.rounds)
        return 0
    load = os.getloadavg()
    result = {"frame_bytes": FRAME_BYTES, "gap_s": GAP_S,
              "zenoh": zenoh_hop(args.rounds, {}), "udp": udp_hop(args.rounds),
              "zenoh_lowlatency": zenoh_hop(args.rounds, LOWLATENCY),
              "load_average_before": list(load), "load_average_after": list(os.getloadavg())}
    for name in ("zenoh", "zenoh_lowlatency", "udp"):
        r = result[name]
        print(f"{name:17s} one-way {r['median_us']:6.0f} us median, {r['p90_us']:6.0f} us "
              f"p90 ({r['n']} round trips)")
    ratio = result["zenoh"]["median_us"] / result["udp"]["median_us"]
    print(f"zenoh / udp: {ratio:.1f}x (lowlatency "
          f"{result['zenoh_lowlatency']['median_us'] / result['udp']['median_us']:.1f}x); "
          f"load {load[0]:.2f}")
    if args.json:
        figures = [{"figure": "one-way hop of a 13.7 kB frame between two processes on "
                              "127.0.0.1, median",
                    "value": f"zenoh {result['zenoh']['median_us']:.0f} us, lowlatency "
                             f"{result['zenoh_lowlatency']['median_us']:.0f} us, udp "
                             f"{result['udp']['median_us']:.0f} us ({ratio:.1f}x)"}]
        write_result(args.json, "zenoh_hop", sys.argv[1:], result, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
