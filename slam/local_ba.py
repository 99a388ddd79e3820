"""Local bundle adjustment in GTSAM (Levenberg–Marquardt), stereo or visual-inertial.

Variables: body poses X(k) = T_w_b of the local keyframes K_loc and the map points L(p) they
observe; the fixed keyframes K_fixed enter as X(k) constrained by `NonlinearEqualityPose3`
(exactly constant: their values are bit-identical after optimisation; in VI, their
velocities get a firm prior (σ 0.05 m/s), their biases an equality). Observations are
`GenericStereoFactor3D` (u_l, u_r, v; Cal3_S2Stereo, body_P_sensor = T_B_C) where a right
column exists, else `GenericProjectionFactorCal3_S2`; σ = scale_factor**level pixels, Huber
kernel at √7.815 / √5.991. Visual-inertial: velocity V(k) and bias B(k) per keyframe and a
`CombinedImuFactor` between consecutive keyframes (`kf.prev_kf_id` → kf, `kf.preint`) when both
are in the problem; fixed keyframes also get V/B equality constraints; every local keyframe
has weak velocity/bias priors (keeps a keyframe without an IMU neighbour well posed).
After optimisation observations with χ² above the threshold are removed from the map.
Data is copied out of the map under its lock, optimised without the lock, written back
under the lock (only local keyframes and points still valid).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from slam.camera import StereoCamera, se3_inv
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


def _pose(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def local_bundle_adjustment(map_: Map, local_ids: list[int], fixed_ids: list[int],
                            cam: StereoCamera, T_B_C: np.ndarray, scale_factor: float = 1.2,
                            inertial: bool = False, max_iterations: int = 10,
                            min_observations: int = 1) -> BAResult:
    """Optimise local keyframe poses + their points with fixed keyframes held constant."""
    res = BAResult()
    t0 = time.perf_counter()
    local_ids = [k for k in dict.fromkeys(local_ids) if k in map_.keyframes]
    fixed_ids = [k for k in dict.fromkeys(fixed_ids) if k in map_.keyframes and k not in local_ids]
    if not local_ids:
        res.skipped = "no local keyframes"
        return res
    T_C_B = se3_inv(T_B_C)
    with map_.lock:
        kfs = {k: map_.keyframes[k] for k in local_ids + fixed_ids}
        pids = map_.local_point_ids(local_ids)
        P_w = map_.points(pids)
        poses = {k: kf.T_w_c @ T_C_B for k, kf in kfs.items()}
        obs: list[tuple[int, int, float, float, float, int]] = []   # kf, pid, u, v, ur, level
        for k, kf in kfs.items():
            idx = np.flatnonzero(kf.point_ids >= 0)
            sel = idx[np.isin(kf.point_ids[idx], pids)]
            for i in sel.tolist():
                obs.append((k, int(kf.point_ids[i]), float(kf.keypoints[i, 0]),
                            float(kf.keypoints[i, 1]), float(kf.right_x[i]), int(kf.levels[i])))
        imu = {k: (kf.prev_kf_id, kf.preint, kf.velocity_w, kf.bias) for k, kf in kfs.items()}
    if len(pids) == 0:
        res.skipped = "no map points"
        return res
    if not fixed_ids:
        # gauge: hold the oldest local keyframe (ORB-SLAM fixes the map's first keyframe)
        oldest = min(local_ids)
        fixed_ids = [oldest]
        local_ids = [k for k in local_ids if k != oldest]
        if not local_ids:
            res.skipped = "single keyframe"
            return res
    K = gtsam.Cal3_S2Stereo(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, cam.baseline)
    Km = gtsam.Cal3_S2(cam.fx, cam.fy, 0.0, cam.cx, cam.cy)
    body_P_cam = _pose(T_B_C)
    huber_s = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(CHI2_STEREO))
    huber_m = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(CHI2_MONO))
    noise_s = [gtsam.noiseModel.Robust.Create(
        huber_s, gtsam.noiseModel.Isotropic.Sigma(3, scale_factor**lv)) for lv in range(12)]
    noise_m = [gtsam.noiseModel.Robust.Create(
        huber_m, gtsam.noiseModel.Isotropic.Sigma(2, scale_factor**lv)) for lv in range(12)]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in local_ids + fixed_ids:
        values.insert(X(k), _pose(poses[k]))
    for k in fixed_ids:
        graph.add(gtsam.NonlinearEqualityPose3(X(k), values.atPose3(X(k))))
    for p, P in zip(pids.tolist(), P_w, strict=True):
        values.insert(L(p), P)
    factor_obs: list[tuple[int, int, bool, int]] = []     # kf, point, stereo, factor index
    for k, p, u, v, ur, lv in obs:
        if np.isfinite(ur):
            factor_obs.append((k, p, True, graph.size()))
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u, ur, v), noise_s[lv],
                                                  X(k), L(p), K, False, False, body_P_cam))
        else:
            factor_obs.append((k, p, False, graph.size()))
            graph.add(gtsam.GenericProjectionFactorCal3_S2(np.array([u, v]), noise_m[lv], X(k),
                                                           L(p), Km, False, False, body_P_cam))
    n_vis = graph.size()
    if inertial:
        res.n_imu_factors = _add_inertial(graph, values, local_ids, fixed_ids, imu, poses)
    res.n_local, res.n_fixed = len(local_ids), len(fixed_ids)
    res.n_points, res.n_observations = len(pids), len(obs)
    t1 = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-4)
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        res.initial_error = float(graph.error(values))
        # one LM step per call: GTSAM holds the GIL inside a call, so stepping lets the
        # tracking thread run between iterations (optimize() would block it throughout)
        prev = res.initial_error
        for _ in range(max_iterations):
            opt.iterate()
            time.sleep(0)
            err = float(opt.error())
            if prev - err <= 1e-4 * max(prev, 1e-12):
                break
            prev = err
        result = opt.values()
        res.iterations = int(opt.iterations())
        res.final_error = float(graph.error(result))
    except RuntimeError as e:      # indeterminant system etc.: keep the map as it was
        res.skipped = f"gtsam: {e}".splitlines()[0][:200]
        res.build_ms = (t1 - t0) * 1e3
        return res
    t2 = time.perf_counter()
    # outliers: whitened χ² of the un-robustified error
    bad: list[tuple[int, int]] = []
    for k, p, st, i in factor_obs:
        f = graph.at(i)
        e2 = 2.0 * f.error(result)   # robust error ≈ χ²/2 for inliers (Huber is quadratic)
        if e2 > (CHI2_STEREO if st else CHI2_MONO):
            bad.append((k, p))
    assert graph.size() >= n_vis
    with map_.lock:
        for k in local_ids:
            if k in map_.keyframes:
                map_.keyframes[k].T_w_c = result.atPose3(X(k)).matrix() @ T_B_C
                if inertial and result.exists(V(k)):
                    map_.keyframes[k].velocity_w = np.asarray(result.atVector(V(k)))
                    bb = result.atConstantBias(B(k))
                    map_.keyframes[k].bias = np.r_[bb.accelerometer(), bb.gyroscope()]
        valid = map_.is_valid(pids)
        newP = np.array([result.atPoint3(L(p)) for p in pids.tolist()])
        map_.set_points(pids[valid], newP[valid])
        for k, p in bad:
            map_.remove_observation(p, k)
        map_.version += 1
    res.n_outliers_removed = len(bad)
    res.build_ms = (t1 - t0) * 1e3
    res.optimise_ms = (time.perf_counter() - t1) * 1e3
    res.extra["lm_ms"] = (t2 - t1) * 1e3
    return res


def _add_inertial(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, local_ids: list[int],
                  fixed_ids: list[int], imu: dict, poses: dict) -> int:
    """Velocity/bias variables, CombinedImuFactors between consecutive keyframes, priors."""
    inside = set(local_ids) | set(fixed_ids)
    zero_b = np.zeros(6)
    for k in inside:
        _, _, vel, bias = imu[k]
        vel = np.zeros(3) if vel is None else vel
        bias = zero_b if bias is None else bias
        values.insert(V(k), np.asarray(vel, np.float64))
        values.insert(B(k), gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    vel_prior = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    bias_prior = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 0.1), np.full(3, 0.01)])
    fixed_v = gtsam.noiseModel.Isotropic.Sigma(3, 0.05)   # estimated before: a firm prior
    for k in fixed_ids:
        graph.add(gtsam.PriorFactorVector(V(k), values.atVector(V(k)), fixed_v))
        graph.add(gtsam.NonlinearEqualityConstantBias(B(k), values.atConstantBias(B(k))))
    for k in local_ids:
        graph.add(gtsam.PriorFactorVector(V(k), values.atVector(V(k)), vel_prior))
        graph.add(gtsam.PriorFactorConstantBias(B(k), values.atConstantBias(B(k)), bias_prior))
    n = 0
    for k in inside:
        prev, pim, _, _ = imu[k]
        if prev is None or pim is None or prev not in inside:
            continue
        if prev in fixed_ids and k in fixed_ids:
            continue
        graph.add(gtsam.CombinedImuFactor(X(prev), V(prev), X(k), V(k), B(prev), B(k), pim))
        n += 1
    return n
