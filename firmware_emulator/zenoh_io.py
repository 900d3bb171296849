"""The emulator's Zenoh side: one session, its publishers, queryables and liveliness token.

Zenoh callbacks run on Zenoh's threads; they only put the query on a queue and wake the
main loop (a byte on a socket pair), never block and never call the Zenoh API. The main
loop answers queries in :meth:`ZenohIO.pending_queries`. Keys come from
:class:`garbi_hil.contract.zenoh_keys.VehicleKeys`.

Configuration (as zenoh-python's examples): ``-c/--config FILE`` (a Zenoh JSON5 file: TLS,
mutual TLS, access control, ...) is read first; then ``--zenoh-mode``, ``--zenoh-listen``,
``--zenoh-connect`` and ``--zenoh-multicast-scouting`` replace what it says when given (and
supply the defaults when there is no file); then each ``--cfg KEY:VALUE``.
"""

from __future__ import annotations

import json
import queue
import re
from dataclasses import dataclass, field

import zenoh

from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.errors import GarbiError


class ZenohSetupError(GarbiError):
    """The session could not be opened (bad endpoint, port in use, bad config)."""


@dataclass
class ZenohOptions:
    mode: str | None = None
    """peer, client or router; None: the config file's, else peer."""
    listen: list[str] | None = None
    connect: list[str] | None = None
    multicast_scouting: bool | None = None
    """None: the config file's, else off."""
    cfg: list[tuple[str, str]] = field(default_factory=list)
    """Extra ``KEY:VALUE`` settings, VALUE in JSON5 (as zenoh-python's examples' --cfg)."""
    config_file: str | None = None

    def config(self) -> zenoh.Config:
        try:
            if self.config_file is not None:
                try:
                    conf = zenoh.Config.from_file(self.config_file)
                except Exception as exc:
                    raise ZenohSetupError(f"bad Zenoh config file {self.config_file}: "
                                          f"{_one_line(exc)}") from exc
            else:
                conf = zenoh.Config()
            default = self.config_file is None
            if self.mode is not None or default:
                conf.insert_json5("mode", json.dumps(self.mode or "peer"))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(self.listen))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            if self.multicast_scouting is not None or default:
                conf.insert_json5("scouting/multicast/enabled",
                                  json.dumps(bool(self.multicast_scouting)))
            for key, value in self.cfg:
                conf.insert_json5(key, value)
        except ZenohSetupError:
            raise
        except Exception as exc:  # zenoh raises ZError; keep the message to one line
            raise ZenohSetupError(f"bad Zenoh configuration: {_one_line(exc)}") from exc
        return conf

    def describe(self) -> str:
        where = []
        if self.listen:
            where.append("listening on " + ", ".join(self.listen))
        if self.connect:
            where.append("connecting to " + ", ".join(self.connect))
        if self.config_file:
            where.append(f"configured by {self.config_file}")
        return f"{self.mode or 'peer'} {' and '.join(where)}"


def _one_line(exc: BaseException) -> str:
    """The first line of a Zenoh error, without its Rust source locations."""
    lines = str(exc).strip().splitlines()
    if not lines:
        return type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", lines[0]).strip()


class ZenohIO:
    def __init__(self, keys: VehicleKeys, options: ZenohOptions, wake):
        self.keys = keys
        self.options = options
        self._wake = wake
        self.queries: queue.SimpleQueue = queue.SimpleQueue()
        try:
            self.session = zenoh.open(options.config())
        except ZenohSetupError:
            raise
        except Exception as exc:
            where = ", ".join((options.listen or []) + (options.connect or [])) or \
                options.config_file or "default endpoints"
            raise ZenohSetupError(f"cannot open Zenoh session on {where}: "
                                  f"{_one_line(exc)}") from exc
        try:
            s, k = self.session, keys
            drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
            self.pub_image = s.declare_publisher(k.image, congestion_control=drop)
            self.pub_info = s.declare_publisher(k.info, congestion_control=block)
            self.pub_thrusters = s.declare_publisher(k.thrusters, congestion_control=block)
            self.pub_state = s.declare_publisher(k.state, congestion_control=block)
            self.pub_step = s.declare_publisher(k.step, congestion_control=block)
            self.q_reset = s.declare_queryable(k.reset, lambda q: self._enqueue(k.reset, q))
            self.q_info = s.declare_queryable(k.info, lambda q: self._enqueue(k.info, q))
            self.token = s.liveliness().declare_token(k.alive)
        except Exception:
            self.session.close()
            raise

    def _enqueue(self, key: str, query) -> None:
        self.queries.put((key, query))
        self._wake()

    def pending_queries(self):
        while True:
            try:
                yield self.queries.get_nowait()
            except queue.Empty:
                return

    def put_image(self, jpeg: bytes, attachment: bytes) -> None:
        self.pub_image.put(jpeg, attachment=attachment, encoding=zenoh.Encoding.IMAGE_JPEG)

    def put_json(self, publisher, payload: dict) -> None:
        self.put_bytes(publisher, json.dumps(payload).encode())

    def put_bytes(self, publisher, payload: bytes) -> None:
        publisher.put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)

    def close(self) -> None:
        # drop unanswered queries, then the token (so `alive` goes away), then the session
        for _key, query in self.pending_queries():
            try:
                query.drop()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass
        for entity in (self.token, self.q_reset, self.q_info):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()
