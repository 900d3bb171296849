"""A live Foxglove view of a dive: the dive log's channels, served over WebSocket as written.

``LiveView`` has the dive-log writer's three write calls, so the agent (and the emulator,
for ground truth) can hand every record to both. Each topic becomes one channel of the
Foxglove SDK's WebSocket server with the same encoding and schema as in the MCAP file:
JSON with the log's JSON Schema, protobuf with the message's file descriptor set. What a
pilot sees in Foxglove during the dive is what the review tools read afterwards.

The server runs on the SDK's own threads; a write is a non-blocking hand-off to it. A view
that nobody watches costs a dictionary lookup per record. Writes never raise: a live view
must not end a dive (errors are counted in ``dropped``).

Viewers do not reach the SDK's server directly: it listens on a free loopback port, and
``ViewerFront`` (our own ``websockets`` listener, on its own thread) takes the viewers at
``HOST:PORT`` and relays each one to it, every message unchanged. The front is there for
what the SDK does not offer: it speaks both names of the protocol (``foxglove.sdk.v1``, the
only one the SDK accepts, and ``foxglove.websocket.v1``, which Lichtblick and older Foxglove
Studio builds offer; the two are the same protocol), and it bounds what a viewer can take.
At most ``MAX_VIEWERS`` connections are open, handshaking or not (a further one is closed on
accept), so the viewers hold at most three times that many of the process's descriptors
(each connection, and both ends of its relay) and the dive keeps the rest. A viewer's
message is at most ``MAX_VIEWER_MESSAGE`` bytes, and beyond a burst it may send
``VIEWER_MESSAGES_PER_S`` a second. A subscription reaches the SDK only for a channel
advertised to that viewer, once (the SDK logs every unknown channel id on stderr, so one
message of unknown ids would flood the log and stall the server). Everything refused is
counted (``ViewerFront.refused``) and told in one line when the view closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import resource
import sys
import threading
import time
from collections import Counter
from typing import Any

from mcap_protobuf.schema import build_file_descriptor_set

from garbi_hil.contract.log_topics import encode_record, finite, json_schema_for

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
"""What the front accepts, preferred first: the SDK's name and the older one (the same
protocol); the SDK itself is always spoken to as ``foxglove.sdk.v1``."""
MAX_VIEWERS = 16
"""Open viewer connections at most, counted from accept (a handshake that never comes
holds one for ``HANDSHAKE_S``); each takes three descriptors: its own and both ends of its
relay to the SDK."""
MAX_VIEWER_MESSAGE = 16 * 1024
"""Bytes in a viewer's message at most (a subscription to each of the agent's channels,
in one message, is about 1.5 kB); a bigger one closes its connection (WebSocket code
1009)."""
VIEWER_BURST = 100
VIEWER_MESSAGES_PER_S = 20
"""A viewer's messages: a burst of ``VIEWER_BURST`` (Foxglove subscribes to each topic of
a layout in a message of its own), then this many a second; the rest are dropped."""
HANDSHAKE_S = 5.0
"""Time a new connection has to complete its WebSocket handshake."""


class LiveViewError(Exception):
    """The server could not start (port in use, bad address, SDK missing)."""


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``HOST`` (port 8765)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        return text or "127.0.0.1", DEFAULT_PORT
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise LiveViewError(f"bad --foxglove address {text!r}: expected HOST:PORT")
    return host or "127.0.0.1", int(port)


def raise_descriptor_limit() -> int:
    """Raise this process's soft limit on open descriptors to its hard limit (the shell's
    ``ulimit -n`` is often 1024 of a far higher hard limit); returns the soft limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):  # RLIM_INFINITY refused: keep what there is
            pass
    return soft


class LiveView:
    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 name: str = "garbi-hil"):
        try:
            import foxglove
        except ImportError as exc:
            raise LiveViewError("the live view needs foxglove-sdk") from exc
        raise_descriptor_limit()
        self._foxglove = foxglove
        self._context = foxglove.Context()
        self.name = name
        try:
            self._server = foxglove.start_server(name=name, host="127.0.0.1", port=0,
                                                 context=self._context)
        except Exception as exc:  # the SDK raises RuntimeError when it cannot listen
            raise LiveViewError(f"cannot serve Foxglove on {host}:{port}: "
                                f"{str(exc).splitlines()[0] if str(exc) else exc}") from exc
        try:
            self.front = ViewerFront(host, port, self._server.port)
        except LiveViewError:
            self._server.stop()
            raise
        self.host = host
        self.port = self.front.port
        self._channels: dict[str, Any] = {}
        self.sent = 0
        self.dropped = 0
        self.closed = False

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wants(self, topic: str) -> bool:
        """Whether a record on ``topic`` would reach anyone: true until its channel exists
        (the first record advertises it), then only while a viewer subscribes. A writer
        that must build its records can skip the ones nobody watches."""
        channel = self._channels.get(topic)
        return channel is None or channel.has_sinks()

    def _channel(self, topic: str, encoding: str, schema_name: str, schema_encoding: str,
                 schema_data: bytes):
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._foxglove.Schema(name=schema_name, encoding=schema_encoding,
                                           data=schema_data)
            channel = self._foxglove.Channel(topic, schema=schema, message_encoding=encoding,
                                             context=self._context)
            self._channels[topic] = channel
        return channel

    def _log(self, channel, data: bytes, log_time_ns: int | None) -> None:
        try:
            channel.log(data, log_time=log_time_ns)
            self.sent += 1
        except Exception:  # noqa: BLE001 - a viewer's trouble must never end a dive
            self.dropped += 1

    def write_json(self, topic: str, obj: dict[str, Any], log_time_ns: int | None = None,
                   publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        self.write_json_bytes(topic, encode_record(obj), obj, log_time_ns)

    def write_json_bytes(self, topic: str, data: bytes, example: dict[str, Any],
                         log_time_ns: int | None = None,
                         publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        channel = self._channels.get(topic)
        if channel is None:
            name = topic.strip("/").replace("/", ".")
            channel = self._channel(topic, "json", name, "jsonschema",
                                    json.dumps(json_schema_for(finite(example), name)).encode())
        self._log(channel, data, log_time_ns)

    def write_proto(self, topic: str, message: Any, log_time_ns: int | None = None,
                    publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        channel = self._channels.get(topic)
        if channel is None:
            fds = build_file_descriptor_set(type(message)).SerializeToString()
            channel = self._channel(topic, "protobuf", message.DESCRIPTOR.full_name,
                                    "protobuf", fds)
        self._log(channel, message.SerializeToString(), log_time_ns)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.front.close()
            try:
                self._server.stop()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
            if self.front.refused:
                told = ", ".join(f"{n} {what}" for what, n in sorted(self.front.refused.items()))
                print(f"{self.name}: live view refused {told}", file=sys.stderr, flush=True)


_QUIET = logging.getLogger("garbi_hil.live_view.websockets")
_QUIET.addHandler(logging.NullHandler())
_QUIET.propagate = False  # a viewer's failed handshake is counted, not logged


class ViewerFront:
    """Takes viewers at ``host:port`` and relays each to the SDK's server on the loopback
    ``upstream_port``, within the bounds above, on an asyncio loop of its own thread."""

    def __init__(self, host: str, port: int, upstream_port: int):
        from websockets.asyncio.server import ServerConnection, serve

        self.refused: Counter[str] = Counter()
        """What was turned away: ``connections over the limit``, ``oversized messages``,
        ``messages over the rate``, ``unknown channel ids`` (subscriptions to a channel not
        advertised to that viewer, or already subscribed, or malformed) and ``other
        messages`` (anything but a subscribe or an unsubscribe, junk included)."""
        self.viewers = 0
        """Connections open now (the loop's thread counts them)."""
        self._upstream = f"ws://127.0.0.1:{upstream_port}"
        front = self

        class Viewer(ServerConnection):
            def connection_made(self, transport) -> None:
                super().connection_made(transport)
                self.counted = front.viewers < MAX_VIEWERS
                if self.counted:
                    front.viewers += 1
                else:  # closed before it costs more than a moment's descriptor
                    front.refused["connections over the limit"] += 1
                    transport.abort()

            def connection_lost(self, exc) -> None:
                if getattr(self, "counted", False):
                    front.viewers -= 1
                    self.counted = False
                super().connection_lost(exc)

        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="garbi-live-view",
                                        daemon=True)
        self._thread.start()

        async def start():
            return await serve(self._relay, host, port, subprotocols=list(SUBPROTOCOLS),
                               max_size=MAX_VIEWER_MESSAGE, compression=None,
                               open_timeout=HANDSHAKE_S, close_timeout=1.0,
                               create_connection=Viewer, logger=_QUIET)
        try:
            self._server = asyncio.run_coroutine_threadsafe(start(), self._loop).result(10)
        except Exception as exc:  # noqa: BLE001 - an address in use, a bad host name
            self._stop_loop()
            raise LiveViewError(f"cannot serve Foxglove on {host}:{port}: "
                                f"{str(exc).splitlines()[0] if str(exc) else exc}") from exc
        self.port = self._server.sockets[0].getsockname()[1]

    def refusals(self) -> dict[str, int]:
        """``refused`` as a plain dict, safe from any thread (one C-level copy under the
        GIL, while the loop's thread may be counting)."""
        return dict(self.refused)

    async def _relay(self, viewer) -> None:
        from websockets.asyncio.client import connect

        try:
            # the SDK's server keeps streaming after a close frame: do not wait long for it
            async with connect(self._upstream, subprotocols=[SUBPROTOCOLS[0]], max_size=None,
                               compression=None, open_timeout=HANDSHAKE_S, close_timeout=0.5,
                               ping_interval=None, logger=_QUIET) as sdk:
                advertised: set[int] = set()
                to_viewer = asyncio.create_task(self._to_viewer(sdk, viewer, advertised))
                try:
                    await self._to_sdk(viewer, sdk, advertised)
                finally:
                    to_viewer.cancel()
                    with contextlib.suppress(BaseException):
                        await to_viewer
        except Exception:  # noqa: BLE001 - either side went away: the relay ends
            pass
        if getattr(viewer.protocol.close_sent, "code", None) == 1009:  # message too big
            self.refused["oversized messages"] += 1

    @staticmethod
    async def _to_viewer(sdk, viewer, advertised: set[int]) -> None:
        """The SDK's messages as they are; the channel ids advertised on the way are noted.
        A slow viewer holds this back, and the SDK drops that viewer's oldest data."""
        try:
            async for message in sdk:
                if isinstance(message, str):
                    control = json.loads(message)
                    if control.get("op") == "advertise":
                        advertised.update(c["id"] for c in control["channels"])
                    elif control.get("op") == "unadvertise":
                        advertised.difference_update(control["channelIds"])
                await viewer.send(message)
        finally:  # however the SDK's side ended, the viewer's ends too (and frees its place)
            await viewer.close()

    async def _to_sdk(self, viewer, sdk, advertised: set[int]) -> None:
        """A viewer's subscribe and unsubscribe, cut to what the SDK knows: channels
        advertised to it, each once, and its own subscription ids."""
        subscribed: dict[int, int] = {}  # subscription id -> channel id
        allowance, last = float(VIEWER_BURST), time.monotonic()
        async for message in viewer:
            now = time.monotonic()
            allowance = min(VIEWER_BURST, allowance + (now - last) * VIEWER_MESSAGES_PER_S)
            last = now
            if allowance < 1:
                self.refused["messages over the rate"] += 1
                continue
            allowance -= 1
            forward = self._cut(message, advertised, subscribed)
            if forward is not None:
                await sdk.send(forward)

    def _cut(self, message, advertised: set[int], subscribed: dict[int, int]) -> str | None:
        try:
            request = json.loads(message) if isinstance(message, str) else None
            op = request.get("op") if isinstance(request, dict) else None
        except (ValueError, RecursionError):  # not JSON, or nested too deep to parse
            op = None
        if op == "subscribe" and isinstance(request.get("subscriptions"), list):
            asked = request["subscriptions"]
            for sub_id in [s for s, c in subscribed.items() if c not in advertised]:
                del subscribed[sub_id]  # the channel went away, and the SDK's subscription
            watched = set(subscribed.values())
            kept = []
            for sub in asked:
                sub_id = sub.get("id") if isinstance(sub, dict) else None
                channel = sub.get("channelId") if isinstance(sub, dict) else None
                if (type(sub_id) is int and type(channel) is int and channel in advertised
                        and channel not in watched and sub_id not in subscribed
                        and 0 <= sub_id < 2**32):
                    subscribed[sub_id] = channel
                    watched.add(channel)
                    kept.append({"id": sub_id, "channelId": channel})
            if len(kept) < len(asked):
                self.refused["unknown channel ids"] += len(asked) - len(kept)
            return json.dumps({"op": "subscribe", "subscriptions": kept}) if kept else None
        if op == "unsubscribe" and isinstance(request.get("subscriptionIds"), list):
            ids = [i for i in request["subscriptionIds"]
                   if type(i) is int and subscribed.pop(i, None) is not None]
            return json.dumps({"op": "unsubscribe", "subscriptionIds": ids}) if ids else None
        self.refused["other messages"] += 1  # the SDK advertises no capability that needs one
        return None

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._loop.close()

    def close(self) -> None:
        async def stop():
            self._server.close()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(3.0):
                    await self._server.wait_closed()
        try:
            asyncio.run_coroutine_threadsafe(stop(), self._loop).result(5.0)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        self._stop_loop()


class Tee:
    """Hands every record to the dive log and, if there is one, the live view, with one
    time stamp for both."""

    def __init__(self, log, live: LiveView | None):
        self.log, self.live = log, live

    def write_json(self, topic: str, obj: dict[str, Any], log_time_ns: int | None = None,
                   publish_time_ns: int | None = None, **schema: Any) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.log.write_json(topic, obj, t, publish_time_ns, **schema)
        if self.live is not None:
            self.live.write_json(topic, obj, t, publish_time_ns)

    def write_json_bytes(self, topic: str, data: bytes, example: dict[str, Any],
                         log_time_ns: int, publish_time_ns: int | None = None) -> None:
        self.log.write_json_bytes(topic, data, example, log_time_ns, publish_time_ns)
        if self.live is not None:
            self.live.write_json_bytes(topic, data, example, log_time_ns, publish_time_ns)

    def write_proto(self, topic: str, message: Any, log_time_ns: int | None = None,
                    publish_time_ns: int | None = None) -> None:
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self.log.write_proto(topic, message, t, publish_time_ns)
        if self.live is not None:
            self.live.write_proto(topic, message, t, publish_time_ns)

    def __getattr__(self, name: str):  # flush, finish, add_metadata, ... go to the log
        return getattr(self.log, name)
