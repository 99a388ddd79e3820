"""The device SLAM loop (device.run.run_device) with the edge attached in-process.

Real tracking on euroc-micro, the uploader under a foot1 budget, the edge service behind the
trace link; after the run the link is drained and every keyframe must be on the edge, and its
optimised pose merged back as an anchor candidate.
"""

from __future__ import annotations

import pytest

from adaptslam.config import load_config
from device.run import camera_of, run_device
from device.upload_message import CameraInfo
from experiments.inproc_edge import InProcEdgeLink
from sequences import load_sequence

pytestmark = pytest.mark.integration


def test_device_loop_with_inproc_edge(tmp_path) -> None:
    cfg = load_config(None, ["run.sequence=euroc-micro", "run.edge=inproc",
                             "run.local_mapping_thread=false", "run.max_frames=30",
                             "link.share=0.01"])
    seq = load_sequence(cfg.run.sequence)
    cam, _ = camera_of(seq)
    link = InProcEdgeLink.from_config(cfg, CameraInfo.from_camera(cam))
    summary = run_device(cfg, tmp_path, link, None, sequence=seq)
    link.drain(link.link.now + 10.0)
    up = link.uploader
    n_kf = summary["keyframes"]
    assert summary["tracked"] == summary["processed"] == 30
    assert n_kf >= 1
    assert len(up.acked) == n_kf and not up.in_flight          # every keyframe on the edge
    edge = link.edge.snapshot()
    assert edge["devices"]["dev0"]["n_kf"] == n_kf and edge["rejected"] == 0
    assert set(up.edge_poses) == set(up.acked)                 # merged back (K_g,user)
    assert summary["edge_link"]["uploader"]["sent_msgs"] >= 1
    # downlinks merged during the run (here they arrive after it: the drain merges them)
    assert summary["map_merges"]["n"] == 0 and summary["map_merges"]["largest"] == []
    assert (tmp_path / "trajectory.txt").exists()


def test_device_cli_with_zenoh_edge(tmp_path) -> None:
    """`adaptslam run --edge zenoh` against a running `adaptslam edge` (real processes)."""
    import json
    import subprocess
    import sys

    from edge_helpers import ROOT, edge_stats, free_port, start_edge

    from wire.session import open_session

    port = free_port()
    edge = start_edge(port, tmp_path / "edge.sqlite")
    try:
        out = subprocess.run(
            [sys.executable, "-m", "adaptslam.cli", "run", "--sequence", "euroc-micro",
             "--edge", "zenoh", "--max-frames", "10", "--inline-mapping", "--json",
             "--out", str(tmp_path / "run"),
             "--set", f"zenoh.data_connect=[tcp/127.0.0.1:{port}]",
             "--set", "upload.budget=estimated"],
            capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        summary = json.loads(out.stdout)
        up = summary["edge_link"]
        assert up["sent_msgs"] >= 1 and up["uploaded"] >= 1
        s = open_session([], [f"tcp/127.0.0.1:{port}"])
        try:
            st = edge_stats(s)
        finally:
            s.close()
        assert st["devices"]["dev0"]["n_kf"] == up["uploaded"] and st["rejected"] == 0
    finally:
        edge.terminate()
        edge.wait(10)


def test_paced_device_runs_the_inproc_edge_beside_tracking(tmp_path) -> None:
    """run.realtime: the in-process edge advances in its own thread (the tracking loop only
    announces the time), and after the run every keyframe is still on the edge and merged."""
    cfg = load_config(None, ["run.sequence=euroc-micro", "run.edge=inproc",
                             "run.realtime=true", "run.max_frames=40", "link.share=0.01"])
    seq = load_sequence(cfg.run.sequence)
    cam, _ = camera_of(seq)
    link = InProcEdgeLink.from_config(cfg, CameraInfo.from_camera(cam))
    summary = run_device(cfg, tmp_path, link, None, sequence=seq)
    link.drain(link.link.now + 10.0)
    th = link.summary()["edge_thread"]
    assert th["threaded"] and th["ticks"] > 0 and th["errors"] == 0
    assert link._worker is not None and not link._worker.is_alive()    # stopped by drain
    up = link.uploader
    assert len(up.acked) == summary["keyframes"] and not up.in_flight
    assert set(up.edge_poses) == set(up.acked)
    # the loop's edge calls are announcements now: the work is the worker's
    assert summary["latency_ms"]["edge_link"]["p99"] < 20.0, summary["latency_ms"]["edge_link"]


def test_edge_map_config_reaches_the_inproc_edge() -> None:
    """`edge_map.*` overrides become the in-process edge's MapParams; unset ones keep theirs."""
    from edge.global_map import MapParams

    cfg = load_config(None, ["run.sequence=euroc-micro", "run.edge=inproc",
                             "edge_map.loop_max_depth_bias_px=0.15",
                             "edge_map.loop_min_spread=0"])
    seq = load_sequence(cfg.run.sequence)
    cam, _ = camera_of(seq)
    link = InProcEdgeLink.from_config(cfg, CameraInfo.from_camera(cam))
    try:
        p = link.edge.p.map
        assert (p.loop_max_depth_bias_px, p.loop_min_spread) == (0.15, 0.0)
        assert p.loop_min_support_spread == MapParams().loop_min_support_spread
        assert link.edge._device("dev0").p is p          # the map a device gets uses them
    finally:
        link.close()


def test_edge_map_config_is_refused_for_a_zenoh_edge() -> None:
    """A zenoh edge is a separate service with MapParams' defaults: edge_map.* is an error."""
    from device.cli import build_edge_link

    cfg = load_config(None, ["run.edge=zenoh", "edge_map.loop_min_spread=0.1",
                             "zenoh.data_connect=[tcp/127.0.0.1:7447]"])
    with pytest.raises(ValueError, match=r"edge_map\.loop_min_spread"):
        build_edge_link(cfg, None, None)
