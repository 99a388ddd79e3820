"""The `Trace` type: link capacity as a piecewise-constant function of time.

A trace is a sequence of intervals, interval i lasting `durations_s[i]` seconds at a constant
capacity of `bps[i]` bit/s, starting at `starts_s[i]` (the first at t = 0). Zero capacity is an
outage. Times are seconds since the start of the trace ("trace time"); with `loop=True` the
capacity repeats with period `duration_s`, without it the capacity is 0 outside
[0, duration_s). Before t = 0 the capacity is always 0.

Pure numpy, no I/O (readers live in `traces.readers`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Trace:
    """Piecewise-constant capacity. Arrays are float64; `starts_s` is derived from durations."""

    durations_s: np.ndarray
    bps: np.ndarray
    name: str = ""
    loop: bool = False
    starts_s: np.ndarray = field(init=False, repr=False)
    _cum_bytes: np.ndarray = field(init=False, repr=False)  # bytes before interval i, len n+1

    def __post_init__(self) -> None:
        d = np.ascontiguousarray(self.durations_s, dtype=np.float64).reshape(-1)
        b = np.ascontiguousarray(self.bps, dtype=np.float64).reshape(-1)
        if d.size == 0:
            raise ValueError(f"trace {self.name!r}: no intervals")
        if d.shape != b.shape:
            raise ValueError(f"trace {self.name!r}: {d.size} durations but {b.size} rates")
        if not np.all(np.isfinite(d)) or np.any(d <= 0):
            i = int(np.flatnonzero(~(np.isfinite(d) & (d > 0)))[0])
            raise ValueError(
                f"trace {self.name!r}: interval {i} has duration {d[i]!r} s (must be > 0)"
            )
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            i = int(np.flatnonzero(~(np.isfinite(b) & (b >= 0)))[0])
            raise ValueError(f"trace {self.name!r}: interval {i} has capacity {b[i]!r} bit/s")
        d.setflags(write=False)
        b.setflags(write=False)
        starts = np.concatenate(([0.0], np.cumsum(d)[:-1]))
        starts.setflags(write=False)
        cum = np.concatenate(([0.0], np.cumsum(d * b / 8.0)))
        cum.setflags(write=False)
        object.__setattr__(self, "durations_s", d)
        object.__setattr__(self, "bps", b)
        object.__setattr__(self, "starts_s", starts)
        object.__setattr__(self, "_cum_bytes", cum)

    # ------------------------------------------------------------------ basic queries
    @property
    def duration_s(self) -> float:
        """Length of one pass of the trace, seconds."""
        return float(self.starts_s[-1] + self.durations_s[-1])

    @property
    def total_bytes(self) -> float:
        """Bytes deliverable in one pass of the trace."""
        return float(self._cum_bytes[-1])

    def __len__(self) -> int:
        return int(self.durations_s.size)

    def _wrap(self, t_s: float) -> float | None:
        """Trace time folded into [0, duration) (loop), or None where the capacity is 0."""
        if t_s < 0:
            return None
        dur = self.duration_s
        if t_s >= dur:
            if not self.loop:
                return None
            t_s = math.fmod(t_s, dur)
        return t_s

    def interval_index(self, t_s: float) -> int | None:
        """Index of the interval containing trace time `t_s` (looped), None outside the trace."""
        w = self._wrap(t_s)
        if w is None:
            return None
        i = int(np.searchsorted(self.starts_s, w, side="right")) - 1
        return min(max(i, 0), len(self) - 1)

    def capacity_bps(self, t_s: float) -> float:
        """Capacity at trace time `t_s`, bit/s (0 in outages, before 0, after the end w/o loop)."""
        i = self.interval_index(t_s)
        return 0.0 if i is None else float(self.bps[i])

    def segment_at(self, t_s: float) -> tuple[float, float]:
        """(capacity bit/s at `t_s`, trace time of the next change) — the scheduler's step.

        The next change is `inf` after the end of a non-looping trace; before 0 it is 0.
        """
        if t_s < 0:
            return 0.0, 0.0
        i = self.interval_index(t_s)
        if i is None:
            return 0.0, math.inf
        period_start = t_s - (self._wrap(t_s) or 0.0)
        return float(self.bps[i]), period_start + float(self.starts_s[i] + self.durations_s[i])

    def cumulative_bytes(self, t_s: np.ndarray | float) -> np.ndarray:
        """Bytes deliverable from trace time 0 up to `t_s` (vectorised, honours loop)."""
        t = np.asarray(t_s, dtype=np.float64)
        dur = self.duration_s
        t = np.maximum(t, 0.0)
        if self.loop:
            n_pass = np.floor(t / dur)
            w = t - n_pass * dur
        else:
            n_pass = np.zeros_like(t)
            w = np.minimum(t, dur)
        i = np.clip(np.searchsorted(self.starts_s, w, side="right") - 1, 0, len(self) - 1)
        within = np.minimum(w - self.starts_s[i], self.durations_s[i])
        return n_pass * self.total_bytes + self._cum_bytes[i] + within * self.bps[i] / 8.0

    def bytes_between(self, t0_s: float, t1_s: float) -> float:
        """Integral of capacity/8 over [t0_s, t1_s], bytes (0 if t1 ≤ t0)."""
        if t1_s <= t0_s:
            return 0.0
        c = self.cumulative_bytes(np.array([t0_s, t1_s]))
        return float(c[1] - c[0])

    # ------------------------------------------------------------------ transforms
    def scaled(
        self,
        bandwidth: float = 1.0,
        time_scale: float = 1.0,
        offset_s: float = 0.0,
        loop: bool | None = None,
    ) -> Trace:
        """A transformed copy (this trace is unchanged).

        - `offset_s` (trace seconds of THIS trace, applied first): the result starts at that
          point; with loop the skipped head is appended at the end (a rotation), so the looped
          function is a pure time shift; without loop the head is dropped.
        - `bandwidth`: capacity × bandwidth (the SLAM share of the link, DESIGN §5).
        - `time_scale` s (DESIGN §5): s < 1 stretches time by 1/s and multiplies capacity by s,
          so bytes per interval are preserved (the trace follows a slowed-down sequence).
        - `loop`: None keeps this trace's setting.
        """
        if not (bandwidth >= 0 and math.isfinite(bandwidth)):
            raise ValueError(f"scaled: bandwidth must be a finite number ≥ 0, got {bandwidth!r}")
        if not (time_scale > 0 and math.isfinite(time_scale)):
            raise ValueError(f"scaled: time_scale must be a finite number > 0, got {time_scale!r}")
        if not (offset_s >= 0 and math.isfinite(offset_s)):
            raise ValueError(f"scaled: offset_s must be a finite number ≥ 0, got {offset_s!r}")
        new_loop = self.loop if loop is None else bool(loop)
        d, b = self.durations_s, self.bps
        if offset_s > 0:
            d, b = self._rotated(offset_s, new_loop)
        return Trace(
            durations_s=d / time_scale,
            bps=b * bandwidth * time_scale,
            name=self.name,
            loop=new_loop,
        )

    def _rotated(self, offset_s: float, loop: bool) -> tuple[np.ndarray, np.ndarray]:
        dur = self.duration_s
        if offset_s >= dur:
            if not loop:
                raise ValueError(
                    f"trace {self.name!r}: offset {offset_s} s is past its end ({dur:.3f} s)"
                    " and the trace does not loop"
                )
            offset_s = math.fmod(offset_s, dur)
        i = int(np.searchsorted(self.starts_s, offset_s, side="right")) - 1
        cut = offset_s - self.starts_s[i]
        tail_d = np.concatenate(([self.durations_s[i] - cut], self.durations_s[i + 1:]))
        tail_b = self.bps[i:]
        keep = tail_d > 1e-12
        tail_d, tail_b = tail_d[keep], tail_b[keep]
        if not loop:
            return tail_d, tail_b
        head_d = np.concatenate((self.durations_s[:i], [cut]))
        head_b = self.bps[: i + 1]
        keep = head_d > 1e-12
        return (np.concatenate((tail_d, head_d[keep])), np.concatenate((tail_b, head_b[keep])))

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict[str, float | int]:
        """Per-interval sample statistics in Mbit/s (as PROVENANCE.md defines them).

        mean/median/p5/p95/min/max are over the interval rates (one sample per interval, i.e.
        per log line for Ghent; numpy linear-interpolation percentiles); the time-weighted
        mean is total bits / duration; zero_intervals counts zero-capacity intervals.
        """
        mbps = self.bps / 1e6
        return {
            "duration_s": self.duration_s,
            "intervals": len(self),
            "mean_mbps": float(np.mean(mbps)),
            "median_mbps": float(np.median(mbps)),
            "p5_mbps": float(np.percentile(mbps, 5)),
            "p95_mbps": float(np.percentile(mbps, 95)),
            "min_mbps": float(np.min(mbps)),
            "max_mbps": float(np.max(mbps)),
            "time_weighted_mean_mbps": self.total_bytes * 8.0 / self.duration_s / 1e6,
            "zero_intervals": int(np.count_nonzero(self.bps == 0)),
        }
