"""The edge's global pose graph: GTSAM Pose3 keyframe poses, optimised incrementally (iSAM2).

Variables: one Pose3 per keyframe (T_w_c, world ← rectified left camera). Factors:
- prior on the first keyframe (fixes the gauge) at its device estimate;
- odometry/covisibility BetweenFactorPose3 from the device's own estimates,
  T_a_b = T_w_a⁻¹ T_w_b, to each covisible keyframe already in the graph (weight w = shared map
  points: σ scaled by sqrt(w_ref / min(w, w_ref)), i.e. weakly covisible pairs count less)
  and to the nearest earlier keyframe. T_a_b comes from the device's poses of a and b read at
  one instant (`rel`, from the upload's reference poses): the device's world frame moves
  between uploads (it merges the edge's map like a loop correction), so T_w_a stored from a's
  own earlier upload combined with T_w_b from b's would be off by that move — a distortion the
  device would merge back (positive feedback). With `rel` given, links go only to keyframes
  it covers; one from stored poses is used only when none does (`n_stale_links`). Without
  `rel` (v1/v2 uploads) every link uses the stored poses, as before;
- loop BetweenFactorPose3 from PnP verification (σ 0.005 rad / 1 cm: a verified PnP with tens
  of inliers is more precise than a chain of odometry links), Huber kernel k = 3;
- a weak prior (σ 10 m / 1 rad) on a keyframe that has no factor to the graph yet.
`update(n_iter)` runs iSAM2 (slam.robust_isam.RecoveringISAM2: a batch GTSAM refuses is
replaced by its between-factors without the loops, then by weak priors alone, each fallback
counted in `n_fallbacks`; the graph stays usable); `poses()` returns the current estimate.
"""

from __future__ import annotations

import gtsam
import numpy as np

from slam.robust_isam import RecoveringISAM2, pose_fallbacks


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, np.float64))


def _sigmas(rot_rad: float, trans_m: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rot_rad] * 3 + [trans_m] * 3))


def link_choice(kf_id: int, present: list[int], covis: dict[int, int],
                rel: dict[int, np.ndarray] | None, max_links: int, covis_ref: int,
                fallback: bool = True) -> tuple[dict[int, float], int | None, bool]:
    """Between-factor partners of a new keyframe: ({other id: weight}, the partner the
    fallback rule added (None: none, or it was covisible anyway), whether that link has to use
    stored poses). The `max_links` strongest covisible keyframes in
    `present` (graph order), then — if `fallback` — the nearest earlier one (weight covis_ref;
    none earlier: the first, covis_ref / 4). With `rel`, only keyframes in it qualify; when
    that leaves no link at all, the fallback partner is chosen among all present keyframes
    (the graph stays connected) and flagged stale."""
    ok = [k for k in present if rel is None or k in rel]
    okset = set(ok)
    links: dict[int, float] = {}
    for other, w in sorted(covis.items(), key=lambda x: -x[1]):
        if other in okset and w > 0 and len(links) < max_links:
            links[int(other)] = float(w)
    if not fallback:
        return links, None, False

    def nearest(pool: list[int]) -> tuple[int, float] | None:
        earlier = [k for k in pool if k < kf_id]
        if earlier:
            return max(earlier), float(covis_ref)
        return (min(pool), float(covis_ref) / 4) if pool else None

    near, stale = nearest(ok), False
    if near is None and not links:
        near = nearest(present)
        stale = near is not None
    if near is None or near[0] in links:
        return links, None, False
    links[near[0]] = near[1]
    return links, near[0], stale


def isam2_params() -> gtsam.ISAM2Params:
    """The edge graphs' iSAM2 settings (relinearise above 0.01, check every update, QR)."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)
    params.relinearizeSkip = 1
    # QR, not GTSAM's default Cholesky: Cholesky squares the condition number, and a VI graph
    # mixes ~1e10 IMU information with weak links (an IMU delta with a 1e8× covariance across a
    # covisibility gap made every later update "indeterminate"; QR solves it). Cost ≈ 1.4× per
    # update on a 400-keyframe pose graph (< 1 ms per update).
    params.setFactorization("QR")
    return params


class GlobalPoseGraph:
    """Incremental pose graph over keyframe ids (see module doc)."""

    def __init__(self, odo_rot_sigma: float = 0.01, odo_trans_sigma: float = 0.03,
                 loop_rot_sigma: float = 0.005, loop_trans_sigma: float = 0.01,
                 covis_ref: int = 50, max_links: int = 6):
        self.odo = (odo_rot_sigma, odo_trans_sigma)
        self.loop = (loop_rot_sigma, loop_trans_sigma)
        self.covis_ref, self.max_links = covis_ref, max_links
        self._solver = RecoveringISAM2(isam2_params)
        self._new: list[gtsam.NonlinearFactor] = []
        self._loops: set[int] = set()      # id() of the pending loop factors
        self._init = gtsam.Values()
        self._device_T: dict[int, np.ndarray] = {}
        self._est: dict[int, np.ndarray] = {}
        self.n_loops = 0
        self.n_factors = 0
        self.n_stale_links = 0     # links from stored poses although `rel` was given
        self.n_fallbacks = 0       # batches GTSAM refused, replaced by a safer one
        self.n_dropped_factors = 0

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._device_T

    def __len__(self) -> int:
        return len(self._device_T)

    def ids(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return list(self._device_T)

    def add_keyframe(self, kf_id: int, T_w_c_device: np.ndarray,
                     covis: dict[int, int] | None = None,
                     rel: dict[int, np.ndarray] | None = None) -> None:
        """Add a keyframe with its device pose estimate, covisibility {other id: points} and
        the device's relative poses rel = {other id: T_other_this} (camera frames, read at one
        instant; None: from the stored device poses)."""
        if kf_id in self._device_T:
            return
        T = np.asarray(T_w_c_device, np.float64)
        links, _, stale = link_choice(kf_id, list(self._device_T), covis or {}, rel,
                                      self.max_links, self.covis_ref)
        self.n_stale_links += stale

        def rel_pose(other: int) -> np.ndarray:
            if rel is not None and other in rel:
                return np.asarray(rel[other], np.float64)
            return np.linalg.inv(self._device_T[other]) @ T

        if not self._device_T:
            self._new.append(gtsam.PriorFactorPose3(kf_id, _pose3(T), _sigmas(1e-4, 1e-4)))
            init = T
        elif links:
            ref = max(links, key=lambda k: links[k])
            init = self._est.get(ref, self._device_T[ref]) @ rel_pose(ref)
        else:
            init = T
        for other, w in links.items():
            scale = float(np.sqrt(self.covis_ref / min(max(w, 1.0), self.covis_ref)))
            self._new.append(gtsam.BetweenFactorPose3(
                other, kf_id, _pose3(rel_pose(other)),
                _sigmas(self.odo[0] * scale, self.odo[1] * scale)))
            self.n_factors += 1
        if not links and self._device_T:
            self._new.append(gtsam.PriorFactorPose3(kf_id, _pose3(T), _sigmas(1.0, 10.0)))
        self._init.insert(kf_id, _pose3(init))
        self._device_T[kf_id] = T
        self._est[kf_id] = init

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray) -> None:
        """Loop constraint between keyframes a and b (T_a_b = pose of b in a's frame)."""
        if a not in self._device_T or b not in self._device_T:
            raise KeyError(f"loop {a}-{b}: keyframe not in the graph")
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(3.0), _sigmas(*self.loop))
        f = gtsam.BetweenFactorPose3(a, b, _pose3(T_a_b), noise)
        self._new.append(f)
        self._loops.add(id(f))
        self.n_loops += 1
        self.n_factors += 1

    def update(self, n_iter: int = 1) -> None:
        """Feed new factors/values to iSAM2 and iterate `n_iter` times."""
        new, init, loops = self._new, self._init, self._loops
        self._new, self._init, self._loops = [], gtsam.Values(), set()
        if self._solver.update(new, init) is None:
            order = list(self._device_T)

            def link(k: int) -> gtsam.NonlinearFactor | None:   # to the one inserted before
                j = order.index(k)
                if j == 0:
                    return None
                prev = order[j - 1]
                return gtsam.BetweenFactorPose3(
                    prev, k, _pose3(np.linalg.inv(self._device_T[prev]) @ self._device_T[k]),
                    _sigmas(*self.odo))

            sent = {id(f) for f in new}
            for fb, vals in pose_fallbacks(new, init, [k for k in order if init.exists(k)],
                                           lambda f: id(f) not in loops and isinstance(
                                               f, (gtsam.BetweenFactorPose3,
                                                   gtsam.PriorFactorPose3)), link):
                if self._solver.update(fb, vals) is not None:
                    self.n_fallbacks += 1
                    self.n_dropped_factors += len(new) - sum(id(f) in sent for f in fb)
                    break
            else:
                raise RuntimeError("iSAM2 refused even weak priors on the new poses: "
                                   + self._solver.last_error)
        self._solver.iterate(n_iter - 1)
        est = self._solver.estimate
        for k in self._device_T:
            if est.exists(k):
                self._est[k] = est.atPose3(k).matrix()

    def pending(self) -> bool:
        """True when factors were added since the last update()."""
        return bool(self._new) or self._init.size() > 0

    def poses(self) -> dict[int, np.ndarray]:
        """Current estimate T_w_c per keyframe id (copies)."""
        return {k: v.copy() for k, v in self._est.items()}

    def device_pose(self, kf_id: int) -> np.ndarray:
        """The pose the device uploaded for kf_id."""
        return self._device_T[kf_id].copy()

    def isam(self) -> gtsam.ISAM2:
        """The underlying iSAM2 (introspection; a recovery replaces it)."""
        return self._solver.isam

    def solver_stats(self) -> dict[str, int | str]:
        """Failed iSAM2 steps, rebuilds, refused batches and their fallbacks (module doc)."""
        return solver_stats(self._solver, self.n_fallbacks, self.n_dropped_factors)


def solver_stats(s: RecoveringISAM2, n_fallbacks: int, n_dropped: int) -> dict[str, int | str]:
    """The recovery counters of one graph's solver, as reported by the edge."""
    return {"solver_failures": s.n_failures, "solver_rebuilds": s.n_rebuilds,
            "batches_refused": s.n_refused, "fallbacks": n_fallbacks,
            "factors_dropped": n_dropped, "last_solver_error": s.last_error}
