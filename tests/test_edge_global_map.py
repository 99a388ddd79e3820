"""Fig. 4's metric: the edge's global map written as global_map.txt with its RMS ATE.

A short synthetic run (real tracking, real GTSAM, real SQLite) through the in-process edge with
half of the keyframes uploaded (upload.kf_fraction=0.5, the fig4 cell); the end-of-run hook of
`adaptslam run` writes the map; the file, the summary, the results store and an edge-store
replay must all agree with an ATE computed here from the edge's own poses.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from adaptslam.config import load_config
from device.cli import _global_map
from device.run import camera_of, run_device
from device.synthetic import SyntheticSequence
from device.upload_message import CameraInfo
from evaluation.ate import as_pose_arrays
from evaluation.report import write_run_report
from experiments.global_map_eval import ensure_global_map
from experiments.inproc_edge import InProcEdgeLink
from experiments.runner import summary_metrics
from slam.camera import quat_wxyz_to_rotation
from traces import Trace

pytestmark = pytest.mark.integration


def _kabsch_rmse(p_est: np.ndarray, p_gt: np.ndarray) -> float:
    """RMS of |gt - (R est + t)| after the least-squares rotation + translation (SE(3))."""
    me, mg = p_est.mean(0), p_gt.mean(0)
    U, _, Vt = np.linalg.svd((p_gt - mg).T @ (p_est - me))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ S @ Vt
    r = p_gt - ((p_est - me) @ R.T + mg)
    return float(np.sqrt((r * r).sum(1).mean()))


def test_inproc_run_writes_the_edge_global_map_and_its_ate(tmp_path: Path) -> None:
    seq = SyntheticSequence(40, seed=7, speed=3.0, width=376, height=240)
    cfg = load_config(None, ["run.n_features=400", "run.local_mapping_thread=false",
                             "run.edge=inproc", "run.policy=orbslam3",
                             "upload.policy=adaptslam", "upload.kf_fraction=0.5"])
    cam, rect = camera_of(seq)
    store = tmp_path / "edge-store.sqlite"
    link = InProcEdgeLink(CameraInfo.from_camera(cam), kf_fraction=0.5,
                          up=Trace(np.array([1000.0]), np.array([1e9]), loop=True),
                          selection_cfg=cfg.selection, store_path=store)
    out = tmp_path / "run"
    summary = run_device(cfg, out, link, sequence=seq)
    _global_map(link, out, rect.T_B_C0rect, seq.groundtruth, "stereo", summary)

    m = link.edge.maps["dev0"]
    n = len(m.kfs)
    assert link.edge.snapshot()["devices"]["dev0"]["n_kf"] == n == len(link.uploader.acked)
    assert 3 <= n <= summary["keyframes"] / 2 + 1            # half of the keyframes, not all
    rows = np.loadtxt(out / "global_map.txt", ndmin=2)
    assert rows.shape == (n, 8)
    saved = json.loads((out / "summary.json").read_text())
    gm = saved["global_map"]
    assert gm["keyframes"] == n and gm["source"].startswith("inproc")
    # poses = the edge's optimised keyframes in the body frame, keyframe times in seconds
    poses = m.graph.poses()
    ids = sorted(m.kfs, key=lambda k: m.kfs[k].t_ns)
    T_C_B = np.linalg.inv(rect.T_B_C0rect)
    T_w_b = np.stack([poses[k] @ T_C_B for k in ids])
    np.testing.assert_allclose(rows[:, 0], [m.kfs[k].t_ns * 1e-9 for k in ids], atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:4], T_w_b[:, :3, 3], atol=2e-6)
    R_file = np.stack([quat_wxyz_to_rotation(q) for q in rows[:, [7, 4, 5, 6]]])
    assert np.abs(R_file - T_w_b[:, :3, :3]).max() < 1e-5
    traj_t = np.loadtxt(out / "trajectory.txt", ndmin=2)[:, 0]
    assert np.isin(np.round(rows[:, 0], 6), np.round(traj_t, 6)).all()
    # the ATE: an independent SE(3) alignment on exact-time ground truth
    gt_t = np.asarray(seq.groundtruth.t_ns)
    idx = np.searchsorted(gt_t, [m.kfs[k].t_ns for k in ids])
    assert (gt_t[idx] == [m.kfs[k].t_ns for k in ids]).all()
    mine = _kabsch_rmse(T_w_b[:, :3, 3], np.asarray(seq.groundtruth.p)[idx])
    ate = gm["ate"]["rmse_m"]
    assert np.isfinite(ate) and ate == pytest.approx(mine, rel=1e-4, abs=1e-6)
    assert gm["ate"]["n_matched"] == n and ate < 0.05
    # the evaluation (results store) recomputes it from the file; the runner adds the counts
    res = write_run_report(out, db=tmp_path / "r.sqlite", gt=as_pose_arrays(seq.groundtruth),
                           run_id="gm", rrd=False)
    assert res["metrics"]["global_map_ate_rmse"][0] == pytest.approx(ate, rel=1e-9)
    assert res["metrics"]["global_map_keyframes"][0] == n
    assert summary_metrics(out)["summary.global_map.keyframes"][0] == n
    # a zenoh / compose run has only the edge's store (<run>/edge-store.sqlite beside the
    # device dir): the evaluation replays it and gets the same map
    link.close()
    dev_dir = tmp_path / "device"
    dev_dir.mkdir()
    (dev_dir / "summary.json").write_text(json.dumps({"sequence": seq.name}))
    rep = ensure_global_map(dev_dir, seq, "stereo", (tmp_path,))
    assert rep is not None and rep["keyframes"] == n and "replayed" in rep["source"]
    assert rep["ate"]["rmse_m"] == pytest.approx(ate, abs=2e-3)
    assert json.loads((dev_dir / "summary.json").read_text())["global_map"] == rep
    assert np.loadtxt(dev_dir / "global_map.txt", ndmin=2).shape == (n, 8)
    assert ensure_global_map(tmp_path / "replay", seq) is None     # no store, no entry
