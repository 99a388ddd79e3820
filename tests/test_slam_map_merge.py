"""Merging optimised keyframe poses (edge map / loop correction) into the device map."""

from __future__ import annotations

import numpy as np

from slam.camera import se3_exp, transform
from slam.map import KeyFrame, Map


def _kf(k: int, T: np.ndarray, n: int = 5) -> KeyFrame:
    return KeyFrame(k, k, T.copy(), np.zeros((n, 2), np.float32), np.zeros((n, 32), np.uint8),
                    np.ones(n, np.float32), np.full(n, -1, np.int64), np.zeros(n, np.int8),
                    np.full(n, np.nan, np.float32))


def test_corrections_move_listed_newer_keyframes_and_their_points() -> None:
    mp = Map()
    rng = np.random.default_rng(0)
    T = [se3_exp(np.array([0.2 * k, 0, 0, 0, 0.05 * k, 0])) for k in range(3)]
    P = {}
    for k in range(3):
        kf = _kf(k, T[k])
        mp.add_keyframe(kf)
        P[k] = rng.normal(0, 1, (5, 3)) + np.array([0.0, 0.0, 4.0])
        mp.create_points(kf, np.arange(5), P[k])
    C = se3_exp(np.array([0.3, -0.1, 0.05, 0.02, 0.0, 0.1]))       # a loop correction
    wv = mp.world_version
    assert mp.apply_corrections({1: C @ T[1]}) == 2                  # kf 1 and newer kf 2
    assert np.array_equal(mp.keyframes[0].T_w_c, T[0])               # older: untouched
    np.testing.assert_allclose(mp.keyframes[1].T_w_c, C @ T[1], atol=1e-12)
    np.testing.assert_allclose(mp.keyframes[2].T_w_c, C @ T[2], atol=1e-12)
    ids = {k: mp.keyframes[k].point_ids for k in range(3)}
    np.testing.assert_allclose(mp.points(ids[0]), P[0])
    for k in (1, 2):      # points keep their position relative to their keyframe
        np.testing.assert_allclose(mp.points(ids[k]), transform(C, P[k]), atol=1e-12)
    assert mp.world_version == wv + 1
    assert mp.apply_corrections({1: mp.keyframes[1].T_w_c.copy()}) == 2
    assert mp.world_version == wv + 1                                # no-op: no bump


def test_repeated_merges_keep_poses_rigid() -> None:
    """Each merge composes corrections with the poses; a slightly non-rigid edge pose (1e-8,
    as a float round trip gives) used to double its error per merge until the edge refused
    the device's uploads (rotation not orthonormal within 1e-3)."""
    mp = Map()
    for k in range(3):
        mp.add_keyframe(_kf(k, se3_exp(np.array([0.1 * k, 0, 0, 0, 0.02 * k, 0]))))
    rng = np.random.default_rng(1)
    for _ in range(60):
        T = mp.keyframes[1].T_w_c @ se3_exp(rng.normal(0, 0.01, 6))
        T[:3, :3] += rng.normal(0, 1e-8, (3, 3))                     # not quite a rotation
        mp.apply_corrections({1: T})
    for kf in mp.keyframes.values():
        R = kf.T_w_c[:3, :3]
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
