"""Local BA (GTSAM): K_fixed stays bit-identical, K_loc and points move back to the truth."""

from __future__ import annotations

import numpy as np
import pytest

from slam.camera import StereoCamera, pose_delta, se3_exp, se3_inv, transform
from slam.local_ba import local_bundle_adjustment
from slam.map import KeyFrame, Map

CAM = StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 752, 480)


def _build(seed: int = 0, n_kf: int = 6, n_pts: int = 400):
    rng = np.random.default_rng(seed)
    P = np.c_[rng.uniform(-3, 3, n_pts), rng.uniform(-1.5, 1.5, n_pts), rng.uniform(3, 7, n_pts)]
    T_true = [se3_exp(np.array([0.15 * k, 0.02 * k, 0.05 * k, 0.0, 0.02 * k, 0.0]))
              for k in range(n_kf)]
    mp = Map()
    first = True
    pid_of = np.full(n_pts, -1, np.int64)
    for k, T in enumerate(T_true):
        z = CAM.project(transform(se3_inv(T), P))
        vis = CAM.in_image(z[:, :2], 2) & (first or pid_of >= 0)
        idx = np.flatnonzero(vis)
        zz = z[idx] + rng.normal(0, 0.3, (len(idx), 3))
        kf = KeyFrame(k, k * 50_000_000, T.copy(), zz[:, :2].astype(np.float32),
                      rng.integers(0, 256, (len(idx), 32), dtype=np.uint8),
                      np.full(len(idx), np.nan, np.float32), np.full(len(idx), -1, np.int64),
                      np.zeros(len(idx), np.int8), zz[:, 2].astype(np.float32))
        if first:
            mp.add_keyframe(kf)
            pid_of[idx] = mp.create_points(kf, np.arange(len(idx)), P[idx])
            first = False
        else:
            kf.point_ids[:] = pid_of[idx]
            mp.add_keyframe(kf)
    seen = pid_of >= 0
    return mp, T_true, P[seen][np.argsort(pid_of[seen])]


# a EuRoC-like camera → body transform (rotation about z, offset): BA variables are body poses
T_B_C_EUROC = se3_exp(np.array([-0.02, -0.06, 0.01, 0.0, 0.0, np.pi / 2 - 0.02]))


@pytest.mark.parametrize("T_B_C", [np.eye(4), T_B_C_EUROC], ids=["identity", "euroc"])
def test_local_ba_keeps_fixed_bit_identical_and_corrects_local(T_B_C: np.ndarray) -> None:
    mp, T_true, P = _build()
    rng = np.random.default_rng(1)
    for k in (2, 3, 4, 5):                       # perturb the local keyframes
        mp.keyframes[k].T_w_c = se3_exp(rng.normal(0, [0.03] * 3 + [0.01] * 3)) @ T_true[k]
    ids = np.arange(len(P))
    mp.set_points(ids, P + rng.normal(0, 0.05, P.shape))
    fixed_before = {k: mp.keyframes[k].T_w_c.copy() for k in (0, 1)}
    err_before = [pose_delta(mp.keyframes[k].T_w_c, T_true[k])[0] for k in (2, 3, 4, 5)]
    res = local_bundle_adjustment(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C, max_iterations=15)
    assert res.skipped == "" and res.n_local == 4 and res.n_fixed == 2
    assert res.final_error < 0.1 * res.initial_error
    for k in (0, 1):
        assert np.array_equal(mp.keyframes[k].T_w_c, fixed_before[k])      # bit-identical
    err_after = [pose_delta(mp.keyframes[k].T_w_c, T_true[k])[0] for k in (2, 3, 4, 5)]
    assert max(err_after) < 0.01 < min(err_before)
    pts_err = np.linalg.norm(mp.points(ids) - P, axis=1)
    assert np.median(pts_err) < 0.02


def test_local_ba_removes_gross_outlier_observations() -> None:
    mp, _, _ = _build(2)
    kf = mp.keyframes[3]
    obs_idx = np.flatnonzero(kf.point_ids >= 0)[:10]
    kf.keypoints[obs_idx] += 40.0                 # 10 wrong associations
    res = local_bundle_adjustment(mp, [2, 3, 4, 5], [0, 1], CAM, np.eye(4))
    assert res.n_outliers_removed >= 10
    assert (kf.point_ids[obs_idx] == -1).all()


def test_local_ba_without_fixed_keyframes_fixes_the_oldest() -> None:
    mp, _, _ = _build(3, n_kf=3)
    before = mp.keyframes[0].T_w_c.copy()
    res = local_bundle_adjustment(mp, [0, 1, 2], [], CAM, np.eye(4))
    assert res.n_fixed == 1 and res.n_local == 2
    assert np.array_equal(mp.keyframes[0].T_w_c, before)


@pytest.mark.parametrize("local", [[], [99]])
def test_local_ba_with_nothing_to_do_is_skipped(local: list[int]) -> None:
    mp, _, _ = _build(4, n_kf=2)
    assert local_bundle_adjustment(mp, local, [0], CAM, np.eye(4)).skipped
