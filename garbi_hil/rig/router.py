"""garbi-router: a Zenoh router for multi-host set-ups (there is no zenohd on our machines).

A zenoh-python session opened in ``"router"`` mode with listen endpoints is a real Zenoh
router: the same Rust core as ``zenohd``, without its plugins (no REST, no storage). The
emulator and the agent on other hosts connect to it::

    garbi-router -l tcp/0.0.0.0:7447                                  # host B
    garbi-emulator -m client -e tcp/HOST_B:7447 --mavlink udpout:HOST_B:14550   # host A
    garbi-agent --zenoh tcp/127.0.0.1:7447 --link udp:0.0.0.0:14550             # host B

Without ``-l`` it listens on ``tcp/127.0.0.1:7447``, this host only: another host reaches it
only when told to (``-l tcp/0.0.0.0:7447``), as the emulator's and the agent's defaults.
``-c FILE`` is the base, as in the emulator and the agent: its listen endpoints and its TLS
apply, and each flag replaces only what it names. It prints one line saying where it really
listens (the endpoints of the configuration it opened, and whether they ask for mutual
TLS), then runs until SIGINT or SIGTERM (or ``--duration``) and closes the session.
Multicast scouting is off unless asked for, as in every garbi command (with a file, it is
the file's, as in the emulator and the agent).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from garbi_hil.cli_common import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    OneLineParser,
    exit_code,
    fail,
    positive_float,
)
from garbi_hil.errors import GarbiError

PROG = "garbi-router"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _cfg(text: str) -> tuple[str, str]:
    key, sep, value = text.partition(":")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE, got {text!r}")
    return key, value


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog=PROG,
        description="A Zenoh router (zenoh-python session in router mode) for running the "
                    "emulator and the agent on different hosts.",
        epilog="Exit codes: 0 stopped by a signal or --duration, 1 Zenoh failed at run "
               "time, 2 bad arguments or a configuration Zenoh refused.")
    ap.add_argument("-l", "--listen", action="append", metavar="ENDPOINT",
                    help="endpoint to listen on, repeatable; replaces the file's (default: "
                         f"the file's, else {DEFAULT_LISTEN}, this host only; "
                         "tcp/0.0.0.0:7447 for every interface)")
    ap.add_argument("-e", "--connect", action="append", metavar="ENDPOINT", default=[],
                    help="another router or peer to connect to, repeatable; replaces the "
                         "file's (default: the file's, else none)")
    ap.add_argument("-c", "--config", type=Path, metavar="FILE",
                    help="Zenoh JSON5 configuration file (TLS, mutual TLS, access control): "
                         "the base, each flag replaces only what it names; the mode is "
                         "always router (default: none)")
    ap.add_argument("--cfg", action="append", type=_cfg, default=[], metavar="KEY:VALUE",
                    help="extra Zenoh setting, VALUE in JSON5, e.g. "
                         "'transport/unicast/max_links:2'; applied last")
    ap.add_argument("--multicast-scouting", action="store_true",
                    help="enable multicast scouting (default: what the file says, Zenoh's "
                         "on if it names none; without a file, off)")
    ap.add_argument("--duration", type=positive_float, metavar="S",
                    help="stop after this many seconds (default: run until a signal)")
    return ap


def build_config(args: argparse.Namespace):
    import zenoh

    conf = zenoh.Config.from_file(str(args.config)) if args.config else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    # A file that names no listen endpoints would leave Zenoh's own default: every interface.
    unnamed = conf.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints")
    if args.listen or unnamed:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen or [DEFAULT_LISTEN]))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.multicast_scouting or not args.config:
        conf.insert_json5("scouting/multicast/enabled",
                          json.dumps(bool(args.multicast_scouting)))
    for key, value in args.cfg:
        conf.insert_json5(key, value)
    return conf


def _endpoints(conf, key: str) -> list[str]:
    """A configuration's endpoints for a router: a list, or Zenoh's per-mode form."""
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):
        value = value.get("router", [])
    return [str(e) for e in value or []]


def describe(conf) -> str:
    """Where a router opened with ``conf`` listens and connects, as the configuration says
    (what Zenoh was really given: the file, then the flags)."""
    listen = _endpoints(conf, "listen/endpoints")
    text = f"listening on {', '.join(listen) or 'nothing'}"
    if any(e.startswith(("tls/", "quic/")) for e in listen):
        mtls = json.loads(conf.get_json("transport/link/tls/enable_mtls"))
        text += " (mutual TLS)" if mtls else " (TLS, no client certificates)"
    connect = _endpoints(conf, "connect/endpoints")
    if connect:
        text += f"; connecting to {', '.join(connect)}"
    return text


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.config and not Path(args.config).is_file():  # Zenoh's own error names no file
        return fail(PROG, f"cannot read Zenoh config file {args.config}", EXIT_USAGE)
    try:
        import zenoh

        conf = build_config(args)
        where = describe(conf)  # before zenoh.open, which takes the configuration
    except GarbiError as exc:
        return fail(PROG, str(exc), exit_code(exc))
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError for bad settings
        return fail(PROG, f"bad Zenoh configuration: {exc}", EXIT_USAGE)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(conf)
        except Exception as exc:  # noqa: BLE001 - an endpoint in use, an unknown protocol...
            return fail(PROG, f"cannot open the router session: {exc}", EXIT_USAGE)
        with session:
            print(f"{PROG}: {where} (zenoh id {session.zid()})", flush=True)
            stop.wait(args.duration)
    except Exception as exc:  # noqa: BLE001
        return fail(PROG, str(exc), EXIT_FAILURE)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"{PROG}: stopped", file=sys.stderr, flush=True)
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
