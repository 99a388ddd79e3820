"""The edge's global map of a stereo-inertial device: a visual-inertial pose graph (iSAM2).

It keeps the factors of slam.global_pose_graph.GlobalPoseGraph (covisibility/odometry
between-factors from the device's estimates, PnP loops with a Huber kernel, a prior on the
first keyframe) and adds the IMU preintegration each upload carries (the paper's VI global map;
GTSAM's ImuFactorsExample; ORB-SLAM3's inertial edges between consecutive keyframes).

Frames. Uploads carry T_w_c (world ← rectified left camera). The pose variables are the IMU's
own poses X_k = T_w_b = T_w_c · T_c_b (T_c_b = T_b_c⁻¹, ImuCalib from the upload), since the
IMU factor relates body poses. A camera-relative measurement T_ci_cj becomes
T_bi_bj = T_b_c T_ci_cj T_c_b with covariance Σ_b = Ad(T_b_c) Σ_c Ad(T_b_c)ᵀ (GTSAM's right
perturbation, [rot, trans]); `poses()` converts back to T_w_c.

Variables: X(k) = k (Pose3, the keyframe id, as GlobalPoseGraph), and for keyframes an IMU
delta touches V(k) = symbol('v', k) (IMU velocity in the world, m/s) and B(k) = symbol('b', k)
(imuBias.ConstantBias: acc m/s², gyro rad/s).

Per IMU delta i→k (wire.schemas.ImuDelta: ΔR, Δv, Δp, Δt, linearisation bias, Σ of [δφ, δv, δp]):
- gtsam.ImuFactor(X_i, V_i, X_k, V_k, B_i) on a PreintegratedImuMeasurements that reproduces the
  uploaded ΔR, Δv, Δp, Δt exactly (`preintegration_of`; GTSAM's Python API has no constructor
  from stored deltas), its noise model replaced by the uploaded Σ in GTSAM's [rot, pos, vel]
  order. Its bias Jacobians are those of the synthetic samples (constant rate, linearly varying
  specific force), not of the real ones: against re-preintegrating the real V1_01 samples, the
  first-order bias correction is off by ≤ 0.03 mm / 0.3 mm/s over 0.25 s for a bias change of
  0.05 m/s² or 0.005 rad/s, and by ≤ 2.3 mm / 5 mm/s over 1 s (experiments.edge_vi_bench);
- BetweenFactorConstantBias(B_i, B_k, 0), σ = random walk · √Δt;
- a prior on the first bias of each bias chain, at the uploaded linearisation bias
  (σ `bias_prior_acc` m/s², `bias_prior_gyro` rad/s). No velocity prior is needed:
  p_k − p_i − v_i Δt − ½ g Δt² = R_i Δp fixes v_i from the poses.

Between-factors use the device's relative poses read at one instant (`rel`, see
GlobalPoseGraph: the device's world frame moves when it merges the edge's map), moved to the
body frame as above.

Difference to GlobalPoseGraph: its fallback link to the nearest earlier keyframe (the device's
own relative pose at full weight, added even with no shared map point) is left out when an IMU
factor from an earlier keyframe ends at the new one — across a covisibility gap the edge relies
on the IMU, not on the device's estimate. The graph stays connected either way.

A delta whose start keyframe is not on the edge yet (out-of-order arrival) waits for it; its
keyframe gets the fallback link as a stand-in, removed from iSAM2 in the update that adds the
IMU factor once the start keyframe arrives (a component held only by a weak prior would be
ill-conditioned next to the IMU factors' information, ~1e10).
A keyframe j uploaded after a later one k (the upload policy skipped it, then sent it): its
delta i→j lies inside the factor i→k already in the graph; i→k is replaced by i→j and j→k
(wire.imu.split: exact for the device's composed deltas), counted in `n_split`.
A delta is refused and counted in `imu_rejected[reason]` when it runs backwards in time
("order"), its Δt disagrees with the keyframes' timestamps by more than `dt_tol_s` ("dt"), its
interval overlaps an IMU factor already in the graph ("overlap": no double counting), or its Σ
is numerically singular ("cov").
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable

import gtsam
import numpy as np

from slam.global_pose_graph import isam2_params, link_choice, solver_stats
from slam.robust_isam import RecoveringISAM2, pose_fallbacks
from wire.imu import GTSAM_TO_PHI_V_P, split
from wire.schemas import ImuCalib, ImuDelta


def V(k: int) -> int:
    """Velocity key of keyframe k."""
    return gtsam.symbol("v", k)


def B(k: int) -> int:
    """Bias key of keyframe k."""
    return gtsam.symbol("b", k)


def _cov_noise(Ad: np.ndarray, rot_rad: float, trans_m: float) -> gtsam.noiseModel.Base:
    """Gaussian noise of a diagonal camera-frame σ moved to the body frame by Ad."""
    S = np.diag([rot_rad**2] * 3 + [trans_m**2] * 3)
    C = Ad @ S @ Ad.T
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (C + C.T))


def preintegration_of(d: ImuDelta, gravity_w: np.ndarray,
                      n_steps: int = 8) -> gtsam.PreintegratedImuMeasurements:
    """A GTSAM preintegration with exactly d's ΔR, Δv, Δp, Δt and bias linearisation point.

    Synthetic samples over n_steps equal steps h = Δt/n: gyro ω = Log(ΔR)/Δt (+ b_g), so
    R_m = Exp(ω m h) and ΔR is exact; specific force a_m = a0 + c_m a1 (+ b_a), c_m centred,
    with (a0, a1) solving the 6×6 linear system Δv = Σ R_m a_m h,
    Δp = Σ R_m a_m h² (n − m − ½) (GTSAM's step: p += v h + ½ R a h², v += R a h)."""
    n, dt = int(n_steps), float(d.dt_s)
    h = dt / n
    w = gtsam.Rot3.Logmap(gtsam.Rot3(d.dR)) / dt
    Rs = [gtsam.Rot3.Expmap(w * h * m).matrix() for m in range(n)]
    c = [(m - (n - 1) / 2) / n for m in range(n)]
    wp = [h * h * (n - m - 0.5) for m in range(n)]
    M = np.zeros((6, 6))
    for R, cm, pm in zip(Rs, c, wp, strict=True):
        M[:3, :3] += R * h
        M[:3, 3:] += cm * R * h
        M[3:, :3] += pm * R
        M[3:, 3:] += pm * cm * R
    x = np.linalg.solve(M, np.r_[d.dv, d.dp])
    p = gtsam.PreintegrationParams(np.asarray(gravity_w, np.float64))
    # sample noise only shapes the covariance, which the factor replaces by the uploaded Σ
    p.setAccelerometerCovariance(np.eye(3) * 1e-6)
    p.setGyroscopeCovariance(np.eye(3) * 1e-8)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias(d.bias_a, d.bias_g))
    for m in range(n):
        pim.integrateMeasurement(x[:3] + c[m] * x[3:] + d.bias_a, w + d.bias_g, h)
    return pim


class VIPoseGraph:
    """Incremental VI pose graph over keyframe ids (see module doc); same interface as
    GlobalPoseGraph plus `imu` / `t_ns` in add_keyframe. Not thread-safe."""

    def __init__(self, calib: ImuCalib, odo_rot_sigma: float = 0.01,
                 odo_trans_sigma: float = 0.03, loop_rot_sigma: float = 0.005,
                 loop_trans_sigma: float = 0.01, covis_ref: int = 50, max_links: int = 6,
                 bias_prior_acc: float = 0.1, bias_prior_gyro: float = 0.01,
                 dt_tol_s: float = 0.005):
        self.calib = calib
        self.T_b_c = np.asarray(calib.T_b_c, np.float64)
        self.T_c_b = np.linalg.inv(self.T_b_c)
        self._Ad = gtsam.Pose3(self.T_b_c).AdjointMap()
        self.g = np.asarray(calib.gravity_w, np.float64)
        self.odo = (odo_rot_sigma, odo_trans_sigma)
        self.loop = (loop_rot_sigma, loop_trans_sigma)
        self.covis_ref, self.max_links = covis_ref, max_links
        self.bias_sigmas = np.array([bias_prior_acc] * 3 + [bias_prior_gyro] * 3)
        self.dt_tol_s = dt_tol_s
        self._solver = RecoveringISAM2(isam2_params)
        self._new: list[tuple[gtsam.NonlinearFactor, int | None]] = []   # (factor, stand-in of)
        self._init = gtsam.Values()
        self._batch_imu: list[tuple[int, int]] = []   # IMU factors (i, k) of the pending batch
        self._imu_delta: dict[tuple[int, int], ImuDelta] = {}   # delta of each IMU factor
        self._imu_handles: dict[tuple[int, int], list[int]] = {}  # its solver handles
        self._split: set[tuple[int, int]] = set()     # IMU factors to replace next update
        self._batch_nav: list[int] = []               # keyframes whose V/B the batch adds
        self._stand_in: dict[int, list[int]] = {}     # kf → solver handles of its stand-in
        self._drop: set[int] = set()                  # kfs whose stand-in goes next update
        self.n_removed = 0
        self._device_T: dict[int, np.ndarray] = {}    # device T_w_b
        self._est: dict[int, np.ndarray] = {}         # estimated T_w_b
        self._vel: dict[int, np.ndarray] = {}
        self._bias: dict[int, gtsam.imuBias.ConstantBias] = {}
        self._t_ns: dict[int, int] = {}
        self._pending: dict[int, list[tuple[int, ImuDelta]]] = defaultdict(list)
        self._intervals: list[tuple[int, int]] = []   # (t_i, t_k) ns of IMU factors
        self.imu_edges: list[tuple[int, int]] = []
        self.imu_rejected: dict[str, int] = defaultdict(int)
        self.n_loops = 0
        self.n_factors = 0
        self.n_stale_links = 0
        self.n_split = 0              # IMU factors split by a keyframe that came late
        self.n_fallbacks = 0          # batches GTSAM refused, replaced by a safer one
        self.n_dropped_factors = 0

    # ---------------------------------------------------------------- GlobalPoseGraph API
    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._device_T

    def __len__(self) -> int:
        return len(self._device_T)

    def ids(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return list(self._device_T)

    def add_keyframe(self, kf_id: int, T_w_c_device: np.ndarray,
                     covis: dict[int, int] | None = None, imu: ImuDelta | None = None,
                     t_ns: int | None = None,
                     rel: dict[int, np.ndarray] | None = None) -> None:
        """Add a keyframe: device pose T_w_c, covisibility {other id: points}, its IMU delta
        from `imu.prev_kf_id` (None: none), its timestamp (ns; needed with any delta) and the
        device's relative camera poses rel = {other id: T_c_other_c_this} read at one instant
        (GlobalPoseGraph.add_keyframe; None: from the stored device poses)."""
        if kf_id in self._device_T:
            return
        T = np.asarray(T_w_c_device, np.float64) @ self.T_c_b
        if t_ns is not None:
            self._t_ns[kf_id] = int(t_ns)
        imu_now: list[tuple[int, int, ImuDelta]] = []
        awaiting = False      # its delta waits for a start keyframe that has not arrived
        if imu is not None and t_ns is not None:
            if imu.prev_kf_id in self._device_T:
                imu_now.append((imu.prev_kf_id, kf_id, imu))
            else:
                self._pending[imu.prev_kf_id].append((kf_id, imu))
                awaiting = True
        elif imu is not None:
            self.imu_rejected["no_time"] += 1
        for later, d in self._pending.pop(kf_id, []):
            imu_now.append((kf_id, later, d))
        imu_now = [e for i, k, d in imu_now for e in self._split_late(i, k, d)]
        imu_now = [e for e in imu_now if self._accept(*e)]
        # a bridge from this keyframe has come: the later keyframe's stand-in link goes
        self._drop.update(k for _, k, _ in imu_now if k != kf_id)
        # GlobalPoseGraph's fallback link only when no IMU factor ends here
        ends_here = any(k == kf_id for _, k, _ in imu_now)
        links, added, stale = link_choice(kf_id, list(self._device_T), covis or {}, rel,
                                          self.max_links, self.covis_ref, not ends_here)
        self.n_stale_links += stale
        fallback = (added, links[added]) if added is not None else None

        def rel_pose(other: int) -> np.ndarray:   # T_b_other_b_this
            if rel is not None and other in rel:
                return self.T_b_c @ np.asarray(rel[other], np.float64) @ self.T_c_b
            return np.linalg.inv(self._device_T[other]) @ T

        if not self._device_T:
            self._add(gtsam.PriorFactorPose3(kf_id, gtsam.Pose3(T),
                                             _cov_noise(self._Ad, 1e-4, 1e-4)))
            init = T
        elif links:
            ref = max(links, key=lambda k: links[k])
            init = self._est[ref] @ rel_pose(ref)
        elif imu_now:
            init = self._imu_init(kf_id, T, imu_now[0], rel_pose)
        else:
            init = T
        for other, w in links.items():
            T_o_k = rel_pose(other)
            s = float(np.sqrt(self.covis_ref / min(max(w, 1.0), self.covis_ref)))
            stand_in = awaiting and fallback is not None and other == fallback[0]
            self._add(gtsam.BetweenFactorPose3(
                other, kf_id, gtsam.Pose3(T_o_k),
                _cov_noise(self._Ad, self.odo[0] * s, self.odo[1] * s)),
                kf_id if stand_in else None)
            self.n_factors += 1
        if not links and not imu_now and self._device_T:
            self._add(gtsam.PriorFactorPose3(kf_id, gtsam.Pose3(T),
                                             _cov_noise(self._Ad, 1.0, 10.0)))
        self._init.insert(kf_id, gtsam.Pose3(init))
        self._device_T[kf_id] = T
        self._est[kf_id] = init
        for i, k, d in imu_now:
            self._add_imu(i, k, d)

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray) -> None:
        """Loop constraint (T_a_b = pose of camera b in camera a's frame)."""
        if a not in self._device_T or b not in self._device_T:
            raise KeyError(f"loop {a}-{b}: keyframe not in the graph")
        T = self.T_b_c @ np.asarray(T_a_b, np.float64) @ self.T_c_b
        C = self._Ad @ np.diag([self.loop[0]**2] * 3 + [self.loop[1]**2] * 3) @ self._Ad.T
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(3.0),
            gtsam.noiseModel.Gaussian.Covariance(0.5 * (C + C.T)))
        self._add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(T), noise))
        self.n_loops += 1
        self.n_factors += 1

    def update(self, n_iter: int = 1) -> None:
        """Feed new factors/values to iSAM2 and iterate `n_iter` times. A batch GTSAM refuses
        (slam.robust_isam) is replaced by its pose factors (its IMU factors refused as
        imu_rejected["solve"], stand-ins kept), then by weak priors on its poses alone."""
        factors, tags = [], []
        for f, tag in self._new:
            # a stand-in dropped, or an IMU factor split, before it was sent
            if tag is None or (tag not in self._drop and tag not in self._split):
                factors.append(f)
                tags.append(tag)
        remove = [h for k in self._drop for h in self._stand_in.get(k, [])]
        remove += [h for e in self._split for h in self._imu_handles.get(e, [])]
        new, init = self._new, self._init
        self._new, self._init = [], gtsam.Values()
        handles = self._solver.update(factors, init, remove)
        if handles is None:
            handles, tags = self._fallback(factors, tags, init)
        else:
            for k in self._drop:
                self._stand_in.pop(k, None)
            for e in self._split:
                self._imu_handles.pop(e, None)
            self.n_removed += len(remove) + len(new) - len(tags)
        for tag, h in zip(tags, handles, strict=True):
            if isinstance(tag, tuple):
                self._imu_handles.setdefault(tag, []).append(h)
            elif tag is not None:
                self._stand_in.setdefault(tag, []).append(h)
        self._drop, self._batch_imu, self._batch_nav = set(), [], []
        self._split = set()
        self._solver.iterate(n_iter - 1)
        est = self._solver.estimate
        for k in self._device_T:
            if est.exists(k):
                self._est[k] = est.atPose3(k).matrix()
        for k in self._vel:
            if est.exists(V(k)):
                self._vel[k] = np.asarray(est.atVector(V(k)))
                self._bias[k] = est.atConstantBias(B(k))

    def _fallback(self, factors: list[gtsam.NonlinearFactor], tags: list[int | None],
                  init: gtsam.Values) -> tuple[list[int], list[int | None]]:
        """Apply the safer replacement of a refused batch; undo its IMU bookkeeping."""
        pose_types = (gtsam.BetweenFactorPose3, gtsam.PriorFactorPose3)
        pose_keys = [k for k in self._device_T if init.exists(k)]
        tag_of = {id(f): t for f, t in zip(factors, tags, strict=True)}
        order = list(self._device_T)

        def link(k: int) -> gtsam.NonlinearFactor | None:   # to the keyframe inserted before
            j = order.index(k)
            if j == 0:
                return None
            prev = order[j - 1]
            return gtsam.BetweenFactorPose3(
                prev, k, gtsam.Pose3(np.linalg.inv(self._device_T[prev]) @ self._device_T[k]),
                _cov_noise(self._Ad, *self.odo))

        for fb, vals in pose_fallbacks(factors, init, pose_keys,
                                       lambda f: isinstance(f, pose_types), link):
            handles = self._solver.update(fb, vals)
            if handles is not None:
                break
        else:
            raise RuntimeError("iSAM2 refused even weak priors on the new poses: "
                               + self._solver.last_error)
        self.n_fallbacks += 1
        self.n_dropped_factors += len(factors) - sum(id(f) in tag_of for f in fb)
        self.imu_rejected["solve"] += len(self._batch_imu)
        for i, k in self._batch_imu:
            self.imu_edges.remove((i, k))
            self._intervals.remove((self._t_ns[i], self._t_ns[k]))
        for k in self._batch_nav:
            self._vel.pop(k, None)
            self._bias.pop(k, None)
        for i, k in self._split:             # their removal was refused too: they stay
            if (i, k) in self._imu_handles:
                self.imu_edges.append((i, k))
                self._intervals.append((self._t_ns[i], self._t_ns[k]))
                self.n_split -= 1
        return handles, [tag_of.get(id(f)) for f in fb]

    def pending(self) -> bool:
        """True when factors were added since the last update()."""
        return bool(self._new) or self._init.size() > 0 or bool(self._drop)

    def poses(self) -> dict[int, np.ndarray]:
        """Current estimate T_w_c per keyframe id."""
        return {k: T @ self.T_b_c for k, T in self._est.items()}

    def device_pose(self, kf_id: int) -> np.ndarray:
        """The pose T_w_c the device uploaded for kf_id."""
        return self._device_T[kf_id] @ self.T_b_c

    # ---------------------------------------------------------------- VI extras
    def body_poses(self) -> dict[int, np.ndarray]:
        """Current estimate T_w_b per keyframe id (copies)."""
        return {k: T.copy() for k, T in self._est.items()}

    def velocity(self, kf_id: int) -> np.ndarray | None:
        """Estimated IMU velocity in the world (m/s), None without an IMU factor."""
        v = self._vel.get(kf_id)
        return None if v is None else v.copy()

    def bias(self, kf_id: int) -> np.ndarray | None:
        """Estimated bias [acc (m/s²), gyro (rad/s)], None without an IMU factor."""
        b = self._bias.get(kf_id)
        return None if b is None else np.r_[b.accelerometer(), b.gyroscope()]

    def n_pending_imu(self) -> int:
        """IMU deltas waiting for their start keyframe."""
        return sum(len(v) for v in self._pending.values())

    def isam(self) -> gtsam.ISAM2:
        """The underlying iSAM2 (introspection: factors, marginals)."""
        return self._solver.isam

    def solver_stats(self) -> dict[str, int | str]:
        """Failed iSAM2 steps, rebuilds, refused batches and their fallbacks."""
        return solver_stats(self._solver, self.n_fallbacks, self.n_dropped_factors)

    def _accept(self, i: int, k: int, d: ImuDelta) -> bool:
        ti, tk = self._t_ns.get(i), self._t_ns.get(k)
        reason = None
        if ti is None or tk is None:
            reason = "no_time"
        elif tk <= ti:
            reason = "order"
        elif abs(d.dt_s - (tk - ti) * 1e-9) > self.dt_tol_s:
            reason = "dt"
        elif any(max(a, ti) < min(b, tk) - self.dt_tol_s * 1e9 for a, b in self._intervals):
            reason = "overlap"
        else:
            ev = np.linalg.eigvalsh(0.5 * (d.cov + d.cov.T))
            if ev[0] <= 1e-15 * ev[-1]:
                reason = "cov"
        if reason is not None:
            self.imu_rejected[reason] += 1
            return False
        self._intervals.append((ti, tk))   # type: ignore[arg-type]
        return True

    def _imu_init(self, kf_id: int, T_b: np.ndarray, e: tuple[int, int, ImuDelta],
                  rel_pose: Callable[[int], np.ndarray]) -> np.ndarray:
        """Initial T_w_b of a keyframe linked only by IMU: the IMU prediction when the other
        end has a velocity estimate, else the device's relative pose to it (rel_pose:
        T_b_other_b_this)."""
        i, k, d = e
        other = i if k == kf_id else k
        rel = self._est[other] @ rel_pose(other)
        if k != kf_id or i not in self._vel:
            return rel
        pim = preintegration_of(d, self.g)
        nav = pim.predict(gtsam.NavState(gtsam.Pose3(self._est[i]), self._vel[i]),
                          self._bias[i])
        return nav.pose().matrix()

    def _add_imu(self, i: int, k: int, d: ImuDelta) -> None:
        Xi, Xk = self._est[i], self._est[k]
        new_i, new_k = i not in self._vel, k not in self._vel
        if new_i:
            v_i = (Xk[:3, 3] - Xi[:3, 3] - 0.5 * self.g * d.dt_s**2
                   - Xi[:3, :3] @ d.dp) / d.dt_s
            self._new_nav(i, v_i, gtsam.imuBias.ConstantBias(d.bias_a, d.bias_g))
        if new_k:
            v_k = self._vel[i] + self.g * d.dt_s + Xi[:3, :3] @ d.dv
            self._new_nav(k, v_k, self._bias[i])
        if new_i and new_k:
            self._add(gtsam.PriorFactorConstantBias(
                B(i), gtsam.imuBias.ConstantBias(d.bias_a, d.bias_g),
                gtsam.noiseModel.Diagonal.Sigmas(self.bias_sigmas)))
        P = GTSAM_TO_PHI_V_P
        cov = d.cov[np.ix_(P, P)]
        f = gtsam.ImuFactor(i, V(i), k, V(k), B(i), preintegration_of(d, self.g))
        self._add(f.cloneWithNewNoiseModel(
            gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))), (i, k))
        walk = np.r_[[self.calib.acc_walk] * 3, [self.calib.gyro_walk] * 3] * np.sqrt(d.dt_s)
        self._add(gtsam.BetweenFactorConstantBias(
            B(i), B(k), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(walk)),
            (i, k))
        self._imu_delta[(i, k)] = d
        self.imu_edges.append((i, k))
        self._batch_imu.append((i, k))
        self.n_factors += 1

    def _add(self, f: gtsam.NonlinearFactor,
             tag: int | tuple[int, int] | None = None) -> None:
        """Queue a factor; tag: the keyframe it stands in for, or the IMU pair (i, k)."""
        self._new.append((f, tag))

    def _split_late(self, i: int, j: int, d: ImuDelta) -> list[tuple[int, int, ImuDelta]]:
        """i→j (j newly arrived) inside an IMU factor i→k already in the graph — j was
        uploaded after k: replace i→k by i→j and j→k (wire.imu.split, exact for the device's
        composed deltas) instead of refusing i→j as an overlap. Otherwise [(i, j, d)]."""
        tj = self._t_ns.get(j)
        ti = self._t_ns.get(i)
        if tj is None or ti is None:
            return [(i, j, d)]
        for e in self.imu_edges:
            a, k = e
            if a == i and self._t_ns.get(k, -1) > tj and e in self._imu_delta:
                try:
                    jk = split(self._imu_delta[e], d, j)
                except ValueError:
                    return [(i, j, d)]
                self.imu_edges.remove(e)
                self._intervals.remove((ti, self._t_ns[k]))
                self._split.add(e)
                self.n_split += 1
                return [(i, j, d), (j, k, jk)]
        return [(i, j, d)]

    def _new_nav(self, k: int, v: np.ndarray, b: gtsam.imuBias.ConstantBias) -> None:
        self._init.insert(V(k), np.asarray(v, np.float64))
        self._init.insert(B(k), b)
        self._vel[k], self._bias[k] = np.asarray(v, np.float64), b
        self._batch_nav.append(k)
