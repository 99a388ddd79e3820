"""In-process link model: device ↔ edge message delivery driven by bandwidth traces.

Each direction (up = device → edge, down = edge → device) is a FIFO serialiser: a message of B
bytes enqueued at time t starts when the previous one finished (or at t) and finishes when the
integral of capacity(t) × share / 8 from its start reaches B; it is delivered `delay_s` later.
Zero capacity (outages) stalls the queue. Time is the *sequence time* in seconds, advanced by
the caller with `advance(t_s)` (deterministic, no threads, faster than real time); messages a
callback sends during delivery are enqueued at that delivery time.

The trace object needs `capacity_bps(t)` and `segment_at(t) -> (bps, next change time)`
(traces.Trace). `InProcLink.device` / `.edge` are `wire.transport.Endpoint`s; the device's
`capacity_bps()` is the oracle: the raw uplink trace capacity now (before share).
"""

from __future__ import annotations

import fnmatch
import heapq
import itertools
import math
from collections.abc import Callable
from typing import Any, Protocol

Callback = Callable[[str, bytes], None]


class CapacityTrace(Protocol):
    """What the link model needs from a traces.Trace."""

    def capacity_bps(self, t_s: float) -> float:
        """Capacity at t_s, bit/s."""
        ...

    def segment_at(self, t_s: float) -> tuple[float, float]:
        """(capacity at t_s, time of the next change)."""
        ...


def finish_time(trace: CapacityTrace, share: float, start_s: float, nbytes: float,
                max_steps: int = 1_000_000) -> float:
    """Time at which `nbytes` started at `start_s` have been serialised (inf if never)."""
    t, left = float(start_s), float(nbytes)
    if left <= 0:
        return t
    for _ in range(max_steps):
        bps, nxt = trace.segment_at(t)
        rate = bps * share / 8.0          # bytes/s
        if nxt <= t:                      # a trace must always move forward
            return math.inf
        if rate > 0:
            can = rate * (nxt - t)
            if can >= left:
                return t + left / rate
            left -= can
        if math.isinf(nxt):
            return math.inf
        t = nxt
    return math.inf


class _Direction:
    def __init__(self, trace: CapacityTrace, share: float, delay_s: float, max_queue: int):
        self.trace, self.share, self.delay_s, self.max_queue = trace, share, delay_s, max_queue
        self.busy_until = 0.0
        self.in_flight: list[tuple[float, int]] = []   # (finish time, bytes), FIFO order
        self.sent_msgs = 0
        self.sent_bytes = 0
        self.rejected_full = 0

    def queued(self, now: float) -> int:
        self.in_flight = [(f, b) for f, b in self.in_flight if f > now]
        return sum(b for _, b in self.in_flight)


class _LinkEndpoint:
    """One side of an InProcLink (implements wire.transport.Endpoint)."""

    def __init__(self, link: InProcLink, out: _Direction, side: str):
        self._link, self._out, self.side = link, out, side
        self._subs: list[tuple[str, Callback]] = []
        self.received_msgs = 0
        self.received_bytes = 0
        self.closed = False

    def send(self, key: str, data: bytes) -> bool:
        """Enqueue at the link's current time; False if the queue would exceed max_queue."""
        if self.closed:
            return False
        return self._link._enqueue(self, key, bytes(data))

    def subscribe(self, key: str, callback: Callback) -> None:
        """Register callback(key, data) for keys matching `key` (`*` = one chunk, `**` any)."""
        self._subs.append((key, callback))

    def _deliver(self, key: str, data: bytes) -> None:
        if self.closed:
            return
        for pattern, cb in list(self._subs):
            if key_matches(pattern, key):
                self.received_msgs += 1
                self.received_bytes += len(data)
                cb(key, data)

    def queued_bytes(self) -> int:
        """Bytes not yet serialised onto the link in this endpoint's outgoing direction."""
        return self._out.queued(self._link.now)

    def capacity_bps(self) -> float | None:
        """Oracle: raw trace capacity of the outgoing direction at the link's time."""
        return float(self._out.trace.capacity_bps(self._link.now))

    def stats(self) -> dict[str, float]:
        """Counters of this endpoint."""
        return {"sent_msgs": self._out.sent_msgs, "sent_bytes": self._out.sent_bytes,
                "rejected_full": self._out.rejected_full, "received_msgs": self.received_msgs,
                "received_bytes": self.received_bytes}

    def close(self) -> None:
        """Stop delivering to this endpoint and refuse sends."""
        self.closed = True


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-like matching: `*` one chunk, `**` any number of chunks."""
    if pattern == key:
        return True
    pp, kk = pattern.split("/"), key.split("/")

    def m(i: int, j: int) -> bool:
        if i == len(pp):
            return j == len(kk)
        if pp[i] == "**":
            return any(m(i + 1, jj) for jj in range(j, len(kk) + 1))
        return j < len(kk) and fnmatch.fnmatchcase(kk[j], pp[i]) and m(i + 1, j + 1)

    return m(0, 0)


class InProcLink:
    """Trace-driven device ↔ edge link in sequence time (see module docstring)."""

    def __init__(self, up: CapacityTrace, down: CapacityTrace | None = None, share: float = 1.0,
                 delay_s: float = 0.02, max_queue_bytes: int = 4 << 20, t0_s: float = 0.0):
        if not 0 < share <= 1:
            raise ValueError(f"share {share}: must be in (0, 1]")
        if delay_s < 0:
            raise ValueError(f"delay_s {delay_s}: must be ≥ 0")
        self.now = float(t0_s)
        self._up = _Direction(up, share, delay_s, max_queue_bytes)
        self._down = _Direction(down if down is not None else up, share, delay_s,
                                max_queue_bytes)
        self.device = _LinkEndpoint(self, self._up, "device")
        self.edge = _LinkEndpoint(self, self._down, "edge")
        self._events: list[tuple[float, int, _LinkEndpoint, str, bytes]] = []
        self._seq = itertools.count()
        self.hooks: list[Callable[[float], None]] = []   # called after each advance

    def _enqueue(self, src: _LinkEndpoint, key: str, data: bytes) -> bool:
        d = src._out
        if d.queued(self.now) + len(data) > d.max_queue and d.in_flight:
            d.rejected_full += 1
            return False
        start = max(self.now, d.busy_until)
        fin = finish_time(d.trace, d.share, start, len(data))
        d.busy_until = fin
        d.in_flight.append((fin, len(data)))
        d.sent_msgs += 1
        d.sent_bytes += len(data)
        dst = self.edge if src is self.device else self.device
        if math.isfinite(fin):
            heapq.heappush(self._events, (fin + d.delay_s, next(self._seq), dst, key, data))
        return True

    def advance(self, t_s: float) -> int:
        """Deliver every message arriving at or before `t_s` (in arrival order); returns the
        number delivered. The link time ends at max(now, t_s)."""
        n = 0
        while self._events and self._events[0][0] <= t_s:
            t, _, dst, key, data = heapq.heappop(self._events)
            self.now = max(self.now, t)
            dst._deliver(key, data)
            n += 1
        self.now = max(self.now, float(t_s))
        for h in self.hooks:
            h(self.now)
        return n

    def pending(self) -> int:
        """Messages scheduled but not delivered yet."""
        return len(self._events)

    def next_arrival(self) -> float:
        """Arrival time of the next scheduled message (inf if none)."""
        return self._events[0][0] if self._events else math.inf

    def describe(self) -> dict[str, Any]:
        """Parameters, for run metadata."""
        return {"share": self._up.share, "delay_s": self._up.delay_s,
                "max_queue_bytes": self._up.max_queue}
