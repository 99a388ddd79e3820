"""Trace properties: scaling, time-scale, offset, loop (hypothesis, modest)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from traces import Trace, load_trace

durations = st.lists(st.floats(0.05, 3.0), min_size=1, max_size=12)


@st.composite
def traces(draw: st.DrawFn) -> Trace:
    d = draw(durations)
    rates = draw(st.lists(st.one_of(st.just(0.0), st.floats(1e3, 1e8)),
                          min_size=len(d), max_size=len(d)))
    return Trace(np.array(d), np.array(rates), name="h", loop=draw(st.booleans()))


@settings(max_examples=40, deadline=None)
@given(traces(), st.floats(0.0, 5.0), st.floats(0.0, 30.0), st.floats(0.0, 30.0))
def test_scale_multiplies_bytes(tr: Trace, k: float, a: float, b: float) -> None:
    t0, t1 = min(a, b), max(a, b)
    assert tr.scaled(bandwidth=k).bytes_between(t0, t1) == pytest.approx(
        k * tr.bytes_between(t0, t1), rel=1e-9, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(traces(), st.floats(0.1, 4.0), st.floats(0.0, 30.0), st.floats(0.0, 30.0))
def test_time_scale_preserves_bytes_per_trace_second(tr: Trace, s: float, a: float,
                                                     b: float) -> None:
    t0, t1 = min(a, b), max(a, b)
    ts = tr.scaled(time_scale=s)
    assert ts.duration_s == pytest.approx(tr.duration_s / s)
    assert ts.bytes_between(t0 / s, t1 / s) == pytest.approx(tr.bytes_between(t0, t1),
                                                             rel=1e-9, abs=1e-3)
    mid = (t0 + t1) / 2
    assert ts.capacity_bps(mid / s) == pytest.approx(s * tr.capacity_bps(mid), rel=1e-9) or \
        _near_boundary(tr, mid)


def _near_boundary(tr: Trace, t: float) -> bool:
    w = math.fmod(t, tr.duration_s)
    return bool(np.min(np.abs(np.concatenate((tr.starts_s, [tr.duration_s])) - w)) < 1e-6)


@settings(max_examples=40, deadline=None)
@given(traces(), st.floats(0.0, 20.0), st.floats(0.0, 20.0), st.floats(0.0, 20.0))
def test_offset_is_a_time_shift(tr: Trace, off: float, a: float, b: float) -> None:
    looped = tr.scaled(loop=True)
    sh = looped.scaled(offset_s=off)
    t0, t1 = min(a, b), max(a, b)
    assert sh.duration_s == pytest.approx(tr.duration_s)
    assert sh.bytes_between(t0, t1) == pytest.approx(looped.bytes_between(t0 + off, t1 + off),
                                                     rel=1e-7, abs=1e-3)


@settings(max_examples=30, deadline=None)
@given(traces(), st.floats(0.0, 50.0))
def test_loop_periodic_and_no_loop_ends(tr: Trace, t: float) -> None:
    lp, nl = tr.scaled(loop=True), tr.scaled(loop=False)
    D = tr.duration_s
    assert lp.capacity_bps(t + D) == lp.capacity_bps(t) or _near_boundary(tr, t)
    assert nl.capacity_bps(D + t + 1e-9) == 0.0
    assert nl.bytes_between(0, D + t) == pytest.approx(tr.total_bytes)
    assert lp.bytes_between(0, 3 * D) == pytest.approx(3 * tr.total_bytes)
    assert lp.capacity_bps(-1.0) == 0.0


def test_segment_at_steps_through_intervals() -> None:
    tr = Trace(np.array([1.0, 2.0]), np.array([8e6, 0.0]), loop=True)
    assert tr.segment_at(0.5) == (8e6, 1.0)
    assert tr.segment_at(1.0) == (0.0, 3.0)
    assert tr.segment_at(3.2) == (8e6, 4.0)
    assert tr.scaled(loop=False).segment_at(3.5) == (0.0, math.inf)


def test_bad_arguments() -> None:
    tr = load_trace("foot5")
    with pytest.raises(ValueError, match="time_scale"):
        tr.scaled(time_scale=0)
    with pytest.raises(ValueError, match="past its end"):
        tr.scaled(offset_s=1e4, loop=False)
    with pytest.raises(ValueError, match="capacity"):
        Trace(np.array([1.0]), np.array([-1.0]))
    with pytest.raises(ValueError, match="duration"):
        Trace(np.array([0.0]), np.array([1.0]))
