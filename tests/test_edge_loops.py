"""Edge loop closing on real features: ORB retrieval + PnP verification + iSAM2 pose graph.

euroc-micro's keyframes revisit the same view, so there are true loops. The uploaded poses
are ground truth corrupted by a growing odometry drift (2 cm and 0.3° yaw per keyframe); the
verified loops must agree with the ground-truth relative pose, and the optimised global map
must remove most of the drift.
"""

from __future__ import annotations

import numpy as np
from edge_helpers import drift, upload_messages

from edge.global_map import DeviceMap


def test_loops_are_verified_and_remove_drift() -> None:
    msgs = upload_messages()
    gt = {m.kf_id: m.T_w_c.copy() for m in msgs}
    m = DeviceMap("dev0")
    loops = []
    for msg in msgs:
        msg.T_w_c = drift(gt[msg.kf_id], msg.kf_id)
        found = m.insert(msg)
        loops += found
        m.optimise(5 if found else 1)
    assert loops, "no loop found on euroc-micro's revisits"
    for lc in loops:
        T_gt = np.linalg.inv(gt[lc.cand_id]) @ gt[lc.query_id]
        assert lc.inliers >= 30
        assert np.linalg.norm(lc.T_cand_query[:3, 3] - T_gt[:3, 3]) < 0.15
        assert abs(lc.query_id - lc.cand_id) > m.p.loop_min_gap
    P = m.graph.poses()
    err_drift = np.mean([np.linalg.norm(drift(gt[k], k)[:3, 3] - gt[k][:3, 3]) for k in gt])
    err_opt = np.mean([np.linalg.norm(P[k][:3, 3] - gt[k][:3, 3]) for k in gt])
    print(f"\nloops {[(lc.cand_id, lc.query_id, lc.inliers) for lc in loops]}: mean position "
          f"error {err_drift * 100:.1f} cm drifted → {err_opt * 100:.1f} cm optimised")
    assert err_opt < 0.5 * err_drift


def test_no_loop_without_revisit() -> None:
    msgs = upload_messages()[:8]       # 8 consecutive keyframes: all within the min gap
    m = DeviceMap("dev0")
    assert not any(m.insert(x) for x in msgs)


def test_out_of_order_arrival_keeps_covisibility_links() -> None:
    msgs = upload_messages()[:6]
    in_order, shuffled = DeviceMap("dev0"), DeviceMap("dev0")
    for x in msgs:
        in_order.insert(x, detect=False)
    for i in (0, 2, 4, 1, 3, 5):
        shuffled.insert(msgs[i], detect=False)
    in_order.optimise()
    shuffled.optimise()
    assert shuffled.graph.n_factors >= in_order.graph.n_factors
    for k, T in in_order.graph.poses().items():     # same device poses → same map
        assert np.allclose(shuffled.graph.poses()[k], T, atol=1e-6)


def test_a_lone_or_inconsistent_loop_is_not_accepted() -> None:
    from slam.loop_closure import LoopCandidate

    msgs = upload_messages()
    m = DeviceMap("dev0")
    for x in msgs:
        m.insert(x, detect=False)
    est = m.graph.poses()

    def loop(c: int, q: int, shift_m: float = 0.0) -> LoopCandidate:
        T = np.linalg.inv(est[c]) @ est[q]
        T[:3, 3] += [shift_m, 0.0, 0.0]
        return LoopCandidate(c, q, T, 100, 20)

    true1, wrong, true2 = loop(0, 16), loop(4, 17, shift_m=1.0), loop(2, 18)
    assert m._accept_consistent(true1, est) == []        # alone: kept as a hypothesis only
    assert m._accept_consistent(wrong, est) == []        # disagrees with true1
    got = m._accept_consistent(true2, est)               # agrees with true1: both accepted
    assert {(h.cand_id, h.query_id) for h in got} == {(0, 16), (2, 18)}


def test_hull_fraction_measures_image_coverage() -> None:
    from slam.loop_closure import hull_fraction

    corners = np.array([[0, 0], [752, 0], [752, 480], [0, 480]], np.float32)
    assert hull_fraction(corners, 752, 480) == 1.0
    assert hull_fraction(np.array([[0, 0], [10, 10], [20, 20]], np.float32), 752, 480) == 0.0
    assert hull_fraction(corners[:2], 752, 480) == 0.0
    patch = np.random.default_rng(0).uniform(100, 175, (120, 2)).astype(np.float32)
    assert hull_fraction(patch, 752, 480) < 75 * 75 / (752 * 480)


def test_loops_covering_too_little_of_the_image_are_rejected_and_counted() -> None:
    from edge.global_map import MapParams

    msgs = upload_messages()
    m = DeviceMap("dev0")
    spreads = []
    for msg in msgs:
        m.insert(msg)
        spreads += [lc.spread for lc in m.last_verified]
    assert spreads and min(spreads) > 0.1       # euroc-micro's true revisits: wide coverage
    strict = DeviceMap("dev0", MapParams(loop_min_spread=max(spreads) + 0.01))
    assert not any(strict.insert(x) for x in msgs)
    st = strict.loop_stats
    assert st["verified"] == 0 and st["rejected_spread"] == len(spreads)
