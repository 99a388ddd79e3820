"""The offload loop in one process: uploader → trace link → edge service → acks/maps back.

Real keyframes (ORB + stereo depth on euroc-micro), real GTSAM, real SQLite; the link model
applies the trace in sequence time, so a 30 s outage costs no wall time.
"""

from __future__ import annotations

import numpy as np
import pytest
from edge_helpers import micro_camera, micro_keyframes, upload_messages

from edge.service import EdgeParams, EdgeService
from edge.store import EdgeStore
from evaluation.metrics import write_jsonl
from experiments.global_map_eval import edge_loop_stats
from experiments.inproc_edge import InProcEdgeLink
from traces import Trace, load_trace
from wire import keys
from wire.codec import pack
from wire.inproc import InProcLink
from wire.schemas import encode
from wire.telemetry import ListSink


def _const(mbps: float, dur: float = 1000.0) -> Trace:
    return Trace(np.array([dur]), np.array([mbps * 1e6]), loop=True)


def _play(link: InProcEdgeLink, kfs, dt_kf: float = 0.25, tail_s: float = 15.0) -> float:
    t = link.link.now
    for k in kfs:
        link.on_keyframe(k)
        for _ in range(5):
            t += dt_kf / 5
            link.tick(t)
    link.drain(t + tail_s)
    return t


def _assert_complete(link: InProcEdgeLink, n: int, restarted: bool = False) -> None:
    up = link.uploader
    assert sorted(up.acked) == list(range(n))                 # zero lost
    snap = link.edge.snapshot()
    dev = snap["devices"]["dev0"]
    assert dev["n_kf"] == n                                   # applied exactly once each
    assert sorted(link.edge.store.keyframe_ids("dev0")) == list(range(n))
    if not restarted:
        assert snap["stored"] == n
    assert snap["rejected"] == 0 and snap["handler_errors"] == 0
    assert up.map_version == dev["version"] and set(up.edge_poses) == set(range(n))


@pytest.mark.parametrize("budget", ["oracle", "estimated"])
def test_loop_uploads_everything_and_merges_maps(budget: str, tmp_path) -> None:
    kfs = micro_keyframes()
    dev_tel, edge_tel = ListSink("device", "dev0"), ListSink("edge", "dev0")
    link = InProcEdgeLink(micro_camera(), up=_const(10), share=0.05, budget=budget,
                          telemetry=dev_tel, edge_telemetry=edge_tel)
    _play(link, kfs)
    _assert_complete(link, len(kfs))
    ev = {(r.payload["kf_id"], r.payload["event"]) for r in edge_tel.of_kind("kf_event")}
    assert all((k.id, "received") in ev and (k.id, "in_map") in ev for k in kfs)
    assert {r.payload["stage"] for r in dev_tel.of_kind("latency")} >= {
        "upload_selection", "link_transfer", "map_merge"}
    assert sum(r.payload["bytes"] for r in dev_tel.of_kind("bytes")) == \
        link.uploader.stats.sent_bytes
    # the loop funnel reaches the evaluation as counters (a compose run's store replay
    # detects no loops); written as the collector writes them, read back with garbage around
    live = link.edge.maps["dev0"].loop_stats
    assert live["queries"] == len(kfs)
    tel = tmp_path / "telemetry.jsonl"
    write_jsonl(tel, edge_tel.records)
    tel.write_text("{broken\n" + tel.read_text() + '{"kind": "counter"}\n')
    assert edge_loop_stats(tel, "dev0") == live
    assert edge_loop_stats(tel, "dev1") is None and edge_loop_stats(tmp_path / "no", "dev0") is None
    if budget == "oracle":                                    # binding budget → ≥ 90 % use
        use = link.uploader.stats.link_use()
        assert use is not None and use >= 0.9, use
    else:
        r = link.uploader.summary()["rate_estimate_Bps"]
        assert r is not None and 0.3 * 62_500 < r <= 62_500 * 1.01


@pytest.mark.parametrize("outage_s", [4.0, 30.0])
def test_outage_then_recovery_loses_nothing(outage_s: float) -> None:
    if outage_s == 4.0:   # foot3's real 4 s outage (trace 444.79-448.79 s) at run time 2.79 s
        tr = load_trace("foot3").scaled(offset_s=442.0)
        share, t_out = 0.05, 2.79
        assert tr.capacity_bps(3.0) == 0 and tr.capacity_bps(6.7) == 0
    else:                 # a synthetic 30 s outage after 2 s of link
        tr = Trace(np.array([2.0, outage_s, 1000.0]), np.array([2e6, 0.0, 2e6]))
        share, t_out = 0.5, 2.0
    kfs = micro_keyframes()
    link = InProcEdgeLink(micro_camera(), up=tr, down=tr, share=share, budget="oracle")
    t = _play(link, kfs, tail_s=0.0)
    assert t < t_out + outage_s                                # still inside the outage
    stalled = len(link.uploader.acked)
    assert stalled < len(kfs)
    link.drain(t_out + outage_s + 20.0)
    _assert_complete(link, len(kfs))


def test_estimated_budget_recovers_after_outage() -> None:
    tr = Trace(np.array([2.0, 30.0, 1000.0]), np.array([2e6, 0.0, 2e6]))
    link = InProcEdgeLink(micro_camera(), up=tr, down=tr, share=0.5, budget="estimated")
    _play(link, micro_keyframes(), tail_s=0.0)
    link.drain(60.0)
    _assert_complete(link, len(micro_keyframes()))


def test_store_restart_resumes_map_and_device_resyncs(tmp_path) -> None:
    kfs = micro_keyframes()
    store = tmp_path / "edge.sqlite"
    link = InProcEdgeLink(micro_camera(), up=_const(10), share=0.05, store_path=store)
    half = len(kfs) // 2
    _play(link, kfs[:half], tail_s=5.0)
    version_before = link.edge.snapshot()["devices"]["dev0"]["version"]
    poses_before = link.edge.maps["dev0"].graph.poses()
    # "kill" the edge: a new service on the same store, same link, same device
    link.store.close()
    link.store = EdgeStore(store)
    link.edge = EdgeService(link.link.edge, link.store, None, clock=lambda: link.link.now)
    link.link.edge._subs.clear()
    link.edge.start()
    _play(link, kfs[half:], tail_s=10.0)
    snap = link.edge.snapshot()
    assert snap["devices_loaded"] == 1 and snap["devices"]["dev0"]["version"] >= version_before
    m = link.edge.maps["dev0"]
    for k, T in poses_before.items():   # reloaded poses equal the pre-restart ones (≤ 1 cm)
        assert np.linalg.norm(m.graph.poses()[k][:3, 3] - T[:3, 3]) < 0.01
    _assert_complete(link, len(kfs), restarted=True)


def test_malformed_flood_is_counted_and_service_keeps_serving() -> None:
    rng = np.random.default_rng(0)
    tr = _const(1000)
    link = InProcLink(tr, tr, delay_s=0.0, max_queue_bytes=1 << 31)
    svc = EdgeService(link.edge, None, clock=lambda: link.now)
    svc.start()
    msg = upload_messages()[0]
    good = encode(msg)
    wrong_type = msg.to_obj()
    wrong_type["kf_id"] = "seven"
    kinds = [lambda: rng.bytes(int(rng.integers(0, 300))),            # random bytes
             lambda: good[: int(rng.integers(0, len(good)))],         # truncated
             lambda: good.replace(b"\xa1v\x01", b"\xa1v\x07"),        # wrong version
             lambda: pack(wrong_type),                                # wrong types
             lambda: b"\x82\xa1v\x01\xa1t\xc6\xff\xff\xff\xf0"]          # huge length
    for i in range(2000):
        bad = kinds[i % len(kinds)]()
        link.device.send(keys.kf_up("dev0") if i % 2 else keys.map_ack("dev0"), bad)
    link.device.send(keys.kf_up("other"), good)                  # key ≠ message device id
    link.advance(1.0)
    c = svc.snapshot()
    assert c["rejected"] == 2001 and c["stored"] == 0 and c["handler_errors"] == 0
    assert c["rejected_version"] > 0 and c["rejected_key"] == 1
    acks: list[bytes] = []
    link.device.subscribe(keys.ack("dev0"), lambda k, d: acks.append(d))
    link.device.send(keys.kf_up("dev0"), good)
    link.advance(2.0)
    assert len(acks) == 1 and svc.snapshot()["stored"] == 1


def test_silent_device_is_freed() -> None:
    link = InProcEdgeLink(micro_camera(), up=_const(10), share=0.05,
                          edge_params=EdgeParams(device_timeout_s=5.0))
    _play(link, micro_keyframes()[:4], tail_s=3.0)
    assert "dev0" in link.edge.maps
    t = link.link.now
    link.link.advance(t + 6.0)          # the device stops ticking: no heartbeats any more
    link.edge.tick(t + 6.0)
    assert "dev0" not in link.edge.maps and link.edge.snapshot()["devices_freed"] == 1


def test_slow_link_resends_nothing_still_crossing_it() -> None:
    """A keyframe's ack cannot come before the bytes ahead of it and its own have crossed the
    link: with 0.2 Mbit/s for SLAM (≈ 1.6 s per keyframe) and retx_s = 0.5 s, the old fixed
    timeout resent most messages (bytes queued twice); the deadline scaled by the link rate
    resends none, and every keyframe still arrives exactly once."""
    kfs = micro_keyframes()
    link = InProcEdgeLink(micro_camera(), up=_const(4.0), share=0.05, budget="oracle")
    link.uploader.retx_s = 0.5
    _play(link, kfs, dt_kf=1.0, tail_s=40.0)
    _assert_complete(link, len(kfs))
    up = link.uploader.stats
    assert up.resent == 0 and up.retx_timeouts == 0, (up.resent, up.retx_timeouts)
    assert link.edge.snapshot()["duplicates"] == 0


def test_unacked_keyframe_is_resent_after_its_deadline() -> None:
    """The deadline is finite: a message the edge never received (dropped on the link side)
    becomes a candidate again and is resent, then acked."""
    kfs = micro_keyframes()[:3]
    link = InProcEdgeLink(micro_camera(), up=_const(10), share=0.05, budget="oracle")
    link.uploader.retx_s = 0.5
    dropped: list[int] = []
    real_send = link.uploader.ep.send

    def lossy_send(key: str, data: bytes) -> bool:     # swallow the first keyframe message
        if key == keys.kf_up("dev0") and not dropped:
            dropped.append(len(data))
            return True
        return real_send(key, data)

    link.uploader.ep.send = lossy_send                 # type: ignore[method-assign]
    _play(link, kfs, dt_kf=1.0, tail_s=20.0)
    _assert_complete(link, len(kfs))
    assert dropped and link.uploader.stats.resent >= 1


def test_capacity_drop_does_not_trigger_resends() -> None:
    """The budget of a fast window lets several keyframes go; then the capacity falls 40× and
    they take seconds each. Their deadlines follow the slowest recent rate and restart at
    every ack, so nothing is resent while they cross (a deadline fixed at send time from the
    fast rate resent them)."""
    kfs = micro_keyframes()
    trace = Trace(np.array([2.0, 20.0]), np.array([40e6, 1e6]), loop=True)
    link = InProcEdgeLink(micro_camera(), up=trace, share=0.05, budget="oracle")
    link.uploader.retx_s = 0.5
    _play(link, kfs, dt_kf=1.0, tail_s=60.0)
    _assert_complete(link, len(kfs))
    assert link.uploader.stats.resent == 0, link.uploader.stats.resent


class _KernelBufferedEndpoint:
    """An endpoint whose send() hands bytes to a (kernel) buffer it cannot see: its queue is
    always empty, nothing is ever acked — a link far slower than the budget believes."""

    def __init__(self, capacity_bps: float):
        self.cap, self.sent = capacity_bps, []

    def send(self, key: str, data: bytes) -> bool:
        self.sent.append((key, len(data)))
        return True

    def subscribe(self, key: str, cb) -> None:
        pass

    def queued_bytes(self) -> int:
        return 0

    def capacity_bps(self) -> float | None:
        return self.cap

    def stats(self) -> dict[str, float]:
        return {"sent_bytes": float(sum(n for _, n in self.sent))}

    def close(self) -> None:
        pass


def test_unacked_bytes_bound_what_is_sent() -> None:
    """Bytes sent and not acked count as queued: with a budget of ≈ 10 kB per window and no
    ack ever, at most one window's bytes plus a message are outstanding (the endpoint's own
    queue, always empty here, let the old uploader keep sending every few windows)."""
    from device.uploader import Uploader

    kfs = micro_keyframes()
    ep = _KernelBufferedEndpoint(capacity_bps=8e4)         # × share 1 → 10 kB per window
    up = Uploader(ep, micro_camera(), window_s=1.0, share=1.0, budget="oracle",
                  clock=lambda: 0.0, retx_s=1e9)
    for i, kf in enumerate(kfs):
        up.on_keyframe(kf)
        up.tick(float(i))
    for t in range(len(kfs), len(kfs) + 30):
        up.tick(float(t))
    max_msg = max(up._sizes.values())
    outstanding = sum(b for _, b in up.in_flight.values())
    assert 0 < outstanding <= 10_000 + 2 * max_msg, (outstanding, max_msg)
    assert len([k for k, _ in ep.sent if k == keys.kf_up("dev0")]) <= 2


def test_slow_downlink_carries_one_map_at_a_time() -> None:
    """A new map version a second, each downlink carrying every change since the acked
    version: on a downlink slower than that, the edge sent a copy per version (and resent
    every 2 s) while the device's map acks were still on their way, and keyframe acks queued
    behind them. One downlink in flight (timeout from the measured round trip): fewer
    downlinks, and the device still ends on the edge's last version with every pose."""
    kfs = micro_keyframes()
    link = InProcEdgeLink(micro_camera(), up=_const(0.5), down=_const(0.5), share=0.05,
                          delay_s=0.5)                   # 3 kB/s each way, as Fig. 6's links
    t = 0.0
    for k in kfs:
        link.on_keyframe(k)
        for _ in range(5):
            t += 0.2
            link.tick(t)
    link.drain(t + 300.0)
    _assert_complete(link, len(kfs))
    snap = link.edge.snapshot()
    # measured: 115 downlinks for 19 versions before, 55 now
    assert snap["downlinks"] <= 3 * snap["versions"], (snap["downlinks"], snap["versions"])
    assert link.edge.maps["dev0"].down_rtt_s is not None


@pytest.mark.parametrize("time_scale", [1.0, 0.25])
def test_inproc_link_carries_the_compose_bytes_per_sequence_second(time_scale: float) -> None:
    """The in-process link runs on the sequence clock, netem on the wall clock of a sequence
    played at time_scale s: the bytes of sequence interval [a, b] must be those netem's
    stretched trace carries in wall interval [a / s, b / s] (fig6-inproc vs fig6)."""
    from adaptslam.config import load_config
    from experiments.inproc_edge import load_link_traces
    from netem.cli import load_link_trace

    cfg = load_config(None, ["link.up_trace=foot1", "link.down_trace=foot1",
                             f"link.time_scale={time_scale}"])
    up, _ = load_link_traces(cfg)
    wall = load_link_trace("foot1", time_scale, 0.0)
    for a, b in ((0.0, 1.0), (10.0, 37.5), (80.0, 84.0)):
        assert up.bytes_between(a, b) == pytest.approx(
            wall.bytes_between(a / time_scale, b / time_scale), rel=1e-9)
