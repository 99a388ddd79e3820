"""Local BA in a worker process: same result as inline (bit for bit), preintegrations sent
once, worker errors reported without killing it, stale results not applied."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from test_slam_local_ba import CAM, T_B_C_EUROC, _build

from slam.ba_worker import BAWorker
from slam.camera import se3_exp
from slam.imu import ImuNoiseParams, make_params
from slam.local_ba import apply_solution, build_problem, local_bundle_adjustment, solve_problem


def _perturbed(seed: int = 0, inertial: bool = False):
    mp, T_true, _ = _build(seed)
    rng = np.random.default_rng(1)
    for k in (2, 3, 4, 5):
        mp.keyframes[k].T_w_c = se3_exp(rng.normal(0, [0.03] * 3 + [0.01] * 3)) @ T_true[k]
    if inertial:
        params = make_params(ImuNoiseParams(1.7e-4, 2e-3, 1.9e-5, 3e-3))
        for k, kf in mp.keyframes.items():
            kf.velocity_w, kf.bias = np.array([3.0, 0.0, 0.0]), np.zeros(6)
            if k > 0:
                pim = gtsam.PreintegratedCombinedMeasurements(params,
                                                              gtsam.imuBias.ConstantBias())
                for _ in range(10):
                    pim.integrateMeasurement(np.array([0.0, 0.0, 9.81]), np.zeros(3), 0.005)
                kf.preint, kf.prev_kf_id = pim, k - 1
    return mp


@pytest.fixture(scope="module")
def worker():
    w = BAWorker()
    yield w
    w.close()


@pytest.mark.parametrize("inertial", [False, True])
def test_worker_result_is_bit_identical_to_inline(worker: BAWorker, inertial: bool) -> None:
    a, b = _perturbed(inertial=inertial), _perturbed(inertial=inertial)
    before = a.keyframes[3].T_w_c.copy()
    res = local_bundle_adjustment(a, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC, inertial=inertial)
    assert not np.array_equal(a.keyframes[3].T_w_c, before)         # local poses applied
    assert res.skipped == "" and (res.n_imu_factors == 4 if inertial else True)
    prob = build_problem(b, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC, inertial=inertial)
    sol, tr = worker.solve(prob)
    assert tr.pims_sent == (5 if inertial else 0) and tr.rtt_ms >= tr.solve_ms > 0
    assert apply_solution(b, prob, sol) == res.n_outliers_removed
    for k in range(6):
        assert np.array_equal(a.keyframes[k].T_w_c, b.keyframes[k].T_w_c)
        if inertial:
            assert np.array_equal(a.keyframes[k].velocity_w, b.keyframes[k].velocity_w)
    ids = np.arange(b._n)
    assert np.array_equal(a.points(ids), b.points(ids))
    if inertial:                      # same preintegrations again: nothing re-sent
        _, tr2 = worker.solve(build_problem(b, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC,
                                            inertial=True))
        assert tr2.pims_sent == 0


def test_worker_error_is_raised_and_worker_keeps_serving(worker: BAWorker) -> None:
    mp = _perturbed()
    prob = build_problem(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC)
    bad = build_problem(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC)
    bad.obs_pt = bad.obs_pt + 10**6                 # points out of range
    with pytest.raises(RuntimeError, match="local BA worker"):
        worker.solve(bad)
    sol, _ = worker.solve(prob)
    assert sol.skipped == "" and sol.final_error < sol.initial_error


def test_dead_worker_is_restarted() -> None:
    w = BAWorker()
    try:
        w._proc.kill()
        w._proc.wait(5)
        mp = _perturbed()
        sol, _ = w.solve(build_problem(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC))
        assert w.restarts == 1 and sol.skipped == ""
    finally:
        w.close()


def test_stale_or_moved_results_are_not_applied() -> None:
    mp = _perturbed()
    prob = build_problem(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC)
    sol = solve_problem(prob)
    moved = se3_exp(np.array([0.1, 0, 0, 0, 0, 0])) @ mp.keyframes[3].T_w_c
    mp.keyframes[3].T_w_c = moved.copy()             # e.g. the edge's pose arrived meanwhile
    before = {k: mp.keyframes[k].T_w_c.copy() for k in mp.keyframes}
    apply_solution(mp, prob, sol)
    assert np.array_equal(mp.keyframes[3].T_w_c, moved)
    assert not np.array_equal(mp.keyframes[2].T_w_c, before[2])
    mp2 = _perturbed()
    prob2 = build_problem(mp2, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC)
    mp2.transform_world(np.eye(4))                   # new world frame: result is stale
    before2 = {k: mp2.keyframes[k].T_w_c.copy() for k in mp2.keyframes}
    assert apply_solution(mp2, prob2, solve_problem(prob2)) == 0
    assert all(np.array_equal(mp2.keyframes[k].T_w_c, before2[k]) for k in before2)


def test_weak_keyframe_is_held_fixed_and_diverged_solution_rejected() -> None:
    mp = _perturbed()
    kf = mp.keyframes[5]
    kf.point_ids[np.flatnonzero(kf.point_ids >= 0)[10:]] = -1      # sees only 10 points
    before = kf.T_w_c.copy()
    prob = build_problem(mp, [2, 3, 4, 5], [0, 1], CAM, T_B_C_EUROC)
    assert prob.local_ids == [2, 3, 4] and 5 in prob.fixed_ids
    sol = solve_problem(prob)
    bad = solve_problem(prob)
    bad.poses = bad.poses.copy()
    bad.poses[0, :3, 3] += 0.8                                      # a diverged solve
    pts = mp.points(prob.point_ids)
    assert apply_solution(mp, prob, bad) == 0 and "moved" in bad.rejected
    assert np.array_equal(mp.points(prob.point_ids), pts)           # nothing applied
    apply_solution(mp, prob, sol)
    assert sol.rejected == "" and np.array_equal(kf.T_w_c, before)
