"""Telemetry metrics on hand-built records with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation.metrics import (
    MalformedLog,
    budget_use,
    capacity_series,
    keyframe_e2e,
    latency_by_stage,
    read_jsonl,
    run_metrics,
    throughput_series,
    tracking_loss,
    uplink_counters,
    uploaded_fraction,
    write_jsonl,
)
from wire.schemas import Telemetry

W0 = 1.7e9


def T(role: str, kind: str, t: float, payload: dict, wall: float | None = None,
      dev: str = "dev0") -> Telemetry:
    return Telemetry(role, dev, kind, t, W0 + (t if wall is None else wall), payload)


def test_latency_percentiles_and_local_map_total() -> None:
    recs = [T("device", "latency", i, {"stage": "local_ba", "ms": float(i)}) for i in range(101)]
    recs += [T("device", "latency", i, {"stage": "local_map_selection", "ms": 1.0})
             for i in range(101)]
    st = latency_by_stage(recs)
    assert st["local_ba"]["p50"] == 50 and st["local_ba"]["p90"] == pytest.approx(90)
    assert st["local_ba"]["n"] == 101 and st["local_ba"]["max"] == 100
    assert st["local_map_total"]["mean"] == pytest.approx(51.0)
    # with kf ids (as the device sends them) stages are paired per keyframe, any order
    recs = [T("device", "latency", 0, {"stage": "local_ba", "ms": 10.0 * k, "kf_id": k})
            for k in range(5)]
    recs += [T("device", "latency", 0, {"stage": "local_map_selection", "ms": 1.0, "kf_id": k})
             for k in (4, 3, 2, 1)]
    st = latency_by_stage(recs)
    assert st["local_map_total"]["n"] == 4
    assert st["local_map_total"]["mean"] == pytest.approx(1.0 + 25.0)


def test_link_series_prefer_netem_and_bin_messages() -> None:
    recs = [T("device", "bytes", t, {"direction": "up", "bytes": 1000.0, "window_s": 1.0})
            for t in range(5)]
    recs += [T("netem", "bytes", t, {"direction": "up", "bytes": 1100.0, "window_s": 1.0})
             for t in range(5)]
    recs += [T("netem", "capacity", t, {"direction": "up", "bps": 1e6}) for t in range(5)]
    recs += [T("device", "capacity", t, {"direction": "up", "bps": 2e6}) for t in range(5)]
    # edge: per-message downlink bytes (window 0) → summed per 1 s bin
    recs += [T("edge", "bytes", 0.25 * k, {"direction": "down", "bytes": 500.0,
                                           "window_s": 0.0}) for k in range(8)]
    _, b, bps = throughput_series(recs, "up")
    assert np.all(b == 1100.0) and np.all(bps == 8800.0)           # netem preferred
    _, b_dev, _ = throughput_series(recs, "up", role="device")
    assert np.all(b_dev == 1000.0)
    assert np.all(capacity_series(recs, "up")[1] == 1e6)
    _, b, bps = throughput_series(recs, "down")
    assert b.tolist() == [2000.0, 2000.0] and bps.tolist() == [16000.0, 16000.0]


def test_budget_use_device_only() -> None:
    recs = []
    for t, (d, used) in enumerate([(1000, 500), (1000, 1000), (2000, 2500)]):
        recs.append(T("device", "budget", t, {"D_bytes": float(d), "window_s": 1.0}))
        recs.append(T("device", "bytes", t, {"direction": "up", "bytes": float(used),
                                             "window_s": 1.0}))
        recs.append(T("netem", "bytes", t, {"direction": "up", "bytes": 9e9, "window_s": 1.0}))
    bu = budget_use(recs)
    assert bu["windows"] == 3 and bu["over_budget_windows"] == 1
    assert bu["total_use"] == pytest.approx(4000 / 4000)
    assert bu["mean_use"] == pytest.approx((0.5 + 1.0 + 1.25) / 3)


def test_keyframes_tracking_and_e2e() -> None:
    I16 = list(np.eye(4).ravel())
    recs = []
    for k in range(4):
        recs.append(T("device", "keyframe", k, {"kf_id": k, "t_s": k, "role": "local",
                                                "T_w_b": I16}))
    recs.append(T("device", "keyframe", 1, {"kf_id": 1, "t_s": 1, "role": "uploaded",
                                            "T_w_b": I16}))
    recs += [T("device", "pose", 0.1 * i, {"frame": i, "t_s": 0.1 * i, "T_w_b": I16,
                                            "tracked": not (3 <= i < 6 or i == 8)})
             for i in range(10)]
    for ev, dt in (("created", 0.0), ("received", 0.1), ("in_map", 0.3), ("on_device", 0.35)):
        role = "edge" if ev in ("received", "in_map") else "device"
        recs.append(T(role, "kf_event", 1, {"kf_id": 1, "event": ev}, wall=1 + dt,
                      dev="edge" if role == "edge" else "dev0"))
    assert uploaded_fraction(recs) == (0.25, 1, 4)
    tl = tracking_loss(recs)
    assert tl["episodes"] == 2 and tl["lost_fraction"] == pytest.approx(0.4)
    assert tl["longest_s"] == pytest.approx(0.3)
    e2e = keyframe_e2e(recs)
    assert e2e["e2e"]["p50"] == pytest.approx(350.0, abs=1e-3)
    assert e2e["received_to_in_map"]["mean"] == pytest.approx(200.0, abs=1e-3)
    m = run_metrics(recs, {"rmse_m": 0.1, "n_matched": 10, "align": "se3"})
    assert m["ate_rmse"] == (0.1, "m") and m["kf_uploaded_fraction"] == (0.25, "")
    assert m["kf_latency.e2e.mean"][1] == "ms"


def test_jsonl_round_trip_counts_bad_lines(tmp_path: Path) -> None:
    recs = [T("device", "latency", 1.0, {"stage": "tracking", "ms": 5.0}),
            T("netem", "capacity", 2.0, {"direction": "up", "bps": 1e6})]
    write_jsonl(tmp_path / "t.jsonl", recs)
    with (tmp_path / "t.jsonl").open("a") as fh:
        fh.write("{not json\n[1, 2]\n")
        fh.write('{"role": "device", "device_id": "d", "kind": "nope", "seq_time_s": 0, '
                 '"wall_time_s": 0, "payload": {}}\n')
    bad = MalformedLog()
    back = read_jsonl(tmp_path / "t.jsonl", bad)
    assert [(r.role, r.kind, r.payload) for r in back] == [(r.role, r.kind, r.payload)
                                                           for r in recs]
    assert bad.count == 3 and "t.jsonl:3" in bad.samples[0]


def test_uplink_counters_reads_nested_and_flat_summaries() -> None:
    counts = {"keyframes": 10, "uploaded": 4, "sent_bytes": 1200}
    assert uplink_counters({"edge_link": {"uploader": counts, "edge": {}}}) == counts  # in-process
    assert uplink_counters({"edge_link": counts}) == counts                             # compose
    assert uplink_counters({}) == {} and uplink_counters({"edge_link": None}) == {}
    assert uplink_counters({"edge_link": {"uploader": "bad"}}) == {}
