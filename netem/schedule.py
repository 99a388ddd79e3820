"""Trace scheduling for the router: which rate to apply when (pure, clock-injected).

`TraceClock` maps a monotonic wall clock (seconds) to trace time and implements
start/stop/seek. `DirectionSchedule` turns a trace (already scaled: time_scale, offset, loop)
and a link share into rate changes: `due(trace_t)` returns the change to apply now, if any.
The router calls it on every wake-up and sleeps until `next_change_trace_s` (converted to
wall time by the clock). Nothing here touches the system: tests drive it with a fake clock.

Outage policy (zero-capacity intervals, `applied_bps == 0`; carried out by `netem.router`):
nothing is delivered. HTB cannot run a class at ~0 without debt: one packet sent at a tiny
rate costs seconds of tokens, which stalls the link long after the outage (measured: 10 s
after a 1.5 s outage at 1 kbit/s). So the class keeps its rate and the leaf is swapped for a
zero-length droptail queue (what the shaper held is dropped, arrivals are dropped); on the
NFQUEUE path the delay stage holds arrivals in order up to the queue limit (in packets of
1514 B) and releases them when capacity returns, so short outages stall rather than drop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from traces import Trace


@dataclass
class TraceClock:
    """Trace time as a function of wall time; paused clocks hold their trace time."""

    trace_s: float = 0.0          # trace time at `wall_s` (the last start/stop/seek)
    wall_s: float = 0.0
    running: bool = False

    def now(self, wall_s: float) -> float:
        """Trace time at wall time `wall_s`."""
        return self.trace_s + (wall_s - self.wall_s if self.running else 0.0)

    def start(self, wall_s: float) -> None:
        """Resume advancing from the current trace time."""
        if not self.running:
            self.wall_s, self.running = wall_s, True

    def stop(self, wall_s: float) -> None:
        """Freeze the trace time (the router keeps applying the current rate)."""
        if self.running:
            self.trace_s, self.running = self.now(wall_s), False
            self.wall_s = wall_s

    def seek(self, wall_s: float, trace_s: float) -> None:
        """Jump to `trace_s` (≥ 0); running state unchanged."""
        if not (trace_s >= 0 and math.isfinite(trace_s)):
            raise ValueError(f"seek: trace time must be a finite number ≥ 0, got {trace_s!r}")
        self.trace_s, self.wall_s = trace_s, wall_s

    def wall_at(self, trace_s: float) -> float:
        """Wall time at which trace time `trace_s` is reached (inf if paused or never)."""
        if not self.running or not math.isfinite(trace_s):
            return math.inf
        return self.wall_s + (trace_s - self.trace_s)


@dataclass(frozen=True)
class RateChange:
    """One rate to apply: `applied_bps` on the link = share × `trace_bps` (0 = outage)."""

    direction: str
    trace_s: float
    interval: int | None       # index of the trace interval (None past a non-looping end)
    trace_bps: float           # capacity of the (time-scaled) trace, before the share
    applied_bps: float         # what the shaper is set to
    next_change_trace_s: float


class DirectionSchedule:
    """Rate changes for one direction ("up" or "down")."""

    def __init__(self, direction: str, trace: Trace, share: float = 1.0) -> None:
        if direction not in ("up", "down"):
            raise ValueError(f"direction {direction!r}: expected up or down")
        if not (share > 0 and math.isfinite(share)):
            raise ValueError(f"link share must be > 0, got {share!r}")
        self.direction, self.trace, self.share = direction, trace, share
        self.current: RateChange | None = None

    def rate_at(self, trace_s: float) -> RateChange:
        """The change that applies at trace time `trace_s` (does not alter state)."""
        bps, nxt = self.trace.segment_at(trace_s)
        return RateChange(
            direction=self.direction, trace_s=trace_s,
            interval=self.trace.interval_index(trace_s), trace_bps=bps,
            applied_bps=bps * self.share,
            next_change_trace_s=nxt,
        )

    def due(self, trace_s: float, force: bool = False) -> RateChange | None:
        """The change to apply at `trace_s`, or None while the current rate still holds.

        `force` (after a seek or a re-setup) always returns the rate at `trace_s`.
        """
        cur = self.current
        if not force and cur is not None and trace_s < cur.next_change_trace_s \
                and trace_s >= cur.trace_s:
            return None
        self.current = self.rate_at(trace_s)
        return self.current

    @property
    def next_change_trace_s(self) -> float:
        """Trace time of the next change (inf if none is scheduled)."""
        return math.inf if self.current is None else self.current.next_change_trace_s


def next_wake_wall(clock: TraceClock, schedules: list[DirectionSchedule],
                   now_wall: float, max_sleep_s: float) -> float:
    """Wall time of the next scheduled change across `schedules`, capped by `max_sleep_s`."""
    nxt = min((clock.wall_at(s.next_change_trace_s) for s in schedules), default=math.inf)
    return min(nxt, now_wall + max_sleep_s)
