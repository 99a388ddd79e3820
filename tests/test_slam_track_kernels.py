"""Compiled tracking kernels give the numpy path's answers: projection search (identical
matches, ties included) and pose-only GN (same inliers, pose to float rounding)."""

from __future__ import annotations

import numpy as np
import pytest

from slam import track_kernels
from slam.camera import StereoCamera, se3_exp, se3_inv, transform
from slam.features import Features, OrbExtractor
from slam.map import Map
from slam.pose_opt import optimize_pose
from slam.tracking import Frame, Tracker, TrackerConfig

pytestmark = pytest.mark.skipif(not track_kernels.AVAILABLE, reason="numba not available")
CAM = StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 752, 480)


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    n = 800
    kp = np.c_[rng.uniform(0, 752, n), rng.uniform(0, 480, n)].astype(np.float32)
    lv = rng.integers(0, 8, n).astype(np.int8)
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    d = len(desc[1::7])                                 # near twins with equal descriptors
    desc[1::7], lv[1::7] = desc[0::7][:d], lv[0::7][:d]  # and levels: distance ties
    kp[1::7] = kp[0::7][:d] + rng.uniform(-2, 2, (d, 2)).astype(np.float32)
    depth = rng.uniform(1.0, 8.0, n)
    rx = (kp[:, 0] - CAM.bf / depth).astype(np.float32)
    rx[rng.random(n) < 0.3] = np.nan
    frame = Frame(0, 0, Features(kp, lv, desc, np.zeros(n, np.float32)), rx,
                  depth.astype(np.float32), np.full(n, -1, np.int64))
    T = se3_exp(rng.normal(0, 0.02, 6))
    m = 600
    src = rng.choice(n, m)
    uv = kp[src] + rng.normal(0, 3.0, (m, 2))
    P_c = CAM.backproject(uv.astype(np.float64), depth[src] * rng.uniform(0.97, 1.03, m))
    P_w = transform(se3_inv(T), P_c)
    mdesc = desc[src].copy()
    flip = rng.integers(0, 32, m)
    mdesc[np.arange(m), flip] ^= rng.integers(0, 256, m).astype(np.uint8)
    maxd = (np.linalg.norm(P_c, axis=1) * 1.2 ** lv[src]).astype(np.float32)
    return frame, T, P_w, mdesc, maxd


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("radius", [4.0, 15.0, 30.0])
def test_compiled_projection_search_equals_numpy(seed: int, radius: float) -> None:
    frame, T, P_w, desc, maxd = _scene(seed)
    ex = OrbExtractor(1000)
    a = Tracker(CAM, ex, Map(), TrackerConfig(compiled_search=True))
    b = Tracker(CAM, ex, Map(), TrackerConfig(compiled_search=False))
    ra = a.search_by_projection(frame, T, P_w, desc, maxd, radius)
    rb = b.search_by_projection(frame, T, P_w, desc, maxd, radius)
    assert len(ra[0]) > 50
    for x, y in zip(ra, rb, strict=True):
        assert np.array_equal(x, y)
    rb2 = b.search_by_projection(frame, T, P_w, desc, maxd, radius, ratio=None)
    ra2 = a.search_by_projection(frame, T, P_w, desc, maxd, radius, ratio=None)
    assert all(np.array_equal(x, y) for x, y in zip(ra2, rb2, strict=True))
    assert len(ra2[0]) >= len(ra[0])


@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_pose_gn_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 400
    P_c = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.2, 1.2, n), rng.uniform(1, 8, n)]
    T = se3_exp(rng.normal(0, 0.05, 6))
    z = CAM.project(P_c) + rng.normal(0, 0.7, (n, 3))
    bad = rng.random(n) < 0.2
    z[bad] += rng.normal(0, 20, (int(bad.sum()), 3))
    ur = z[:, 2].copy()
    ur[rng.random(n) < 0.3] = np.nan
    inv_s2 = 1.2 ** (-2.0 * rng.integers(0, 8, n))
    P_w = transform(se3_inv(T), P_c)
    a = optimize_pose(np.eye(4), P_w, z[:, :2], ur, inv_s2, CAM, compiled=True)
    b = optimize_pose(np.eye(4), P_w, z[:, :2], ur, inv_s2, CAM, compiled=False)
    assert np.array_equal(a.inliers, b.inliers) and a.n_inliers > 0.7 * n
    assert np.allclose(a.T_c_w, b.T_c_w, atol=1e-12)
    assert np.abs(a.T_c_w - T).max() < 0.01
