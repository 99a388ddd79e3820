"""Tracking quality: real euroc-micro (ATE vs ground truth) and a moving synthetic scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adaptslam.config import load_config
from device.run import run_device
from device.synthetic import SyntheticSequence


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)


def test_euroc_micro_stereo_tracking_bounded_ate(tmp_path: Path) -> None:
    from sequences import load_sequence

    seq = load_sequence("euroc-micro")
    cfg = load_config(None, ["run.sequence=euroc-micro", "run.max_frames=50",
                             "run.local_mapping_thread=false"])
    s = run_device(cfg, tmp_path, sequence=seq)
    assert s["tracked"] >= 0.95 * s["frames"]
    assert s["ate"]["rmse_m"] <= 0.05
    traj = _tum(tmp_path / "trajectory.txt")
    assert len(traj) == s["tracked"]
    # cross-check with the project's evo-checked ATE when it is installed
    ate = pytest.importorskip("evaluation.ate")
    e = ate.ate_rmse(seq.groundtruth, tmp_path / "trajectory.txt", align="se3")
    assert e["rmse_m"] <= 0.05
    assert abs(e["rmse_m"] - s["ate"]["rmse_m"]) < 0.01


def test_moving_synthetic_scene_tracks_with_keyframes_and_local_ba(tmp_path: Path) -> None:
    seq = SyntheticSequence(30, seed=5, speed=3.0, width=376, height=240)
    cfg = load_config(None, ["run.local_mapping_thread=false", "run.n_features=600"])
    s = run_device(cfg, tmp_path, sequence=seq)
    assert s["tracked"] == s["frames"] == 30
    assert s["keyframes"] >= 3
    assert s["local_mapping"]["processed"] == s["keyframes"]
    assert s["local_mapping"]["errors"] == 0
    assert s["ate"]["rmse_m"] < 0.05
    gt_len = np.linalg.norm(np.diff(seq.groundtruth.p, axis=0), axis=1).sum()
    assert gt_len > 0.5                       # it really moved


def test_map_moved_between_frames_is_followed_not_rejected() -> None:
    """A local BA moving the map between two frames (here: the whole map shifted 0.3 m) must
    not look like a pose jump: the last frame is re-expressed on its reference keyframe."""
    from device.run import camera_of
    from slam.camera import se3_inv
    from slam.features import OrbExtractor
    from slam.map import Map
    from slam.tracking import Tracker, TrackState

    seq = SyntheticSequence(8, seed=5, speed=1.0, width=376, height=240)
    cam, rect = camera_of(seq)
    mp = Map()
    tr = Tracker(cam, OrbExtractor(600), mp)
    T0 = np.asarray(rect.T_B_C0rect, np.float64)
    for i in range(4):
        res = tr.track(i, int(seq.cam_t_ns[i]), *rect.remap(*seq.load_stereo(i)), T_w_c_init=T0)
        assert tr.state == TrackState.OK
    before = res.T_w_c
    shift = np.eye(4)
    shift[:3, 3] = [0.3, 0.0, 0.0]
    mp.transform_world(shift)                     # the tracker is not told
    res = tr.track(4, int(seq.cam_t_ns[4]), *rect.remap(*seq.load_stereo(4)), T_w_c_init=T0)
    assert res.event == "tracked" and tr.counters["pnp_fallback"] == 0
    step = se3_inv(shift @ before) @ res.T_w_c    # motion in the moved map: one frame's worth
    assert np.linalg.norm(step[:3, 3]) < 0.1
