"""The emulator's Zenoh side: one session, its publishers, queryables and liveliness token.

Zenoh callbacks run on Zenoh's threads; they only put the query on a queue and wake the
main loop (a byte on a socket pair), never block and never call the Zenoh API. The main
loop answers queries in :meth:`ZenohIO.pending_queries`.
"""

from __future__ import annotations

import json
import queue
import re
from dataclasses import dataclass, field

import zenoh

IMAGE, INFO, THRUSTERS, STATE, STEP, RESET, ALIVE = (
    "camera/image", "camera/info", "thrusters", "sim/state", "sim/step", "sim/reset", "alive")


class ZenohSetupError(Exception):
    """The session could not be opened (bad endpoint, port in use, bad --zenoh-cfg)."""


@dataclass
class ZenohOptions:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    cfg: list[tuple[str, str]] = field(default_factory=list)
    """Extra ``KEY:VALUE`` settings, VALUE in JSON5 (as zenoh-python's examples' --cfg)."""

    def config(self) -> zenoh.Config:
        conf = zenoh.Config()
        try:
            conf.insert_json5("mode", json.dumps(self.mode))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(self.listen))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(self.connect))
            conf.insert_json5("scouting/multicast/enabled",
                              json.dumps(bool(self.multicast_scouting)))
            for key, value in self.cfg:
                conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError; keep the message to one line
            raise ZenohSetupError(f"bad Zenoh configuration: {_one_line(exc)}") from exc
        return conf


def _one_line(exc: BaseException) -> str:
    """The first line of a Zenoh error, without its Rust source locations."""
    lines = str(exc).strip().splitlines()
    if not lines:
        return type(exc).__name__
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", lines[0]).strip()


class ZenohIO:
    def __init__(self, vehicle_id: str, options: ZenohOptions, wake):
        self.prefix = f"garbi/{vehicle_id}/"
        self.options = options
        self._wake = wake
        self.queries: queue.SimpleQueue = queue.SimpleQueue()
        try:
            self.session = zenoh.open(options.config())
        except ZenohSetupError:
            raise
        except Exception as exc:
            where = ", ".join(options.listen or options.connect) or "default endpoints"
            raise ZenohSetupError(f"cannot open Zenoh session on {where}: "
                                  f"{_one_line(exc)}") from exc
        try:
            s, p = self.session, self.prefix
            drop, block = zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK
            self.pub_image = s.declare_publisher(p + IMAGE, congestion_control=drop)
            self.pub_info = s.declare_publisher(p + INFO, congestion_control=block)
            self.pub_thrusters = s.declare_publisher(p + THRUSTERS, congestion_control=block)
            self.pub_state = s.declare_publisher(p + STATE, congestion_control=block)
            self.pub_step = s.declare_publisher(p + STEP, congestion_control=block)
            self.q_reset = s.declare_queryable(p + RESET, lambda q: self._enqueue(RESET, q))
            self.q_info = s.declare_queryable(p + INFO, lambda q: self._enqueue(INFO, q))
            self.token = s.liveliness().declare_token(p + ALIVE)
        except Exception:
            self.session.close()
            raise

    def _enqueue(self, kind: str, query) -> None:
        self.queries.put((kind, query))
        self._wake()

    def pending_queries(self):
        while True:
            try:
                yield self.queries.get_nowait()
            except queue.Empty:
                return

    def put_image(self, jpeg: bytes, attachment: dict) -> None:
        self.pub_image.put(jpeg, attachment=json.dumps(attachment).encode(),
                           encoding=zenoh.Encoding.IMAGE_JPEG)

    def put_json(self, publisher, payload: dict) -> None:
        publisher.put(json.dumps(payload).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)

    def close(self) -> None:
        # drop unanswered queries, then the token (so `alive` goes away), then the session
        for _kind, query in self.pending_queries():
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
