"""Map-point fusion: duplicate points of one landmark are merged, missing observations added,
covisibility grows accordingly; wrong descriptors / wrong geometry are not fused."""

from __future__ import annotations

import numpy as np

from slam.camera import StereoCamera, se3_exp, se3_inv, transform
from slam.map import KeyFrame, Map
from slam.point_fusion import fuse_keyframe

CAM = StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 752, 480)


def _scene(seed: int = 0, n_pts: int = 300):
    """Landmarks with one fixed descriptor each; keyframe k observes every visible landmark
    (sub-pixel noise) and creates its OWN point for each (no sharing yet)."""
    rng = np.random.default_rng(seed)
    P = np.c_[rng.uniform(-3, 3, n_pts), rng.uniform(-1.5, 1.5, n_pts), rng.uniform(3, 7, n_pts)]
    desc = rng.integers(0, 256, (n_pts, 32), dtype=np.uint8)
    return rng, P, desc


def _keyframe(mp: Map, k: int, T_w_c: np.ndarray, P: np.ndarray, desc: np.ndarray,
              rng: np.random.Generator, create: bool = True) -> tuple[KeyFrame, np.ndarray]:
    z = CAM.project(transform(se3_inv(T_w_c), P))
    idx = np.flatnonzero(CAM.in_image(z[:, :2], 5))
    zz = z[idx] + rng.normal(0, 0.2, (len(idx), 3))
    kf = KeyFrame(k, k * 100_000_000, T_w_c.copy(), zz[:, :2].astype(np.float32),
                  desc[idx].copy(), np.full(len(idx), np.nan, np.float32),
                  np.full(len(idx), -1, np.int64), np.zeros(len(idx), np.int8),
                  zz[:, 2].astype(np.float32))
    mp.add_keyframe(kf)
    if create:
        mp.create_points(kf, np.arange(len(idx)), P[idx])
    return kf, idx


def test_fusion_merges_duplicates_and_builds_covisibility() -> None:
    rng, P, desc = _scene()
    mp = Map()
    T = [se3_exp(np.array([0.1 * k, 0.0, 0.03 * k, 0.0, 0.02 * k, 0.0])) for k in range(3)]
    kfs = [_keyframe(mp, k, T[k], P, desc, rng) for k in range(3)]
    assert mp.covisibility(2) == {}                   # every keyframe has its own points
    n_before = mp.n_points
    st = fuse_keyframe(mp, 2, CAM)
    common = np.intersect1d(np.intersect1d(kfs[0][1], kfs[1][1]), kfs[2][1])
    assert st.targets == 2 and st.merged > 0
    cv = mp.covisibility(2)
    # nearly every landmark seen by both keyframes is now one point
    assert cv[0] >= 0.9 * len(np.intersect1d(kfs[0][1], kfs[2][1]))
    assert cv[1] >= 0.9 * len(np.intersect1d(kfs[1][1], kfs[2][1]))
    assert mp.n_points <= n_before - 0.9 * len(common)
    assert set(st.changed) == {0, 1, 2}
    # every surviving point's observations are consistent with the keyframes' links
    for kf, _ in kfs:
        for i in np.flatnonzero(kf.point_ids >= 0).tolist():
            pid = int(kf.point_ids[i])
            assert mp.is_valid(np.array([pid]))[0]
            assert mp.observations(pid)[kf.id] == i
    # and a point is matched to its own landmark (same descriptor → same landmark)
    for kf, idx in kfs:
        ok = kf.point_ids >= 0
        lm = idx[ok]
        assert (mp.descriptors(kf.point_ids[ok]) == desc[lm]).all()


def test_fusion_adds_observations_for_unlinked_keypoints() -> None:
    rng, P, desc = _scene(1)
    mp = Map()
    T0, T1 = np.eye(4), se3_exp(np.array([0.1, 0.0, 0.0, 0.0, 0.01, 0.0]))
    _keyframe(mp, 0, T0, P, desc, rng)
    _, idx1 = _keyframe(mp, 1, T1, P, desc, rng, create=False)   # keypoints, no points
    st = fuse_keyframe(mp, 1, CAM, targets=[0])
    assert st.merged == 0 and st.added >= 0.9 * len(idx1)
    assert mp.covisibility(1)[0] == st.added


def test_fusion_rejects_wrong_descriptors_and_wrong_geometry() -> None:
    rng, P, desc = _scene(2)
    mp = Map()
    T0, T1 = np.eye(4), se3_exp(np.array([0.1, 0.0, 0.0, 0.0, 0.01, 0.0]))
    _keyframe(mp, 0, T0, P, desc, rng)
    kf1, _ = _keyframe(mp, 1, T1, P, desc, rng, create=False)
    kf1.descriptors[:] = rng.integers(0, 256, kf1.descriptors.shape, dtype=np.uint8)
    assert fuse_keyframe(mp, 1, CAM, targets=[0]).added == 0          # descriptors differ
    mp2 = Map()
    rng, P, desc = _scene(3)
    _keyframe(mp2, 0, T0, P, desc, rng)
    kf1, _ = _keyframe(mp2, 1, T1, P, desc, rng, create=False)
    kf1.keypoints += 8.0                                              # 8 px off: χ² fails
    assert fuse_keyframe(mp2, 1, CAM, targets=[0]).added == 0


def test_replace_point_moves_observations() -> None:
    rng, P, desc = _scene(4, 50)
    mp = Map()
    kf0, _ = _keyframe(mp, 0, np.eye(4), P, desc, rng)
    kf1, _ = _keyframe(mp, 1, np.eye(4), P, desc, rng)
    a, b = int(kf0.point_ids[0]), int(kf1.point_ids[0])
    assert mp.replace_point(b, a) == [1]
    assert not mp.is_valid(np.array([b]))[0]
    assert mp.observations(a) == {0: 0, 1: 0} and kf1.point_ids[0] == a
