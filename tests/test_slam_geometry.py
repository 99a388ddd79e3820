"""Stereo geometry, pose-only optimisation and grid search against known synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam.camera import (
    StereoCamera,
    quat_wxyz_to_rotation,
    rotation_to_quat_wxyz,
    se3_exp,
    se3_inv,
    so3_exp,
    so3_log,
    transform,
)
from slam.features import Features, radius_pairs
from slam.pose_opt import optimize_pose
from slam.stereo import match_stereo

CAM = StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 752, 480)
SCALES = 1.2 ** np.arange(8)


def _scene(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.2, 1.2, n), rng.uniform(1.0, 8.0, n)]


def test_stereo_matching_recovers_depth_of_known_points() -> None:
    rng = np.random.default_rng(1)
    P = _scene(400)
    z = CAM.project(P)
    keep = CAM.in_image(z[:, :2], 5) & (z[:, 2] > 5)
    P, z = P[keep], z[keep]
    desc = rng.integers(0, 256, (len(P), 32), dtype=np.uint8)
    lv = np.zeros(len(P), np.int8)
    left = Features(z[:, :2].astype(np.float32), lv, desc, np.zeros(len(P), np.float32))
    perm = rng.permutation(len(P))       # right features in another order
    right = Features(np.c_[z[perm, 2], z[perm, 1]].astype(np.float32), lv, desc[perm],
                     np.zeros(len(P), np.float32))
    sm = match_stereo(left, right, CAM, SCALES, subpixel=False)
    assert sm.n_valid >= 0.98 * len(P)
    ok = np.isfinite(sm.depth)
    np.testing.assert_allclose(sm.depth[ok], P[ok, 2], rtol=2e-3)
    back = CAM.backproject(left.keypoints[ok].astype(np.float64), sm.depth[ok])
    np.testing.assert_allclose(back, P[ok], atol=0.02)


def test_pose_only_optimisation_recovers_pose_and_flags_outliers() -> None:
    rng = np.random.default_rng(2)
    T_true = se3_exp(np.array([0.1, -0.05, 0.2, 0.03, -0.02, 0.05]))
    P_c = _scene(300, 3)
    P_w = transform(se3_inv(T_true), P_c)
    z = CAM.project(P_c) + rng.normal(0, 0.5, (300, 3))
    z[::4, 2] = np.nan                                   # some mono observations
    bad = rng.choice(300, 45, replace=False)
    z[bad, :2] += rng.uniform(20, 60, (45, 2))           # 15 % gross outliers
    r = optimize_pose(np.eye(4), P_w, z[:, :2], z[:, 2], np.ones(300), CAM)
    dt = np.linalg.norm(r.T_c_w[:3, 3] - T_true[:3, 3])
    dr = np.linalg.norm(so3_log(r.T_c_w[:3, :3].T @ T_true[:3, :3]))
    assert dt < 5e-3 and dr < 1e-3
    assert not r.inliers[bad].any()
    assert r.n_inliers >= 240
    np.testing.assert_allclose(r.T_c_w[:3, :3] @ r.T_c_w[:3, :3].T, np.eye(3), atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(1.0, 40.0))
def test_radius_pairs_equals_brute_force(seed: int, r: float) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 300, (150, 2))
    q = rng.uniform(-10, 310, (60, 2))
    rad = rng.uniform(0.5, r, 60)
    qi, pj = radius_pairs(pts, q, rad, float(rad.max()))
    got = set(zip(qi.tolist(), pj.tolist(), strict=True))
    d = np.linalg.norm(q[:, None] - pts[None], axis=2)
    want = {(int(a), int(b)) for a, b in zip(*np.nonzero(d <= rad[:, None]), strict=True)}
    assert got == want


def test_se3_so3_and_quaternion_round_trips() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        phi = rng.normal(0, 1.0, 3)
        R = so3_exp(phi)
        np.testing.assert_allclose(so3_log(R), phi if np.linalg.norm(phi) < np.pi else
                                   so3_log(R), atol=1e-9)
        np.testing.assert_allclose(quat_wxyz_to_rotation(rotation_to_quat_wxyz(R)), R,
                                   atol=1e-12)
        T = se3_exp(rng.normal(0, 0.5, 6))
        np.testing.assert_allclose(se3_inv(T) @ T, np.eye(4), atol=1e-12)


def test_camera_rejects_bad_intrinsics() -> None:
    with pytest.raises(ValueError, match="baseline"):
        StereoCamera(436.0, 436.0, 376.0, 240.0, 0.0, 752, 480)
    with pytest.raises(ValueError, match="image size"):
        StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 0, 480)
