"""The device loop: every local-map policy, stereo-inertial, threads, bad input, CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from adaptslam.config import LOCAL_POLICIES, load_config
from device.run import run_device
from device.synthetic import SyntheticSequence


@pytest.fixture(scope="module")
def synth() -> SyntheticSequence:
    seq = SyntheticSequence(24, seed=7, speed=3.0, width=376, height=240)
    for i in range(len(seq.cam_t_ns)):      # render once for all runs
        seq.load_stereo(i)
    return seq


@pytest.mark.parametrize("policy", LOCAL_POLICIES)
def test_each_policy_runs_through_the_device_loop(tmp_path: Path, synth, policy: str) -> None:
    cfg = load_config(None, [f"run.policy={policy}", "run.n_features=400",
                             "run.local_mapping_thread=false"])
    s = run_device(cfg, tmp_path, sequence=synth)
    assert s["policy"] == policy
    assert s["tracked"] == s["frames"] == 24
    lm = s["local_mapping"]
    assert lm["errors"] == 0, lm["error_messages"]
    assert lm["processed"] == s["keyframes"] >= 2
    assert lm["selection_ms"]["n"] == lm["ba_ms"]["n"] == s["keyframes"]
    assert lm["fixed_rules"] == ["orbslam3-covisible"]          # no edge → ORB-SLAM3 rule
    lines = (tmp_path / "trajectory.txt").read_text().splitlines()
    assert len(lines) == s["tracked"]
    assert len(lines[0].split()) == 8
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["keyframes"] == s["keyframes"]
    windows = [json.loads(x) for x in (tmp_path / "local_mapping.jsonl").read_text().split("\n")
               if x]
    assert len(windows) == lm["processed"]                  # one line per processed keyframe
    for w in windows:
        assert w["local"][0] == w["kf_id"] and len(w["local"]) <= 1 + cfg.local_map_sizes(
            "stereo")[0]
        assert not set(w["local"]) & set(w["fixed"])
    ran = [w["ba"] for w in windows if not w["ba"]["skipped"]]
    assert len(ran) >= len(windows) - 1                     # the first keyframe: nothing to BA
    for b in ran:
        assert b["n_observations"] > 0 and b["final_error"] <= b["initial_error"] + 1e-9
    for stage in ("orb", "stereo", "track", "tracking"):
        assert {"p50", "p90", "p99"} <= set(s["latency_ms"][stage])


def test_stereo_inertial_threaded_run_records_graph_and_telemetry(tmp_path: Path) -> None:
    wire_telemetry = pytest.importorskip("wire.telemetry")
    sink = wire_telemetry.ListSink()
    seq = SyntheticSequence(36, seed=7, speed=3.5, width=376, height=240)
    cfg = load_config(None, ["run.mode=stereo-inertial", "run.n_features=400"])
    s = run_device(cfg, tmp_path, telemetry=sink, sequence=seq,
                   record_graph=tmp_path / "graph.json")
    assert s["tracked"] >= 0.95 * s["frames"]
    assert s["imu"]["gaps"] == 0 and s["imu"]["vi_init_s"] is not None
    assert s["ate"]["rmse_m"] < 0.06
    g = json.loads((tmp_path / "graph.json").read_text())
    assert [k["id"] for k in g["keyframes"]] == g["nodes"]
    assert any(w >= 500 for _, _, w in g["edges"])              # IMU edges, weight 500
    kinds = {r.kind for r in sink.records}
    assert {"run", "pose", "keyframe", "latency", "counter", "kf_event"} <= kinds
    stages = {r.payload["stage"] for r in sink.of_kind("latency")}
    assert {"tracking", "local_map_selection", "local_ba"} <= stages
    assert sink.of_kind("run")[-1].payload["status"] == "complete"


def _micro_copy(tmp_path: Path, n: int = 12) -> Path:
    """A small ASL copy of the real euroc-micro (first n frames) we can break."""
    from adaptslam.paths import shared_root

    src = shared_root() / "datasets" / "euroc-micro" / "mav0"
    dst = tmp_path / "micro" / "mav0"
    for cam in ("cam0", "cam1"):
        (dst / cam / "data").mkdir(parents=True)
        shutil.copy(src / cam / "sensor.yaml", dst / cam / "sensor.yaml")
        rows = [r for r in (src / cam / "data.csv").read_text().splitlines() if r.strip()]
        keep = [r for r in rows[1:] if (src / cam / "data" / r.split(",")[1].strip()).exists()]
        keep = sorted(keep)[:n]
        (dst / cam / "data.csv").write_text("\n".join([rows[0], *keep]) + "\n")
        for r in keep:
            name = r.split(",")[1].strip()
            shutil.copy(src / cam / "data" / name, dst / cam / "data" / name)
    shutil.copytree(src / "imu0", dst / "imu0")
    shutil.copy(src / "body.yaml", dst / "body.yaml")
    return dst.parent


def test_wrong_size_image_is_counted_and_skipped(tmp_path: Path) -> None:
    import cv2

    from sequences import load_sequence

    root = _micro_copy(tmp_path)
    bad = sorted((root / "mav0" / "cam0" / "data").glob("*.png"))[5]
    cv2.imwrite(str(bad), np.zeros((240, 376), np.uint8))
    seq = load_sequence(str(root))
    cfg = load_config(None, ["run.local_mapping_thread=false"])
    s = run_device(cfg, tmp_path / "out", sequence=seq)
    assert s["bad_frames"] == 1 and bad.name in s["bad_frame_messages"][0]
    assert s["tracked"] == s["frames"] - 1


def test_imu_gap_is_counted_and_the_run_recovers(tmp_path: Path) -> None:
    from sequences import load_sequence

    root = _micro_copy(tmp_path, n=16)
    csv = root / "mav0" / "imu0" / "data.csv"
    rows = csv.read_text().splitlines()
    cam_t = sorted(int(p.stem) for p in (root / "mav0/cam0/data").glob("*.png"))
    g0, g1 = cam_t[8], cam_t[8] + 600_000_000              # 0.6 s without IMU
    kept = [rows[0]] + [r for r in rows[1:] if not g0 < int(r.split(",")[0]) < g1]
    csv.write_text("\n".join(kept) + "\n")
    seq = load_sequence(str(root))
    cfg = load_config(None, ["run.mode=stereo-inertial", "run.local_mapping_thread=false",
                             "run.vi_init_s=0.2"])
    s = run_device(cfg, tmp_path / "out", sequence=seq)
    assert s["imu"]["prior_gaps"] + s["imu"]["gaps"] >= 1
    assert s["tracked"] >= 0.95 * s["frames"]


def test_missing_calibration_field_is_one_clear_cli_error(tmp_path: Path, capsys) -> None:
    from adaptslam.cli import main

    root = _micro_copy(tmp_path, n=3)
    y = root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text("\n".join(line for line in y.read_text().splitlines()
                           if not line.startswith("intrinsics")))
    rc = main(["run", "--sequence", str(root), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "intrinsics" in err and "sensor.yaml" in err


def test_cli_run_writes_outputs(tmp_path: Path, capsys) -> None:
    from adaptslam.cli import main

    rc = main(["run", "--sequence", "euroc-micro", "--max-frames", "8", "--policy",
               "drop_oldest", "--inline-mapping", "--out", str(tmp_path), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 8 and s["policy"] == "drop_oldest"
    assert (tmp_path / "trajectory.txt").is_file() and (tmp_path / "summary.json").is_file()


def test_realtime_playback_drops_late_frames_and_counts_them(tmp_path: Path) -> None:
    from sequences import load_sequence

    seq = load_sequence("euroc-micro")
    # 10× faster than real time (5 ms per frame): tracking cannot keep up, frames are dropped
    cfg = load_config(None, ["run.realtime=true", "link.time_scale=10", "run.max_frames=16",
                             "run.local_mapping_thread=false"])
    s = run_device(cfg, tmp_path, sequence=seq)
    assert s["dropped"] > 0
    assert s["processed"] + s["dropped"] + s["bad_frames"] == s["frames"] == 16
    assert s["tracked"] == s["processed"]


def test_cli_run_keeps_the_inproc_edge_store(tmp_path: Path, capsys) -> None:
    from adaptslam.cli import main
    from experiments.loop_replay import load_uploads

    store = tmp_path / "edge-store.sqlite"
    rc = main(["run", "--sequence", "euroc-micro", "--max-frames", "30", "--edge", "inproc",
               "--inline-mapping", "--out", str(tmp_path / "o"), "--edge-store", str(store),
               "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    ups = load_uploads(store)
    assert 0 < len(ups) <= s["keyframes"]
    gm = s["global_map"]                    # each loop's time pair and body-frame pose
    assert len(gm["loop_T_b"]) == len(gm["loop_t_s"])
    assert [u.t_ns for u in ups] == sorted(u.t_ns for u in ups)
    rc = main(["run", "--sequence", "euroc-micro", "--max-frames", "4", "--out",
               str(tmp_path / "p"), "--edge-store", str(tmp_path / "x.sqlite")])
    assert rc == 2 and "--edge-store needs run.edge=inproc" in capsys.readouterr().err
    assert not (tmp_path / "x.sqlite").exists()
