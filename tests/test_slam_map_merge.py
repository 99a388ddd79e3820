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


def test_device_only_keyframes_follow_their_edge_neighbours() -> None:
    """A partial upload: the edge holds 0, 5, 10 and its downlink moves 5 and 10 (a delta
    lists only moved keyframes). Device-only keyframes take the SE(3) interpolation of their
    neighbours' corrections (0 keeps its pose: identity), those newer than 10 take 10's, and
    every keyframe's points move with it; the relative pose of two device-only neighbours is
    nearly kept. Without `on_edge` (the old rule) 1–4 and 6–9 stayed in the old frame."""
    from slam.camera import se3_interpolate, se3_inv

    mp = Map()
    rng = np.random.default_rng(1)
    T = [se3_exp(np.array([0.1 * k, 0.02 * k, 0, 0, 0.03 * k, 0])) for k in range(13)]
    P = {}
    for k in range(13):
        kf = _kf(k, T[k])
        mp.add_keyframe(kf)
        P[k] = rng.normal(0, 1, (5, 3)) + np.array([0.0, 0.0, 4.0])
        mp.create_points(kf, np.arange(5), P[k])
    C5 = se3_exp(np.array([0.10, 0.0, 0.0, 0.0, 0.0, 0.04]))
    C10 = se3_exp(np.array([0.20, -0.05, 0.0, 0.0, 0.02, 0.08]))
    moved = mp.apply_corrections({5: C5 @ T[5], 10: C10 @ T[10]}, on_edge={0, 5, 10})
    assert moved == 12                                              # all but 0 (identity)
    np.testing.assert_allclose(mp.keyframes[0].T_w_c, T[0], atol=1e-12)
    np.testing.assert_allclose(mp.keyframes[5].T_w_c, C5 @ T[5], atol=1e-12)
    np.testing.assert_allclose(mp.keyframes[10].T_w_c, C10 @ T[10], atol=1e-12)
    for k in range(1, 13):
        if k in (5, 10):
            continue
        C = (se3_interpolate(np.eye(4), C5, k / 5) if k < 5 else
             se3_interpolate(C5, C10, (k - 5) / 5) if k < 10 else C10)
        np.testing.assert_allclose(mp.keyframes[k].T_w_c, C @ T[k], atol=1e-9)
        np.testing.assert_allclose(mp.points(mp.keyframes[k].point_ids), transform(C, P[k]),
                                   atol=1e-9)
    np.testing.assert_allclose(mp.points(mp.keyframes[0].point_ids), P[0])
    # consecutive keyframes: the change of their relative pose is spread over the gap (the
    # old rule put all of it between 9 and 10: ≈ 0.2 m)
    def jump(k: int) -> float:
        rel_old = se3_inv(T[k]) @ T[k + 1]
        rel_new = se3_inv(mp.keyframes[k].T_w_c) @ mp.keyframes[k + 1].T_w_c
        return float(np.linalg.norm(rel_new[:3, 3] - rel_old[:3, 3]))

    assert max(jump(k) for k in range(12)) < 0.05


def test_se3_interpolate_endpoints_and_midpoint() -> None:
    from slam.camera import se3_interpolate

    A = se3_exp(np.array([0.3, -0.2, 0.1, 0.1, 0.2, -0.3]))
    B = se3_exp(np.array([-0.1, 0.4, 0.2, -0.2, 0.1, 0.5]))
    np.testing.assert_allclose(se3_interpolate(A, B, 0.0), A, atol=1e-12)
    np.testing.assert_allclose(se3_interpolate(A, B, 1.0), B, atol=1e-12)
    M = se3_interpolate(A, B, 0.5)
    np.testing.assert_allclose(se3_interpolate(A, M, 1.0), M, atol=1e-12)
    R = M[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_merge_record_reports_the_jump_of_the_newest_keyframe() -> None:
    """device.run.merge_edge_poses: the edge moves its newest keyframe (2) by 0.1 m along x;
    the device-only keyframes 3, 4 beyond it move with it, so the record reports a 0.1 m
    jump of keyframe 4 and the listed move; merge_summary adds the records up."""
    from device.run import merge_edge_poses, merge_summary

    mp = Map()
    for k in range(5):
        mp.add_keyframe(_kf(k, se3_exp(np.array([0.2 * k, 0, 0, 0, 0, 0]))))
    shift = se3_exp(np.array([0.1, 0, 0, 0, 0, 0]))
    rec = merge_edge_poses(mp, {2: shift @ mp.keyframes[2].T_w_c}, {0, 1, 2}, 12.5)
    assert rec["listed"] == 1 and rec["moved"] == 3 and rec["newest_kf"] == 4
    assert abs(rec["newest_jump_m"] - 0.1) < 1e-12 and rec["newest_jump_deg"] < 1e-9
    assert abs(rec["listed_max_m"] - 0.1) < 1e-12
    np.testing.assert_allclose(mp.keyframes[1].T_w_c[:3, 3], [0.2, 0, 0], atol=1e-12)
    still = merge_edge_poses(mp, {2: mp.keyframes[2].T_w_c.copy()}, {0, 1, 2}, 13.0)
    assert still["newest_jump_m"] < 1e-12
    s = merge_summary([rec, still])
    assert s["n"] == 2 and s["keyframes_moved"] == 3 + still["moved"]
    assert abs(s["newest_jump_max_m"] - 0.1) < 1e-12 and abs(s["newest_jump_sum_m"] - 0.1) < 1e-9
    assert s["largest"][0] == [12.5, 0.1, 0.0]
    assert merge_summary([]) == {"n": 0, "keyframes_moved": 0, "listed_max_m": 0.0,
                                 "newest_jump_max_m": 0.0, "newest_jump_sum_m": 0.0,
                                 "newest_jump_max_deg": 0.0, "largest": []}
