"""The link-impairment model of ``garbi-netem``: what one direction of a link does to the
traffic (:class:`Impairment`, ``parse_impairment``), and the fate of each datagram or chunk
(:class:`Shaper`, counted in :class:`DirectionStats`).

Pure: no sockets, no clock of its own (times are handed in), one seeded ``random.Random``
per direction. What each knob means on UDP and on TCP, and how the proxy seeds each
direction: ``garbi_hil.rig.netem``, which applies it to real traffic.
"""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Impairment:
    """What one direction of a link does to the traffic. The defaults are a perfect link."""

    delay_ms: float = 0.0
    """Mean one-way delay [ms]."""
    jitter_ms: float = 0.0
    """Half-width of the uniform delay spread, or the std of the normal one [ms]."""
    distribution: str = "uniform"
    """``uniform``: delay + U(-jitter, +jitter), as netem; ``normal``: N(delay, jitter)."""
    loss: float = 0.0
    """Probability that a datagram is dropped (TCP: that a chunk is retransmitted)."""
    duplicate: float = 0.0
    """Probability that a datagram is sent twice (TCP: no effect)."""
    reorder: float = 0.0
    """Probability that a datagram (TCP: chunk) is held back ``reorder_ms`` longer."""
    reorder_ms: float = 20.0
    """Extra hold of a reordered datagram or chunk [ms]."""
    rto_ms: float = 200.0
    """TCP: extra latency of a "lost" chunk, the retransmission time-out [ms]."""
    outage_s: float = 0.0
    """Length of each outage [s]; 0: no outages."""
    outage_at_s: float = 10.0
    """Start of the first outage after the proxy starts [s]."""
    outage_every_s: float = 0.0
    """Period of the outages [s]; 0: a single outage."""

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "reorder_ms", "rto_ms", "outage_s", "outage_at_s",
                     "outage_every_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        for name in ("loss", "duplicate", "reorder"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
        if self.distribution not in ("uniform", "normal"):
            raise ValueError(f"distribution must be uniform or normal, got {self.distribution!r}")
        if self.outage_s and self.outage_every_s and self.outage_every_s <= self.outage_s:
            raise ValueError("outage_every_s must be longer than outage_s")

    def sample_delay_s(self, rng: random.Random) -> float:
        """One delay draw [s] (always exactly one draw from ``rng``)."""
        if self.distribution == "normal":
            ms = rng.gauss(self.delay_ms, self.jitter_ms)
        else:
            ms = self.delay_ms + self.jitter_ms * (2.0 * rng.random() - 1.0)
        return max(ms, 0.0) / 1000.0

    def outage_end(self, t: float) -> float | None:
        """If ``t`` (s since the proxy started) is inside an outage, when it ends."""
        if self.outage_s <= 0 or t < self.outage_at_s:
            return None
        since = t - self.outage_at_s
        if self.outage_every_s > 0:
            since %= self.outage_every_s
        elif since >= self.outage_s:
            return None
        return t - since + self.outage_s if since < self.outage_s else None

    def describe(self) -> str:
        if self == Impairment():
            return "perfect"
        parts = [f"delay {self.delay_ms:g}±{self.jitter_ms:g} ms"
                 + (" normal" if self.distribution == "normal" else "")]
        if self.loss:
            parts.append(f"loss {self.loss:.3g}")
        if self.duplicate:
            parts.append(f"dup {self.duplicate:.3g}")
        if self.reorder:
            parts.append(f"reorder {self.reorder:.3g} (+{self.reorder_ms:g} ms)")
        if self.loss or self.reorder:
            parts.append(f"tcp rto {self.rto_ms:g} ms")
        if self.outage_s:
            every = f" every {self.outage_every_s:g} s" if self.outage_every_s else ""
            parts.append(f"outage {self.outage_s:g} s at {self.outage_at_s:g} s{every}")
        return ", ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FIELDS = {f.name.replace("_", "-"): f for f in dataclasses.fields(Impairment)}


def parse_impairment(spec: str, base: Impairment | None = None) -> Impairment:
    """``"delay-ms=50,jitter-ms=20,loss=0.05"`` on top of ``base`` (names as the flags)."""
    changes: dict[str, Any] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip().replace("_", "-")
        if not sep or key not in FIELDS:
            raise ValueError(f"unknown impairment {item!r} (known: {', '.join(FIELDS)})")
        name = FIELDS[key].name
        if name == "distribution":
            changes[name] = value.strip()
        else:
            try:
                changes[name] = float(value)
            except ValueError:
                raise ValueError(f"{key} needs a number, got {value!r}") from None
    return dataclasses.replace(base or Impairment(), **changes)


@dataclass
class DirectionStats:
    """Counters of one direction (summed over sessions and connections of a flow)."""

    packets_in: int = 0
    packets_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    lost: int = 0
    """UDP: dropped by ``loss``; TCP: chunks retransmitted late."""
    outage_lost: int = 0
    """UDP: dropped in an outage; TCP: chunks held until an outage ended."""
    duplicated: int = 0
    reordered: int = 0
    send_errors: int = 0
    delay_ms_sum: float = 0.0
    delay_ms_max: float = 0.0

    def delivered(self, n: int, delay_s: float) -> None:
        self.packets_out += 1
        self.bytes_out += n
        ms = delay_s * 1000.0
        self.delay_ms_sum += ms
        self.delay_ms_max = max(self.delay_ms_max, ms)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["delay_ms_mean"] = self.delay_ms_sum / self.packets_out if self.packets_out else None
        del d["delay_ms_sum"]
        return d


class Shaper:
    """The fate of each packet or chunk of one direction: a seeded RNG and the impairment."""

    def __init__(self, impairment: Impairment, rng: random.Random, origin: float,
                 stats: DirectionStats):
        self.imp = impairment
        self.rng = rng
        self.origin = origin
        self.stats = stats
        self.last_due = 0.0  # TCP: the byte stream's delivery times never go back

    def _draws(self) -> tuple[float, float, float, float, float]:
        r = self.rng
        return (r.random(), r.random(), r.random(), self.imp.sample_delay_s(r),
                self.imp.sample_delay_s(r))

    def udp(self, now: float) -> list[float]:
        """Delivery times of this datagram's copies (empty: dropped)."""
        u_loss, u_dup, u_reorder, d1, d2 = self._draws()
        imp = self.imp
        if imp.outage_end(now - self.origin) is not None:
            self.stats.outage_lost += 1
            return []
        if u_loss < imp.loss:
            self.stats.lost += 1
            return []
        if u_reorder < imp.reorder:
            self.stats.reordered += 1
            d1 += imp.reorder_ms / 1000.0
        times = [now + d1]
        if u_dup < imp.duplicate:
            self.stats.duplicated += 1
            times.append(now + d2)
        return times

    def tcp(self, now: float) -> float:
        """Delivery time of this chunk, never before the previous chunk's."""
        u_loss, u_dup, u_reorder, d1, _ = self._draws()
        imp = self.imp
        due = now + d1
        if u_loss < imp.loss:
            self.stats.lost += 1
            due += imp.rto_ms / 1000.0
        if u_reorder < imp.reorder:
            self.stats.reordered += 1
            due += imp.reorder_ms / 1000.0
        if u_dup < imp.duplicate:
            self.stats.duplicated += 1
        # Sent during an outage, or due while one lasts: retransmitted when it ends.
        for t in (now, due):
            end = imp.outage_end(t - self.origin)
            if end is not None:
                self.stats.outage_lost += 1
                due = max(due, self.origin + end + d1)
                break
        due = max(due, self.last_due)
        self.last_due = due
        return due
