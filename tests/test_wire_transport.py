"""The in-process link model and the Zenoh endpoint/telemetry sink (loopback sessions)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from traces import Trace
from wire import keys
from wire.inproc import InProcLink, finish_time, key_matches
from wire.schemas import decode_telemetry
from wire.telemetry import ListSink, ZenohTelemetrySink


def _trace(durations, mbps) -> Trace:
    return Trace(np.array(durations, float), np.array(mbps, float) * 1e6)


def test_finish_time_integrates_capacity_and_stalls_in_outages() -> None:
    tr = _trace([10, 4, 10], [0.8, 0.0, 0.8])          # 100 kB/s, 4 s outage, 100 kB/s
    assert finish_time(tr, 1.0, 0.0, 100_000) == pytest.approx(1.0)
    assert finish_time(tr, 1.0, 9.5, 100_000) == pytest.approx(14.5)   # 50 kB, stall, 50 kB
    assert finish_time(tr, 0.5, 0.0, 100_000) == pytest.approx(2.0)    # share halves the rate
    assert finish_time(tr, 1.0, 23.0, 200_000) == float("inf")          # trace ends


def test_link_is_fifo_delayed_and_bounded() -> None:
    tr = _trace([100], [0.8])
    link = InProcLink(tr, tr, share=1.0, delay_s=0.05, max_queue_bytes=120_000)
    got: list[tuple[float, bytes]] = []
    link.edge.subscribe("slam/*/kf/up", lambda k, d: got.append((link.now, d[:1])))
    assert link.device.send("slam/dev0/kf/up", b"a" * 50_000)
    assert link.device.send("slam/dev0/kf/up", b"b" * 50_000)
    assert not link.device.send("slam/dev0/kf/up", b"c" * 50_000)   # would exceed the queue
    assert link.device.queued_bytes() == 100_000
    assert link.device.capacity_bps() == pytest.approx(0.8e6)
    link.advance(0.56)
    assert [d for _, d in got] == [b"a"]
    link.advance(2.0)
    assert [d for _, d in got] == [b"a", b"b"]
    assert got[0][0] == pytest.approx(0.55) and got[1][0] == pytest.approx(1.05)
    assert link.device.stats()["rejected_full"] == 1


def test_replies_are_sent_at_delivery_time() -> None:
    tr = _trace([100], [8.0])
    link = InProcLink(tr, tr, share=1.0, delay_s=0.01)
    link.edge.subscribe("slam/*/kf/up", lambda k, d: link.edge.send(keys.ack("dev0"), b"ok"))
    seen: list[float] = []
    link.device.subscribe(keys.ack("dev0"), lambda k, d: seen.append(link.now))
    link.device.send(keys.kf_up("dev0"), b"x" * 10_000)
    link.advance(5.0)
    assert seen and seen[0] == pytest.approx(0.01 + 0.01 + 0.01 + 2 / 1e6, abs=1e-6)


def test_key_matching() -> None:
    assert key_matches("slam/*/kf/up", "slam/dev0/kf/up")
    assert not key_matches("slam/*/kf/up", "slam/dev0/map/ack")
    assert key_matches("telemetry/**", "telemetry/edge/dev0/pose")


def test_list_sink_validates() -> None:
    sink = ListSink("device", "dev0")
    sink.emit("bytes", 1.0, {"direction": "up", "bytes": np.int64(5), "window_s": 1.0})
    assert sink.of_kind("bytes")[0].payload["bytes"] == 5
    with pytest.raises(ValueError):
        sink.emit("pose", 1.0, {"frame": 1})


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_zenoh_endpoint_and_telemetry_on_loopback() -> None:
    from wire.session import open_session
    from wire.transport import ZenohEndpoint

    ep = f"tcp/127.0.0.1:{_port()}"
    a = open_session([ep], [])
    b = open_session([], [ep])
    try:
        ea, eb = ZenohEndpoint(a), ZenohEndpoint(b, max_queue_bytes=300_000)
        got: list[bytes] = []
        tel: list[bytes] = []
        ea.subscribe("slam/*/kf/up", lambda k, d: got.append(d))
        a.declare_subscriber("telemetry/**", lambda s: tel.append(s.payload.to_bytes()))
        time.sleep(0.5)
        payloads = [bytes([i]) * 100_000 for i in range(5)]
        accepted = [eb.send(keys.kf_up("dev0"), p) for p in payloads]
        assert accepted.count(True) >= 3        # bounded queue: some may be refused
        assert eb.flush(10.0)
        sink = ZenohTelemetrySink(b, "device", "dev0")
        sink.emit("counter", 0.5, {"name": "x", "value": 1})
        deadline = time.time() + 5
        while (len(got) < accepted.count(True) or not tel) and time.time() < deadline:
            time.sleep(0.05)
        assert got == [p for p, ok in zip(payloads, accepted, strict=True) if ok]
        assert decode_telemetry(tel[0]).payload == {"name": "x", "value": 1}
        assert eb.stats()["sent_bytes"] == 100_000 * accepted.count(True)
        ea.close()
        eb.close()
    finally:
        b.close()
        a.close()


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0.1, 5.0), st.sampled_from([0.0, 0.2, 1.0, 3.0])),
                min_size=1, max_size=8),
       st.lists(st.integers(1, 200_000), min_size=1, max_size=12),
       st.floats(0.05, 1.0))
def test_link_delivers_fifo_at_the_trace_rate(segs, sizes, share) -> None:
    durations = [d for d, _ in segs] + [1000.0]
    tr = Trace(np.array(durations), np.array([m * 1e6 for _, m in segs] + [1e6]))
    link = InProcLink(tr, tr, share=share, delay_s=0.01, max_queue_bytes=1 << 30)
    got: list[tuple[float, int]] = []
    link.edge.subscribe("k", lambda k, d: got.append((link.now, len(d))))
    for s in sizes:
        assert link.device.send("k", b"x" * s)
    link.advance(1e5)
    assert [n for _, n in got] == sizes                         # all delivered, in order
    t_prev, total = 0.0, 0
    for t, n in got:
        assert t >= t_prev
        total += n
        # by the finish time of a message, the link carried exactly the bytes sent so far
        assert tr.bytes_between(0.0, t - 0.01) * share == pytest.approx(total, rel=1e-6)
        t_prev = t
