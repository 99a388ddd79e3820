"""Router scheduling against a fake clock, tc command generation, fidelity evaluation (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from netem import tc
from netem.fidelity import evaluate_intervals
from netem.schedule import DirectionSchedule, TraceClock, next_wake_wall
from traces import Trace

TR = Trace(np.array([0.5, 1.0, 1.0, 0.25]), np.array([8e6, 0.0, 24e6, 4e6]), loop=True)


def simulate(sched: DirectionSchedule, clock: TraceClock, t_end: float,
             events: dict[float, tuple[str, float]] | None = None) -> list[tuple[float, float]]:
    """Drive the router's loop with a fake wall clock: wake at each scheduled change."""
    now, force, applied = 0.0, True, []
    events = dict(events or {})
    while now < t_end:
        ch = sched.due(clock.now(now), force)
        force = False
        if ch is not None:
            applied.append((round(now, 9), ch.applied_bps))
        wake = next_wake_wall(clock, [sched], now, 0.5)
        ev = min((t for t in events if now < t <= wake), default=None)
        if ev is not None:
            cmd, arg = events.pop(ev)
            now = ev
            if cmd == "stop":
                clock.stop(now)
            elif cmd == "start":
                clock.start(now)
            else:
                clock.seek(now, arg)
            force = cmd == "seek"
            continue
        now = wake
    return applied


def test_changes_follow_trace_with_share_and_outage_floor() -> None:
    clock = TraceClock()
    clock.start(0.0)
    s = DirectionSchedule("up", TR, share=0.5)
    got = simulate(s, clock, 5.5)
    want = [(0.0, 4e6), (0.5, 0.0), (1.5, 12e6), (2.5, 2e6),
            (2.75, 4e6), (3.25, 0.0), (4.25, 12e6), (5.25, 2e6)]
    assert [t for t, _ in got] == pytest.approx([t for t, _ in want])
    assert [r for _, r in got] == pytest.approx([r for _, r in want])


def test_stop_holds_rate_start_resumes_seek_jumps() -> None:
    clock = TraceClock()
    clock.start(0.0)
    s = DirectionSchedule("down", TR)
    got = simulate(s, clock, 4.0, {0.2: ("stop", 0.0), 1.2: ("start", 0.0),
                                   2.0: ("seek", 1.6)})
    # stopped at trace 0.2 for 1 s: the 0.5 s change happens at wall 1.5, not 0.5;
    # at wall 2.0 seek to trace 1.6 (24 Mbit/s) → next change at trace 2.5 = wall 2.9
    times = [t for t, _ in got]
    rates = [r for _, r in got]
    assert times[:4] == pytest.approx([0.0, 1.5, 2.0, 2.9])
    assert rates[:4] == pytest.approx([8e6, 0.0, 24e6, 4e6])


def test_clock_paused_never_wakes_and_seek_validates() -> None:
    c = TraceClock()
    assert c.wall_at(1.0) == math.inf and c.now(100.0) == 0.0
    with pytest.raises(ValueError, match="seek"):
        c.seek(0.0, -1.0)
    c.start(10.0)
    assert c.now(12.5) == pytest.approx(2.5) and c.wall_at(3.0) == pytest.approx(13.0)


def test_non_looping_trace_ends_in_outage() -> None:
    s = DirectionSchedule("up", TR.scaled(loop=False))
    ch = s.due(10.0)
    assert ch is not None and ch.trace_bps == 0 and ch.applied_bps == 0.0
    assert ch.next_change_trace_s == math.inf


def test_tc_commands_always_carry_all_class_parameters() -> None:
    line = tc.htb_change_cmd("eth1", 41.5e6)
    for word in ("rate 41500000bit", "ceil 41500000bit", "burst", "cburst", "quantum 1514"):
        assert word in line
    setup = tc.htb_setup_cmds("eth1", 1e6, 30000)
    assert any(" u32 " in c for c in setup) and not any("matchall" in c for c in setup)
    assert "bfifo limit 30000" in setup[2]
    assert tc.queue_limit_bytes(40e6, 200) == 1_000_000
    assert tc.queue_limit_bytes(1e3, 200) == tc.MIN_QUEUE_BYTES
    assert tc.burst_bytes(1e3) == 2 * tc.MTU_FRAME


def _rec(i: int, t0: float, dur: float, bps: float, got: float, wall0: float) -> dict:
    return {"direction": "up", "interval": i, "trace_t_start": t0, "trace_t_end": t0 + dur,
            "wall_start": wall0, "wall_end": wall0 + dur, "window_s": dur, "trace_bps": bps,
            "bytes": got}


def test_evaluate_intervals() -> None:
    tr = Trace(np.array([1.0, 1.0, 1.0]), np.array([8e6, 0.0, 16e6]))
    recs = [_rec(0, 0.0, 1.0, 8e6, 1.01e6, 100.0), _rec(1, 1.0, 1.0, 0.0, 3000, 101.0),
            _rec(2, 2.0, 1.0, 16e6, 1.98e6, 102.0)]
    ev = evaluate_intervals(recs, tr, 1.0, 100.0, 103.0)
    assert ev["intervals"] == 2
    assert ev["mean_abs_err_pct"] == pytest.approx(1.0)
    assert ev["outage_bytes_leaked"] == 3000
    assert ev["utilisation"] == pytest.approx(2.99e6 / 3e6)
    assert evaluate_intervals(recs, tr, 1.0, 100.5, 103.0)["intervals"] == 1


def test_control_commands_validated() -> None:
    from netem.control import check_command

    assert check_command({"cmd": "seek", "t_s": 3.5})["t_s"] == 3.5
    assert check_command({"cmd": "stop"}) == {"cmd": "stop"}
    for bad in (None, {"cmd": "jump"}, {"cmd": "seek"}, {"cmd": "seek", "t_s": -1},
                {"cmd": "seek", "t_s": True}, ["start"]):
        with pytest.raises(ValueError):
            check_command(bad)
