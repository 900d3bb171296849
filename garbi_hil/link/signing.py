"""MAVLink 2 message signing: the key file, outgoing time stamps, and the incoming check.

The key file holds the 32 raw key bytes, or else a text passphrase (UTF-8, surrounding
whitespace stripped) whose SHA-256 is the key, as MAVProxy's ``signing setup`` derives it.

The incoming check verifies the signature *before* it records the stream's time stamp.
pymavlink's own check records it first, so one forged packet with a junk signature and time
stamp 2^48-1 would make every later genuine packet of that (link id, system, component)
stream look replayed. Replay state lives in one :class:`ReplayGuard` per vehicle, shared by
all its transports, so a packet captured on one link is refused on every other.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from garbi_hil.errors import GarbiError

SIGNING_EPOCH_S = 1420070400
"""Signing time stamps count 10 us units from 2015-01-01T00:00:00Z."""
NEW_STREAM_MAX_AGE = 6_000_000
"""A stream's first message may be at most 60 s (in 10 us units) behind our clock."""
KEY_BYTES = 32

OK, BAD_SIGNATURE, REPLAYED = "ok", "bad_signature", "replayed"

_TIMESTAMP = struct.Struct("<IH")


class SigningKeyError(GarbiError, ValueError):
    """The signing key file is missing, unreadable, empty or neither raw key nor text."""


def timestamp_now() -> int:
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


def load_signing_key(path: str | os.PathLike) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key {path}: {exc.strerror}") from exc
    if len(data) == KEY_BYTES:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(f"signing key {path} is neither {KEY_BYTES} raw bytes nor a "
                              "text passphrase") from None
    if not text:
        raise SigningKeyError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


@dataclass
class ReplayGuard:
    """Newest accepted time stamp of each (link id, system, component) stream."""

    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    newest: int = 0
    """Newest time stamp seen or sent: the reference a new stream may not lag by 60 s."""


@dataclass
class SignatureCounts:
    good: int = 0
    bad_signature: int = 0
    replayed: int = 0


class Verifier:
    """Checks signed packets against one key and one vehicle-wide :class:`ReplayGuard`."""

    def __init__(self, key: bytes, guard: ReplayGuard | None = None):
        if len(key) != KEY_BYTES:
            raise SigningKeyError(f"a MAVLink signing key is {KEY_BYTES} bytes")
        self.key = key
        self.guard = guard if guard is not None else ReplayGuard()
        self.counts = SignatureCounts()

    def check(self, msgbuf: bytes | bytearray, src_system: int, src_component: int) -> str:
        """``OK``, ``BAD_SIGNATURE`` or ``REPLAYED`` for a whole signed packet."""
        buf = bytes(msgbuf)
        expected = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, buf[-6:]):
            self.counts.bad_signature += 1
            return BAD_SIGNATURE
        tlow, thigh = _TIMESTAMP.unpack(buf[-12:-6])
        timestamp = tlow | (thigh << 32)
        stream = (buf[-13], src_system, src_component)
        guard = self.guard
        last = guard.streams.get(stream)
        if last is not None and timestamp <= last:
            self.counts.replayed += 1
            return REPLAYED
        if last is None and timestamp + NEW_STREAM_MAX_AGE < max(guard.newest, timestamp_now()):
            self.counts.replayed += 1
            return REPLAYED
        guard.streams[stream] = timestamp
        guard.newest = max(guard.newest, timestamp)
        self.counts.good += 1
        return OK

    def outgoing_timestamp(self, current: int) -> int:
        """The time stamp to sign with next: never behind the wall clock or what was seen."""
        return max(current, self.guard.newest, timestamp_now())
