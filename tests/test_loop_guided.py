"""Guided matching of a loop candidate's window (slam.loop_closure.guided_*): brute-force
agreement on random data, pose refinement and support on synthetic scenes, and the edge map's
use of it on euroc-micro's real revisits."""

from __future__ import annotations

import numpy as np
from edge_helpers import upload_messages
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.global_map import DeviceMap, MapParams
from slam.loop_closure import guided_matches, guided_support, hamming

K = np.array([[450.0, 0, 376.0], [0, 450.0, 240.0], [0, 0, 1]])
WH = (752, 480)


def _pose(rng: np.random.Generator, m: float, deg: float) -> np.ndarray:
    """A random rigid motion of `m` metres and `deg` degrees."""
    import cv2

    axis = rng.normal(size=3)
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))[0]
    t = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t / np.linalg.norm(t) * m
    return T


def _project(T_q_c: np.ndarray, X: np.ndarray) -> np.ndarray:
    P = X @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    return (P[:, :2] / P[:, 2:3]) @ K[:2, :2].T + K[:2, 2]


def test_hamming_counts_differing_bits() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 256, (50, 32), dtype=np.uint8), rng.integers(0, 256, (50, 32),
                                                                            dtype=np.uint8)
    want = np.unpackbits(np.bitwise_xor(a, b), axis=1).sum(axis=1)
    assert np.array_equal(hamming(a, b), want)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**16), st.floats(2.0, 20.0), st.integers(20, 120))
def test_guided_matches_agree_with_brute_force(seed: int, radius: float, max_ham: int) -> None:
    rng = np.random.default_rng(seed)
    n_pts, n_kp = 60, 80
    X = np.column_stack([rng.uniform(-2, 2, n_pts), rng.uniform(-1.5, 1.5, n_pts),
                         rng.uniform(0.5, 6, n_pts)])
    X[:5, 2] = -1.0                                       # behind the camera
    T_q_c = _pose(rng, 0.2, 5.0)
    kp = np.column_stack([rng.uniform(0, WH[0], n_kp), rng.uniform(0, WH[1], n_kp)])
    uv = _project(T_q_c, X[5:])
    kp[:30] = uv[:30] + rng.normal(0, radius / 2, (30, 2))   # many near, some within radius
    pd = rng.integers(0, 256, (n_pts, 32), dtype=np.uint8)
    qd = rng.integers(0, 256, (n_kp, 32), dtype=np.uint8)
    qd[:30] = pd[5:35]
    flips = rng.integers(0, 256, (30, 32), dtype=np.uint8) & rng.integers(0, 256, (30, 32),
                                                                           dtype=np.uint8)
    qd[:30] ^= flips & np.uint8(rng.integers(0, 256))
    pi, qi = guided_matches(T_q_c, kp, qd, X, pd, K, WH, radius, max_ham)
    # brute force: all admissible pairs, best keypoint per point, then best point per keypoint
    P = X @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    pairs = []
    for i in range(n_pts):
        if P[i, 2] <= 0.05:
            continue
        u = P[i, :2] / P[i, 2] @ K[:2, :2].T + K[:2, 2]
        if not (0 <= u[0] < WH[0] and 0 <= u[1] < WH[1]):
            continue
        for j in range(n_kp):
            d = int(np.unpackbits(pd[i] ^ qd[j]).sum())
            if np.linalg.norm(kp[j] - u) <= radius and d <= max_ham:
                pairs.append((d, i, j))
    best_p: dict[int, tuple[int, int, int]] = {}
    for d, i, j in sorted(pairs):
        best_p.setdefault(i, (d, i, j))
    best_q: dict[int, tuple[int, int, int]] = {}
    for d, i, j in sorted(best_p.values()):
        best_q.setdefault(j, (d, i, j))
    want = {(i, j) for _, i, j in best_q.values()}
    got = set(zip(pi.tolist(), qi.tolist(), strict=True))
    # ties in distance may pick another pair of equal distance: compare the distances
    assert len(got) == len(want)
    dist = {(i, j): int(np.unpackbits(pd[i] ^ qd[j]).sum()) for i, j in got | want}
    assert sorted(dist[p] for p in got) == sorted(dist[p] for p in want)


def _scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    X = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(2, 8, n)])
    return X, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def test_guided_support_refines_a_rough_pose_and_counts_the_place() -> None:
    rng = np.random.default_rng(3)
    X, D = _scene(rng, 400)
    T_q_c = _pose(rng, 0.5, 10.0)
    kp = _project(T_q_c, X) + rng.normal(0, 0.5, (400, 2))
    inside = (kp[:, 0] >= 0) & (kp[:, 0] < WH[0]) & (kp[:, 1] >= 0) & (kp[:, 1] < WH[1])
    kp, qd = kp[inside], D[inside]
    rough = T_q_c @ _pose(rng, 0.03, 0.5)                  # a PnP pose 3 cm / 0.5° off
    T, support, spread = guided_support(np.linalg.inv(rough), kp, qd, X, D, K, WH)
    T_true = np.linalg.inv(T_q_c)
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.01
    assert support >= 0.9 * inside.sum()
    assert spread > 0.5                     # the place's points cover the image


def test_a_pose_fitted_on_one_patch_has_little_support() -> None:
    rng = np.random.default_rng(4)
    X, D = _scene(rng, 400)
    T_q_c = _pose(rng, 0.5, 10.0)
    patch = np.flatnonzero((np.abs(X[:, 0]) < 0.6) & (np.abs(X[:, 1]) < 0.6))
    # the query sees the patch elsewhere: same descriptors, pixels fitted by a wrong pose;
    # the rest of its keypoints are another place (random descriptors)
    wrong = T_q_c @ _pose(rng, 1.5, 25.0)
    kp_patch = _project(T_q_c, X[patch])
    other = np.column_stack([rng.uniform(0, WH[0], 300), rng.uniform(0, WH[1], 300)])
    kp = np.vstack([kp_patch, other])
    qd = np.vstack([D[patch], rng.integers(0, 256, (300, 32), dtype=np.uint8)])
    # the patch's own pose: what PnP on the patch alone returns
    T_right, s_patch, spread_patch = guided_support(np.linalg.inv(T_q_c), kp, qd, X, D, K, WH)
    _, s_wrong, _ = guided_support(np.linalg.inv(wrong), kp, qd, X, D, K, WH)
    assert s_patch <= len(patch) + 5        # only the patch supports it, not the place
    assert s_wrong < 10
    assert spread_patch < 0.15              # and they cover the patch only
    assert np.allclose(T_right, np.linalg.inv(T_q_c), atol=0.05)


def _replay_loops(params: MapParams | None = None) -> tuple[DeviceMap, list]:
    """A fresh edge map fed euroc-micro's uploads (at ground truth) in order, optimised once
    after each as the edge does; (the map, every PnP-verified loop in order)."""
    m = DeviceMap("dev0", params)
    out = []
    for msg in upload_messages():
        m.insert(msg)
        out += m.last_verified
        m.optimise(1)
    return m, out


def test_edge_map_refines_loops_on_real_revisits_and_refuses_unsupported_ones() -> None:
    msgs = upload_messages()             # uploads at ground truth: locally exact windows
    gt = {m.kf_id: m.T_w_c.copy() for m in msgs}
    loops = _replay_loops

    def err(lc) -> float:
        T_gt = np.linalg.inv(gt[lc.cand_id]) @ gt[lc.query_id]
        return float(np.linalg.norm(lc.T_cand_query[:3, 3] - T_gt[:3, 3]))

    _, plain = loops(MapParams(loop_guided=False))
    _, guided = loops(MapParams())
    assert plain and len(plain) == len(guided)
    assert all(lc.support == -1 for lc in plain)
    assert all(lc.support >= lc.inliers for lc in guided)   # the window adds matches
    assert max(err(lc) for lc in guided) < 0.02
    assert sum(map(err, guided)) < sum(map(err, plain))
    strict, none = loops(MapParams(
        loop_min_support_spread=max(lc.support_spread for lc in guided) + 0.01))
    assert none == [] and strict.loop_stats["rejected_support"] == len(guided)


def test_projected_support_counts_the_points_a_fixed_pose_explains() -> None:
    from slam.loop_closure import projected_support

    rng = np.random.default_rng(5)
    X, D = _scene(rng, 300)
    T_q_c = _pose(rng, 0.3, 8.0)
    kp = _project(T_q_c, X) + rng.normal(0, 0.5, (300, 2))
    n_right = projected_support(T_q_c, kp, D, X, D, K, WH)
    n_off = projected_support(T_q_c @ _pose(rng, 0.5, 6.0), kp, D, X, D, K, WH)
    inside = ((kp[:, 0] >= 0) & (kp[:, 0] < WH[0]) & (kp[:, 1] >= 0) & (kp[:, 1] < WH[1]))
    assert n_right >= 0.9 * inside.sum() and n_off < 0.1 * n_right


def test_geometric_validation_checks_the_query_neighbours_and_counts_refusals() -> None:
    msgs = upload_messages()
    assert DeviceMap("dev0").p.loop_min_validated == 0          # off by default
    _, verified = _replay_loops(MapParams(loop_min_validated=1, loop_validate_matches=0))
    assert verified and all(len(lc.neighbour_support) >= 1 for lc in verified)
    assert all(max(lc.neighbour_support) >= 30 for lc in verified)   # neighbours see it too
    strict = DeviceMap("dev0", MapParams(loop_min_validated=3, loop_validate_matches=10**6))
    for msg in msgs:
        strict.insert(msg)
    assert strict.loop_stats["verified"] == 0
    assert strict.loop_stats["rejected_validation"] == len(verified)


def test_depth_agreement_tells_a_scaled_copy_from_the_place() -> None:
    from slam.loop_closure import depth_agreement

    rng = np.random.default_rng(11)
    X, _ = _scene(rng, 200)
    T_q_c = _pose(rng, 0.3, 6.0)
    z_true = (X @ T_q_c[:3, :3].T + T_q_c[:3, 3])[:, 2]
    fx, b = float(K[0, 0]), 0.11
    noisy = fx * b / (fx * b / z_true + rng.normal(0, 0.5, z_true.size))   # 0.5 px stereo
    share, bias, n = depth_agreement(T_q_c, X, noisy, fx, b)
    assert n == 200 and share > 0.95 and abs(bias) < 0.2
    # a copy of the place 15 % larger: the pose that projects it the same stands 15 % farther
    S = np.diag([1.15, 1.15, 1.15, 1.0])
    T_copy = S @ T_q_c @ np.linalg.inv(S)
    uv_place, uv_copy = _project(T_q_c, X), _project(T_copy, X * 1.15)
    assert np.allclose(uv_place, uv_copy)
    share_c, bias_c, _ = depth_agreement(T_copy, X * 1.15, noisy, fx, b)
    # predicted disparity 13 % too small: 0.8 px at 8 m, 3.2 px at 2 m
    assert share_c < share - 0.15 and bias_c < -1.0
    nodepth = np.full(200, np.nan)
    assert depth_agreement(T_q_c, X, nodepth, fx, b)[2] == 0


def test_edge_map_loops_on_real_revisits_agree_with_the_query_depth() -> None:
    msgs = upload_messages()
    _, verified = _replay_loops()
    assert verified and all(lc.depth_agree > 0.7 for lc in verified)
    assert all(abs(lc.depth_bias_px) < 0.5 for lc in verified)
    strict = DeviceMap("dev0", MapParams(loop_min_depth_agree=1.01))
    for msg in msgs:
        strict.insert(msg)
    assert strict.loop_stats["verified"] == 0
    assert strict.loop_stats["rejected_depth"] == len(verified)
    # the bias bound: just above the largest |bias| keeps every loop, just below refuses one
    worst = max(abs(lc.depth_bias_px) for lc in verified)
    for bound, refused in ((worst * 1.01, 0), (worst * 0.99, 1)):
        b, _ = _replay_loops(MapParams(loop_max_depth_bias_px=bound))
        assert b.loop_stats["rejected_depth"] >= refused
        if refused == 0:
            assert b.loop_stats["verified"] == len(verified)
