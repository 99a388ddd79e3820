"""Local bundle adjustment in GTSAM (Levenberg–Marquardt), stereo or visual-inertial.

Three steps, so the GTSAM part can run in another process (slam.ba_worker; GTSAM holds the
GIL for a whole call, which would stall tracking in a thread):
1. `build_problem` copies a compact `BAProblem` (numpy arrays) out of the map under its lock:
   body poses T_w_b of K_loc ∪ K_fixed, the map points K_loc observes, every observation of
   them by those keyframes, and in VI mode velocities, biases and preintegrations.
2. `solve_problem` (pure, no map; elimination order points → keyframe states, sequential
   Cholesky): variables X(k) (body poses), L(p) (points); K_fixed
   enter constrained by `NonlinearEqualityPose3` (exactly constant: bit-identical after
   optimisation; in VI their velocities get a firm prior (σ 0.05 m/s), their biases an
   equality). Observations are `GenericStereoFactor3D` (u_l, u_r, v; Cal3_S2Stereo,
   body_P_sensor = T_B_C) where a right column exists, else `GenericProjectionFactorCal3_S2`;
   σ = scale_factor**level pixels, Huber kernel at √7.815 / √5.991. VI: velocity V(k), bias
   B(k) per keyframe and a `CombinedImuFactor` between consecutive keyframes (prev → k) when
   both are in the problem; weak velocity/bias priors on every local keyframe. Observations
   with χ² above the threshold after optimisation are reported as outliers.
3. `apply_solution` writes back under the lock: local keyframe poses (unless moved by someone
   else meanwhile), points still valid, outlier observations removed. Nothing is applied if
   the map changed world frame (`Map.world_version`) since the problem was built, or if a
   local keyframe moved more than MAX_MOVE_M (a diverged solve; `BASolution.rejected`).
   Keyframes inserted while the BA ran (and their new points) move rigidly with the
   correction of the problem's newest keyframe (`BASolution.propagated`).
`local_bundle_adjustment` = the three steps inline.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from slam.camera import StereoCamera, se3_inv, se3_normalize
from slam.map import Map
from slam.pose_opt import CHI2_MONO, CHI2_STEREO


@dataclass
class BAResult:
    """What one local BA did (counts; error = GTSAM graph error; times ms)."""

    n_local: int = 0
    n_fixed: int = 0
    n_points: int = 0
    n_observations: int = 0
    n_imu_factors: int = 0
    n_outliers_removed: int = 0
    iterations: int = 0
    initial_error: float = 0.0
    final_error: float = 0.0
    build_ms: float = 0.0
    optimise_ms: float = 0.0
    skipped: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def total_ms(self) -> float:
        return self.build_ms + self.optimise_ms


@dataclass
class BAProblem:
    """A local BA as arrays. Keyframe index i < n_local is local, else fixed; poses T_w_b."""

    kf_ids: np.ndarray            # (n,) int64: local ids then fixed ids
    n_local: int
    poses: np.ndarray             # (n,4,4) T_w_b
    point_ids: np.ndarray         # (m,) int64, sorted
    points: np.ndarray            # (m,3) world m
    obs_kf: np.ndarray            # (o,) int32 keyframe index
    obs_pt: np.ndarray            # (o,) int32 point index
    obs_uv: np.ndarray            # (o,2) float64 px, rectified left
    obs_ur: np.ndarray            # (o,) float64 px right column, nan = mono
    obs_level: np.ndarray         # (o,) int8 pyramid level
    cam: tuple[float, float, float, float, float]    # fx, fy, cx, cy, baseline
    T_B_C: np.ndarray
    scale_factor: float
    max_iterations: int
    world_version: int = 0
    inertial: bool = False
    velocities: np.ndarray | None = None    # (n,3) m/s
    biases: np.ndarray | None = None        # (n,6) acc, gyro
    prev: np.ndarray | None = None          # (n,) int: index of the IMU predecessor, -1 none
    pims: dict[int, Any] = field(default_factory=dict)   # kf id → preintegration prev→kf
    T_w_c0: np.ndarray | None = None        # (n,4,4) camera poses as read (moved-meanwhile check)

    @property
    def local_ids(self) -> list[int]:
        return self.kf_ids[: self.n_local].tolist()

    @property
    def fixed_ids(self) -> list[int]:
        return self.kf_ids[self.n_local:].tolist()


@dataclass
class BASolution:
    """Optimised local poses (n_local,4,4) T_w_b, points (m,3), outlier observation indices."""

    poses: np.ndarray
    points: np.ndarray
    outliers: np.ndarray
    velocities: np.ndarray | None = None
    biases: np.ndarray | None = None
    iterations: int = 0
    initial_error: float = 0.0
    final_error: float = 0.0
    n_imu_factors: int = 0
    graph_ms: float = 0.0         # building the GTSAM graph (solver side)
    lm_ms: float = 0.0            # LM iterations + outlier check
    cpu_ms: float = 0.0           # process CPU time of the solver
    skipped: str = ""
    aborted: bool = False         # stopped early by should_stop (a newer keyframe waits)
    rejected: str = ""            # set by apply_solution when not applied (why)
    propagated: int = 0           # newer keyframes moved with the newest one's correction


MIN_KF_OBSERVATIONS = 20     # a local keyframe seeing fewer map points is held fixed
MAX_MOVE_M = 0.5             # a BA moving a local keyframe further is rejected (not applied)


def build_problem(map_: Map, local_ids: list[int], fixed_ids: list[int], cam: StereoCamera,
                  T_B_C: np.ndarray, scale_factor: float = 1.2, inertial: bool = False,
                  max_iterations: int = 10) -> BAProblem | str:
    """Copy the local BA problem out of the map (under its lock); a str = why skipped.
    Local keyframes observing < MIN_KF_OBSERVATIONS map points are held fixed (a nearly
    unconstrained pose would drift)."""
    local_ids = [k for k in dict.fromkeys(local_ids) if k in map_.keyframes]
    fixed_ids = [k for k in dict.fromkeys(fixed_ids) if k in map_.keyframes and k not in local_ids]
    if not local_ids:
        return "no local keyframes"
    T_C_B = se3_inv(T_B_C)
    with map_.lock:
        pids = map_.local_point_ids(local_ids)
        if len(pids) == 0:
            return "no map points"
        weak = [k for k in local_ids if int(map_.is_valid(map_.keyframes[k].point_ids).sum())
                < MIN_KF_OBSERVATIONS]
        if weak and len(weak) < len(local_ids):
            local_ids = [k for k in local_ids if k not in weak]
            fixed_ids = fixed_ids + weak
        if not fixed_ids:
            # gauge: hold the oldest local keyframe (ORB-SLAM fixes the map's first keyframe)
            oldest = min(local_ids)
            fixed_ids = [oldest]
            local_ids = [k for k in local_ids if k != oldest]
            if not local_ids:
                return "single keyframe"
        ids = local_ids + fixed_ids
        kfs = [map_.keyframes[k] for k in ids]
        poses = np.array([kf.T_w_c @ T_C_B for kf in kfs])
        P_w = map_.points(pids)
        ok_k, ok_p, uv, ur, lv = [], [], [], [], []
        for i, kf in enumerate(kfs):
            idx = np.flatnonzero(kf.point_ids >= 0)
            j = np.searchsorted(pids, kf.point_ids[idx])
            j = np.minimum(j, len(pids) - 1)
            hit = pids[j] == kf.point_ids[idx]
            idx, j = idx[hit], j[hit]
            ok_k.append(np.full(len(idx), i, np.int32))
            ok_p.append(j.astype(np.int32))
            uv.append(kf.keypoints[idx].astype(np.float64))
            ur.append(kf.right_x[idx].astype(np.float64))
            lv.append(kf.levels[idx])
        prob = BAProblem(np.array(ids, np.int64), len(local_ids), poses, pids, P_w,
                         np.concatenate(ok_k), np.concatenate(ok_p), np.concatenate(uv),
                         np.concatenate(ur), np.concatenate(lv),
                         (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline),
                         np.asarray(T_B_C, np.float64).copy(), float(scale_factor),
                         int(max_iterations), map_.world_version, inertial,
                         T_w_c0=np.array([kf.T_w_c for kf in kfs]))
        if inertial:
            pos = {k: i for i, k in enumerate(ids)}
            prob.velocities = np.array([np.zeros(3) if kf.velocity_w is None else kf.velocity_w
                                        for kf in kfs], np.float64)
            prob.biases = np.array([np.zeros(6) if kf.bias is None else kf.bias for kf in kfs],
                                   np.float64)
            prob.prev = np.array([pos.get(kf.prev_kf_id, -1) if kf.preint is not None else -1
                                  for kf in kfs], np.int64)
            prob.pims = {kf.id: kf.preint for kf, p in zip(kfs, prob.prev, strict=True)
                         if p >= 0}
    return prob


def solve_problem(prob: BAProblem, should_stop: Callable[[], bool] | None = None
                  ) -> BASolution:
    """Optimise a `BAProblem` with GTSAM LM (no map access; see module doc). `should_stop`
    is polled after every LM iteration: True ends the optimisation there (the values so far
    are kept: LM only accepts steps that lower the error), as ORB-SLAM's abort flag."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    fx, fy, cx, cy, b = prob.cam
    K = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, b)
    Km = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    body_P_cam = gtsam.Pose3(prob.T_B_C)
    huber_s = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(CHI2_STEREO))
    huber_m = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(CHI2_MONO))
    sf = prob.scale_factor
    noise_s = [gtsam.noiseModel.Robust.Create(
        huber_s, gtsam.noiseModel.Isotropic.Sigma(3, sf**lv)) for lv in range(12)]
    noise_m = [gtsam.noiseModel.Robust.Create(
        huber_m, gtsam.noiseModel.Isotropic.Sigma(2, sf**lv)) for lv in range(12)]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    ids = prob.kf_ids.tolist()
    for k, T in zip(ids, prob.poses, strict=True):
        values.insert(X(k), gtsam.Pose3(T))
    for k in ids[prob.n_local:]:
        graph.add(gtsam.NonlinearEqualityPose3(X(k), values.atPose3(X(k))))
    pids = prob.point_ids.tolist()
    for p, P in zip(pids, prob.points, strict=True):
        values.insert(L(p), P)
    stereo = np.isfinite(prob.obs_ur)
    for kk, pp, (u, v), r, lv, st in zip(prob.obs_kf.tolist(), prob.obs_pt.tolist(),
                                         prob.obs_uv.tolist(), prob.obs_ur.tolist(),
                                         prob.obs_level.tolist(), stereo.tolist(), strict=True):
        if st:
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u, r, v), noise_s[lv],
                                                  X(ids[kk]), L(pids[pp]), K, False, False,
                                                  body_P_cam))
        else:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(
                np.array([u, v]), noise_m[lv], X(ids[kk]), L(pids[pp]), Km, False, False,
                body_P_cam))
    n_imu = _add_inertial(graph, values, prob) if prob.inertial else 0
    t1 = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(prob.max_iterations)
    params.setRelativeErrorTol(1e-4)
    # points first, then keyframe states (the Schur order of BA), sequential Cholesky:
    # 4-7x faster than COLAMD + multifrontal on V102 local maps, same optimum
    params.setOrdering(_ordering(prob))
    params.setLinearSolverType("SEQUENTIAL_CHOLESKY")
    sol = BASolution(prob.poses[: prob.n_local].copy(), prob.points.copy(),
                     np.zeros(0, np.int64), n_imu_factors=n_imu, graph_ms=(t1 - t0) * 1e3)
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        sol.initial_error = float(graph.error(values))
        prev = sol.initial_error
        for _ in range(prob.max_iterations):
            opt.iterate()
            time.sleep(0)           # inline (threaded) use: let other threads run in between
            err = float(opt.error())
            if prev - err <= 1e-4 * max(prev, 1e-12):
                break
            prev = err
            if should_stop is not None and should_stop():
                sol.aborted = True
                break
        result = opt.values()
        sol.iterations = int(opt.iterations())
        sol.final_error = float(graph.error(result))
    except RuntimeError as e:      # indeterminant system etc.: keep the map as it was
        sol.skipped = f"gtsam: {e}".splitlines()[0][:200]
        sol.cpu_ms = (time.process_time() - c0) * 1e3
        return sol
    all_poses = np.array([result.atPose3(X(k)).matrix() for k in ids])
    sol.poses = all_poses[: prob.n_local]
    sol.points = np.array([result.atPoint3(L(p)) for p in pids]).reshape(-1, 3)
    # outliers: whitened squared reprojection error above χ²(95%) (beyond the Huber knee)
    chi2 = reprojection_chi2(prob, all_poses, sol.points)
    sol.outliers = np.flatnonzero(chi2 > np.where(stereo, CHI2_STEREO, CHI2_MONO))
    if prob.inertial:
        sol.velocities = np.array([result.atVector(V(k)) for k in ids[: prob.n_local]])
        bb = [result.atConstantBias(B(k)) for k in ids[: prob.n_local]]
        sol.biases = np.array([np.r_[x.accelerometer(), x.gyroscope()] for x in bb])
    sol.lm_ms = (time.perf_counter() - t1) * 1e3
    sol.cpu_ms = (time.process_time() - c0) * 1e3
    return sol


def reprojection_chi2(prob: BAProblem, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Per observation ‖z − π(T_c_w·P)‖² / σ² (σ = scale_factor**level; mono: u, v only)
    for body poses (n,4,4) T_w_b and points (m,3)."""
    fx, fy, cx, cy, b = prob.cam
    T_c_w = np.linalg.inv(poses @ prob.T_B_C)[prob.obs_kf]          # (o,4,4)
    P = points[prob.obs_pt]
    Pc = np.einsum("oij,oj->oi", T_c_w[:, :3, :3], P) + T_c_w[:, :3, 3]
    z = np.where(np.abs(Pc[:, 2]) > 1e-9, Pc[:, 2], 1e-9)
    u = fx * Pc[:, 0] / z + cx
    v = fy * Pc[:, 1] / z + cy
    ur = u - fx * b / z
    e2 = (prob.obs_uv[:, 0] - u) ** 2 + (prob.obs_uv[:, 1] - v) ** 2
    st = np.isfinite(prob.obs_ur)
    e2 = e2 + np.where(st, (np.where(st, prob.obs_ur, 0.0) - ur) ** 2, 0.0)
    e2[z <= 0] = np.inf
    return e2 / prob.scale_factor ** (2.0 * prob.obs_level.astype(np.float64))


def _ordering(prob: BAProblem) -> gtsam.Ordering:
    o = gtsam.Ordering()
    for p in prob.point_ids.tolist():
        o.push_back(L(p))
    for k in prob.kf_ids.tolist():
        o.push_back(X(k))
        if prob.inertial:
            o.push_back(V(k))
            o.push_back(B(k))
    return o


def apply_solution(map_: Map, prob: BAProblem, sol: BASolution) -> int:
    """Write the solution into the map (see module doc); returns outliers removed."""
    if sol.skipped:
        return 0
    T_B_C = prob.T_B_C
    move = np.linalg.norm(sol.poses[:, :3, 3] - prob.poses[: prob.n_local, :3, 3], axis=1)
    if len(move) and float(move.max()) > MAX_MOVE_M:
        sol.rejected = f"keyframe moved {move.max():.2f} m > {MAX_MOVE_M} m"
        return 0
    with map_.lock:
        if map_.world_version != prob.world_version:
            sol.rejected = "stale: map re-expressed in a new world frame"
            return 0
        for i, k in enumerate(prob.local_ids):
            kf = map_.keyframes.get(k)
            if kf is None or (prob.T_w_c0 is not None
                              and not np.array_equal(kf.T_w_c, prob.T_w_c0[i])):
                continue                     # removed, or moved by someone else (edge)
            kf.T_w_c = sol.poses[i] @ T_B_C
            if sol.velocities is not None and sol.biases is not None:
                kf.velocity_w = sol.velocities[i].copy()
                kf.bias = sol.biases[i].copy()
        valid = map_.is_valid(prob.point_ids)
        map_.set_points(prob.point_ids[valid], sol.points[valid])
        sol.propagated = _propagate_to_newer(map_, prob, sol)
        n = 0
        for o in sol.outliers.tolist():
            k = int(prob.kf_ids[prob.obs_kf[o]])
            p = int(prob.point_ids[prob.obs_pt[o]])
            if map_.observations(p).get(k) is not None:
                map_.remove_observation(p, k)
                n += 1
        map_.version += 1
    return n


def _propagate_to_newer(map_: Map, prob: BAProblem, sol: BASolution) -> int:
    """Keyframes inserted while the BA ran (ids above the problem's newest) were tracked
    against the uncorrected map: move them, and the points they created, rigidly with the
    correction of the problem's newest keyframe (when it is local), so the map stays
    consistent until their own BA. Returns how many keyframes were moved."""
    newest = int(prob.kf_ids.max())
    loc = prob.local_ids
    newer = [k for k in map_.keyframes if k > newest]
    if not newer or newest not in loc or prob.T_w_c0 is None:
        return 0
    i = loc.index(newest)
    T_corr = se3_normalize((sol.poses[i] @ prob.T_B_C) @ se3_inv(prob.T_w_c0[i]))
    for k in newer:
        kf = map_.keyframes[k]
        kf.T_w_c = se3_normalize(T_corr @ kf.T_w_c)
        if kf.velocity_w is not None:
            kf.velocity_w = T_corr[:3, :3] @ kf.velocity_w
    pids = map_.recent_point_ids(newest + 1)
    if len(pids):
        P = map_.points(pids)
        map_.set_points(pids, P @ T_corr[:3, :3].T + T_corr[:3, 3])
    return len(newer)


def result_of(prob: BAProblem, sol: BASolution, n_removed: int) -> BAResult:
    """BAResult counts of a solved problem (times filled by the caller)."""
    return BAResult(n_local=prob.n_local, n_fixed=len(prob.kf_ids) - prob.n_local,
                    n_points=len(prob.point_ids), n_observations=len(prob.obs_kf),
                    n_imu_factors=sol.n_imu_factors, n_outliers_removed=n_removed,
                    iterations=sol.iterations, initial_error=sol.initial_error,
                    final_error=sol.final_error, skipped=sol.skipped,
                    extra={"aborted": sol.aborted, "rejected": sol.rejected,
                           "propagated": sol.propagated})


def local_bundle_adjustment(map_: Map, local_ids: list[int], fixed_ids: list[int],
                            cam: StereoCamera, T_B_C: np.ndarray, scale_factor: float = 1.2,
                            inertial: bool = False, max_iterations: int = 10,
                            should_stop: Callable[[], bool] | None = None) -> BAResult:
    """Optimise local keyframe poses + their points with fixed keyframes held constant
    (build, solve and apply in this thread; should_stop as in solve_problem)."""
    t0 = time.perf_counter()
    prob = build_problem(map_, local_ids, fixed_ids, cam, T_B_C, scale_factor, inertial,
                         max_iterations)
    if isinstance(prob, str):
        return BAResult(skipped=prob)
    t1 = time.perf_counter()
    sol = solve_problem(prob, should_stop)
    t2 = time.perf_counter()
    n = apply_solution(map_, prob, sol)
    t3 = time.perf_counter()
    res = result_of(prob, sol, n)
    res.build_ms = (t1 - t0) * 1e3 + sol.graph_ms
    res.optimise_ms = (t3 - t2) * 1e3 + sol.lm_ms
    res.extra.update(extract_ms=(t1 - t0) * 1e3, solve_ms=(t2 - t1) * 1e3,
                     solve_cpu_ms=sol.cpu_ms, apply_ms=(t3 - t2) * 1e3, lm_ms=sol.lm_ms)
    return res


def _add_inertial(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                  prob: BAProblem) -> int:
    """Velocity/bias variables, CombinedImuFactors between consecutive keyframes, priors."""
    assert prob.velocities is not None and prob.biases is not None and prob.prev is not None
    ids = prob.kf_ids.tolist()
    for k, vel, bias in zip(ids, prob.velocities, prob.biases, strict=True):
        values.insert(V(k), np.asarray(vel, np.float64))
        values.insert(B(k), gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    vel_prior = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    bias_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.1), np.full(3, 0.01)])
    fixed_v = gtsam.noiseModel.Isotropic.Sigma(3, 0.05)   # estimated before: a firm prior
    for k in ids[prob.n_local:]:
        graph.add(gtsam.PriorFactorVector(V(k), values.atVector(V(k)), fixed_v))
        graph.add(gtsam.NonlinearEqualityConstantBias(B(k), values.atConstantBias(B(k))))
    for k in ids[: prob.n_local]:
        graph.add(gtsam.PriorFactorVector(V(k), values.atVector(V(k)), vel_prior))
        graph.add(gtsam.PriorFactorConstantBias(B(k), values.atConstantBias(B(k)), bias_prior))
    n = 0
    for i, (k, j) in enumerate(zip(ids, prob.prev.tolist(), strict=True)):
        if j < 0 or (i >= prob.n_local and j >= prob.n_local):
            continue                         # no predecessor, or both fixed
        pim = prob.pims.get(k)
        if pim is None:
            continue
        kp = ids[j]
        graph.add(gtsam.CombinedImuFactor(X(kp), V(kp), X(k), V(k), B(kp), B(k), pim))
        n += 1
    return n
