"""Frame-to-local-map stereo tracking: motion model, projection search, PnP-RANSAC fallback,
pose-only optimisation, keyframe decision, map initialisation and a clean LOST state.

Input images are rectified (left, right) uint8. Poses: T_c_w / T_w_c, metres. A frame is
"tracked" only if its optimised pose has ≥ `min_inliers` inliers and a plausible jump from
the last tracked pose (speed bounds); otherwise no pose is reported (state LOST) and
relocalisation (PnP-RANSAC against recent map points) is tried on the following frames; after
`reinit_after_lost_frames` a new map segment is started at the last tracked pose (counted).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np

from slam import track_kernels
from slam.camera import StereoCamera, pose_delta, se3_inv, se3_normalize, transform
from slam.features import (
    TH_HIGH,
    Features,
    OrbExtractor,
    best_unique_matches,
    hamming_pairs,
    radius_pairs,
)
from slam.keyframe_decision import KeyframeDecisionInput, need_new_keyframe
from slam.map import KeyFrame, Map
from slam.pose_opt import optimize_pose
from slam.stereo import StereoMatches, match_stereo


class TrackState(StrEnum):
    NOT_INITIALIZED = "not_initialized"
    OK = "ok"
    LOST = "lost"


@dataclass
class TrackerConfig:
    """Tracking thresholds (counts of points, pixels, metres, seconds)."""

    min_inliers: int = 30
    min_inliers_reloc: int = 50
    min_init_points: int = 100
    th_depth_baselines: float = 60.0      # close/far threshold, in baselines (ORB-SLAM ThDepth)
    max_speed_mps: float = 4.0            # pose-jump sanity bound (translation)
    max_angular_speed_rps: float = 4.0    # pose-jump sanity bound (rotation)
    max_accel_mps2: float = 15.0          # deviation from the motion model: translation …
    max_ang_accel_rps2: float = 60.0      # … and rotation, on top of the margins below
    prediction_margin_m: float = 0.12
    prediction_margin_rad: float = 0.1
    ref_min_keyframes: int = 1            # reference-KF points counted if seen by ≥ this many
    n_local_keyframes: int = 20
    reinit_after_lost_frames: int = 20
    camera_rate_hz: float = 20.0
    coarse_radius_px: float = 15.0
    fine_radius_px: float = 4.0
    reloc_keyframes: int = 30
    subpixel_stereo: bool = True
    compiled_search: bool = True          # numba projection search (same rule as numpy path)


@dataclass
class Frame:
    """One processed frame (features of the rectified left image + stereo + map links)."""

    id: int
    t_ns: int
    feats: Features
    right_x: np.ndarray
    depth: np.ndarray
    point_ids: np.ndarray
    T_c_w: np.ndarray | None = None


@dataclass
class TrackResult:
    """Outcome of one frame; T_w_c is None unless tracked."""

    frame_id: int
    t_ns: int
    state: TrackState
    event: str                 # init | tracked | relocalised | lost | rejected_jump | reinit
    T_w_c: np.ndarray | None
    n_features: int = 0
    n_stereo: int = 0
    n_inliers: int = 0
    keyframe: KeyFrame | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    ref_kf_id: int | None = None          # reference keyframe, and the pose relative to it
    T_ref_c: np.ndarray | None = None     # (ref ← camera) in the map state tracked against


class Tracker:
    """Stereo tracker over a shared `Map` (see module doc)."""

    def __init__(self, cam: StereoCamera, extractor: OrbExtractor, map_: Map,
                 cfg: TrackerConfig | None = None, inertial: bool = False) -> None:
        self.cam = cam
        self.ex = extractor
        self.map = map_
        self.cfg = cfg or TrackerConfig()
        self.inertial = inertial
        self.state = TrackState.NOT_INITIALIZED
        self.last: Frame | None = None
        self.velocity: np.ndarray | None = None       # T_c_w(cur) · T_w_c(last)
        self.last_kf: KeyFrame | None = None
        self._last_ref: tuple[int, np.ndarray] | None = None   # (ref kf, T_c_ref) of last
        self._snap: dict[int, np.ndarray] = {}    # keyframe poses the current frame sees
        self.ref_kf_id: int | None = None
        self.next_kf_id = 0
        self.frames_since_kf = 0
        self.lost_frames = 0
        self.counters = {"relocalised": 0, "rejected_jump": 0, "reinit": 0, "pnp_fallback": 0}
        self.th_depth = self.cfg.th_depth_baselines * cam.baseline
        self.max_frames = max(1, round(self.cfg.camera_rate_hz))
        if self.cfg.compiled_search and track_kernels.AVAILABLE:
            track_kernels.warm_up()            # compile / load the cache before frame 1

    # ----------------------------------------------------------------- public
    def track(self, frame_id: int, t_ns: int, left: np.ndarray, right: np.ndarray,
              T_w_c_init: np.ndarray | None = None, R_cur_last: np.ndarray | None = None,
              local_mapping_idle: bool = True, local_mapping_queue: int = 0,
              front: tuple[Features, StereoMatches] | None = None) -> TrackResult:
        """Track one rectified stereo frame. `T_w_c_init`: pose for (re)initialisation;
        `R_cur_last`: optional rotation prior c_cur ← c_last (e.g. from the gyroscope);
        `front`: this frame's (left features, stereo matches) computed earlier by the same
        extractor and matcher (device.frontend_cache); the images are then not used.
        The front end used is left in `self.last_front`."""
        tm: dict[str, float] = {}
        c0 = time.process_time()
        t0 = time.perf_counter()
        if front is None:
            fl, fr = self.ex.extract_pair(left, right)
            t1 = time.perf_counter()
            sm = match_stereo(fl, fr, self.cam, self.ex.scales, left, right,
                              subpixel=self.cfg.subpixel_stereo)
        else:
            fl, sm = front
            t1 = time.perf_counter()
        self.last_front = (fl, sm)
        t2 = time.perf_counter()
        tm["orb_ms"] = (t1 - t0) * 1e3
        tm["stereo_ms"] = (t2 - t1) * 1e3
        frame = Frame(frame_id, t_ns, fl, sm.right_x, sm.depth, np.full(len(fl), -1, np.int64))
        res = TrackResult(frame_id, t_ns, self.state, "lost", None, len(fl), sm.n_valid)
        if self.state == TrackState.NOT_INITIALIZED:
            self._initialise(frame, T_w_c_init, res, "init")
        else:
            self._track_frame(frame, R_cur_last, res, local_mapping_idle, local_mapping_queue,
                              T_w_c_init)
        tm["track_ms"] = (time.perf_counter() - t2) * 1e3
        tm["total_ms"] = (time.perf_counter() - t0) * 1e3
        tm["cpu_ms"] = (time.process_time() - c0) * 1e3     # all threads of the process
        res.timings_ms = tm
        res.state = self.state
        return res

    def transform_world(self, T_new_old: np.ndarray) -> None:
        """The map moved to a new world frame: move the last frame's pose with it."""
        if self.last is not None and self.last.T_c_w is not None:
            self.last.T_c_w = self.last.T_c_w @ se3_inv(T_new_old)

    # ------------------------------------------------------------ internals
    def _initialise(self, frame: Frame, T_w_c: np.ndarray | None, res: TrackResult,
                    event: str) -> None:
        n_stereo = int(np.isfinite(frame.depth).sum())
        if n_stereo < self.cfg.min_init_points:
            res.event = "lost" if event == "reinit" else "not_initialized"
            return
        T_w_c = np.eye(4) if T_w_c is None else np.array(T_w_c, dtype=np.float64)
        frame.T_c_w = se3_inv(T_w_c)
        kf = self._make_keyframe(frame)
        self.state = TrackState.OK
        self.velocity = None
        self.last = frame
        self._snap = {}
        self._remember_last_ref(frame, res)
        self.lost_frames = 0
        res.event = event
        res.T_w_c = T_w_c
        res.n_inliers = n_stereo
        res.keyframe = kf

    def _track_frame(self, frame: Frame, R_cur_last: np.ndarray | None, res: TrackResult,
                     lm_idle: bool, lm_queue: int, T_w_c_fallback: np.ndarray | None) -> None:
        assert self.last is not None and self.last.T_c_w is not None
        with self.map.lock:
            # one consistent map state for this frame (a concurrent local BA writes poses
            # and points under the lock; poses are replaced, never modified in place)
            self._snap = {k: kf.T_w_c for k, kf in self.map.keyframes.items()}
            self._refresh_last()
            local_kfs = self._local_keyframes()
            pids = self.map.local_point_ids(local_kfs)
            P_w = self.map.points(pids)
            desc = self.map.descriptors(pids)
            maxd = self.map.max_distance(pids)
        dt = max((frame.t_ns - self.last.t_ns) * 1e-9, 1e-3)
        vel = np.eye(4) if self.velocity is None or self.state == TrackState.LOST \
            else self.velocity.copy()
        if R_cur_last is not None:
            vel[:3, :3] = R_cur_last
        T_pred = vel @ self.last.T_c_w
        result = None
        event = "tracked"
        if self.state == TrackState.OK or self.lost_frames < 5:
            result = self._search_and_optimise(frame, T_pred, pids, P_w, desc, maxd,
                                               self.cfg.coarse_radius_px)
            if result is None or result[1] < self.cfg.min_inliers:
                result = self._search_and_optimise(frame, T_pred, pids, P_w, desc, maxd,
                                                   2 * self.cfg.coarse_radius_px)
        if result is None or result[1] < self.cfg.min_inliers:
            reloc = self._relocalise(frame)
            if reloc is not None:
                self.counters["pnp_fallback"] += 1
                result = reloc
                event = "relocalised" if self.state == TrackState.LOST else "tracked"
        ok = result is not None and result[1] >= (
            self.cfg.min_inliers_reloc if self.state == TrackState.LOST else self.cfg.min_inliers)
        if ok:
            assert result is not None
            T_c_w = result[0]
            lost_dt = dt * (1 + self.lost_frames)
            dtrans, drot = pose_delta(se3_inv(self.last.T_c_w), se3_inv(T_c_w))
            jump = (dtrans > self.cfg.max_speed_mps * lost_dt + 0.05
                    or drot > self.cfg.max_angular_speed_rps * lost_dt + 0.05)
            if not jump and self.velocity is not None and self.state == TrackState.OK \
                    and event == "tracked":
                # constant-velocity prediction vs result: bounded by an acceleration
                ptrans, prot = pose_delta(se3_inv(T_pred), se3_inv(T_c_w))
                jump = (ptrans > self.cfg.prediction_margin_m
                        + 0.5 * self.cfg.max_accel_mps2 * dt**2
                        or prot > self.cfg.prediction_margin_rad
                        + 0.5 * self.cfg.max_ang_accel_rps2 * dt**2)
            if jump:
                self.counters["rejected_jump"] += 1
                self.last_rejection = (dtrans, drot, result[1], locals().get("ptrans"),
                                       locals().get("prot"))
                ok = False
                event = "rejected_jump"
        if not ok:
            self.lost_frames += 1
            self.state = TrackState.LOST
            res.event = event if event == "rejected_jump" else "lost"
            if self.lost_frames >= self.cfg.reinit_after_lost_frames:
                T_w_c = T_w_c_fallback if T_w_c_fallback is not None \
                    else se3_inv(self.last.T_c_w)
                frame.point_ids[:] = -1
                self._initialise(frame, T_w_c, res, "reinit")
                if res.event == "reinit":
                    self.counters["reinit"] += 1
            return
        assert result is not None
        T_c_w, n_inl, inlier_pids, visible_pids = result
        if event == "relocalised":
            self.counters["relocalised"] += 1
        self.map.count_visible_found(visible_pids, inlier_pids)
        self.velocity = (se3_normalize(T_c_w @ se3_inv(self.last.T_c_w))
                         if self.state == TrackState.OK else None)
        frame.T_c_w = T_c_w
        self.state = TrackState.OK
        self.lost_frames = 0
        self.last = frame
        self.frames_since_kf += 1
        self._update_reference(frame)
        res.event = event
        res.T_w_c = se3_inv(T_c_w)
        res.n_inliers = n_inl
        if self._need_keyframe(frame, n_inl, lm_idle, lm_queue):
            res.keyframe = self._make_keyframe(frame)
        self._remember_last_ref(frame, res)

    def _remember_last_ref(self, frame: Frame, res: TrackResult | None = None) -> None:
        """Keep the frame's pose relative to its reference keyframe, whose pose is taken
        from the map state the frame was tracked against (a keyframe made from this frame is
        not in that snapshot: its pose is the frame's)."""
        if self.ref_kf_id is None or frame.T_c_w is None:
            return
        kf = self.map.keyframes.get(self.ref_kf_id)
        T_w_ref = self._snap.get(self.ref_kf_id, kf.T_w_c if kf is not None else None)
        if T_w_ref is None:
            return
        T_c_ref = frame.T_c_w @ T_w_ref
        self._last_ref = (self.ref_kf_id, T_c_ref)
        if res is not None:
            res.ref_kf_id, res.T_ref_c = self.ref_kf_id, se3_inv(T_c_ref)

    def _refresh_last(self) -> None:
        """The last frame's pose from its reference keyframe's current pose (ORB-SLAM's
        UpdateLastFrame): local BA may have moved the map since that frame was tracked, and
        the motion-model prediction and the jump checks must use the map as it is now."""
        if self._last_ref is None or self.last is None:
            return
        T_w_ref = self._snap.get(self._last_ref[0])
        if T_w_ref is not None:
            self.last.T_c_w = self._last_ref[1] @ se3_inv(T_w_ref)

    def _local_keyframes(self) -> list[int]:
        """Keyframes observing the last frame's points (most shared first) + the newest ones."""
        assert self.last is not None
        counts: dict[int, int] = {}
        pids = self.last.point_ids[self.last.point_ids >= 0]
        with self.map.lock:
            for pid in pids.tolist():
                for k in self.map.observations(pid):
                    counts[k] = counts.get(k, 0) + 1
        ranked = sorted(counts, key=lambda k: -counts[k])[: self.cfg.n_local_keyframes]
        recent = list(self.map.keyframes)[-3:]
        return list(dict.fromkeys(ranked + recent))

    def _search_and_optimise(self, frame: Frame, T_c_w: np.ndarray, pids: np.ndarray,
                             P_w: np.ndarray, desc: np.ndarray, maxd: np.ndarray,
                             coarse_radius: float):
        """Coarse projection search + pose opt, then fine search + pose opt.
        Returns (T_c_w, n_inliers, inlier point ids, visible point ids) or None."""
        # coarse pass on the points the last frame tracked (ORB-SLAM's motion-model search),
        # all local points if there are too few of them
        sub = np.arange(len(pids))
        if self.last is not None and self.state == TrackState.OK:
            last_ids = self.last.point_ids[self.last.point_ids >= 0]
            s_mask = np.isin(pids, last_ids)
            if s_mask.sum() >= 50:
                sub = np.flatnonzero(s_mask)
        pi, ki, _ = self.search_by_projection(frame, T_c_w, P_w[sub], desc[sub], maxd[sub],
                                              coarse_radius)
        pi = sub[pi]
        if len(pi) < 10:
            return None
        r = self._optimise(frame, T_c_w, P_w[pi], ki, rounds=2)
        if r.n_inliers < 10:
            return None
        pi, ki, vis = self.search_by_projection(frame, r.T_c_w, P_w, desc, maxd,
                                                self.cfg.fine_radius_px)
        if len(pi) < 10:
            return None
        r = self._optimise(frame, r.T_c_w, P_w[pi], ki)
        frame.point_ids[:] = -1
        frame.point_ids[ki[r.inliers]] = pids[pi[r.inliers]]
        return r.T_c_w, r.n_inliers, pids[pi[r.inliers]], pids[vis]

    def _optimise(self, frame: Frame, T_c_w: np.ndarray, P_w: np.ndarray, ki: np.ndarray,
                  rounds: int = 4):
        f = frame.feats
        inv_s2 = self.ex.inv_sigma2[f.levels[ki].astype(np.int64)]
        return optimize_pose(T_c_w, P_w, f.keypoints[ki].astype(np.float64),
                             frame.right_x[ki].astype(np.float64), inv_s2, self.cam,
                             rounds=rounds, iterations=6)

    def search_by_projection(self, frame: Frame, T_c_w: np.ndarray, P_w: np.ndarray,
                             desc: np.ndarray, maxd: np.ndarray, radius_px: float,
                             max_hamming: int = TH_HIGH, ratio: float = 0.9):
        """Project map points with T_c_w, match to frame keypoints in a level-scaled radius
        (grid-bucketed). Returns (point idx, keypoint idx, visible point idx)."""
        f = frame.feats
        empty = np.zeros(0, np.int64)
        if len(P_w) == 0 or len(f) == 0:
            return empty, empty, empty
        P_c = transform(T_c_w, P_w)
        front = P_c[:, 2] > 0.1
        uvr = np.full((len(P_w), 3), -1e9)
        uvr[front] = self.cam.project(P_c[front])
        dist = np.linalg.norm(P_c, axis=1)
        sf = self.ex.scale_factor
        min_d = maxd / self.ex.scales[-1]
        vis = front & self.cam.in_image(uvr[:, :2], 0) & (dist >= 0.8 * min_d) \
            & (dist <= 1.2 * maxd)
        vi = np.flatnonzero(vis)
        if len(vi) == 0:
            return empty, empty, empty
        pred = np.ceil(np.log(np.maximum(maxd[vi], 1e-6) / dist[vi]) / np.log(sf))
        pred = np.clip(pred, 0, self.ex.n_levels - 1).astype(np.int64)
        rad = radius_px * self.ex.scales[pred]
        if self.cfg.compiled_search and track_kernels.AVAILABLE:
            bq, bk = track_kernels.project_search(
                f.keypoints, f.levels, f.descriptors, frame.right_x, uvr[vi, :2], uvr[vi, 2],
                pred, rad, desc[vi], max_hamming, ratio)
            return vi[bq], bk, vi
        kp_xy = f.keypoints.astype(np.float64)
        kp_lv = f.levels.astype(np.int64)
        qis, kjs = [], []
        for lvl in np.unique(pred).tolist():      # one grid per predicted level: small cells
            q = np.flatnonzero(pred == lvl)
            k = np.flatnonzero((kp_lv >= lvl - 1) & (kp_lv <= lvl + 1))
            a, b = radius_pairs(kp_xy[k], uvr[vi[q], :2], rad[q], float(rad[q].max()))
            qis.append(q[a])
            kjs.append(k[b])
        qi, kj = np.concatenate(qis), np.concatenate(kjs)
        rx = frame.right_x[kj]
        has_r = np.isfinite(rx)
        ok = ~has_r | (np.abs(uvr[vi[qi], 2] - np.where(has_r, rx, 0)) <= rad[qi])
        qi, kj = qi[ok], kj[ok]
        d = hamming_pairs(desc[vi[qi]], f.descriptors[kj])
        bq, bk = best_unique_matches(qi, kj, d, max_hamming, ratio, len(f))
        return vi[bq], bk, vi

    def _relocalise(self, frame: Frame):
        """PnP-RANSAC on descriptor matches against points of the recent keyframes."""
        kfs = list(self.map.keyframes)[-self.cfg.reloc_keyframes:]
        pids = self.map.local_point_ids(kfs)
        f = frame.feats
        if len(pids) < 20 or len(f) < 20:
            return None
        desc = self.map.descriptors(pids)
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        knn = bf.knnMatch(f.descriptors, desc, k=2)
        qi, pj = [], []
        for m in knn:
            if len(m) == 2 and m[0].distance < 0.75 * m[1].distance and m[0].distance < 64:
                qi.append(m[0].queryIdx)
                pj.append(m[0].trainIdx)
        if len(qi) < 20:
            return None
        ki = np.array(qi, np.int64)
        pj_a = np.array(pj, np.int64)
        P_w = self.map.points(pids[pj_a])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            P_w, f.keypoints[ki].astype(np.float64), self.cam.K, None,
            iterationsCount=200, reprojectionError=3.0, confidence=0.99,
            flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 15:
            return None
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        inl = inl.ravel()
        r = self._optimise(frame, T, P_w[inl], ki[inl])
        if r.n_inliers < 15:
            return None
        all_P = self.map.points(pids)
        return self._search_and_optimise(frame, r.T_c_w, pids, all_P, desc,
                                         self.map.max_distance(pids), self.cfg.fine_radius_px)

    def _update_reference(self, frame: Frame) -> None:
        pids = frame.point_ids[frame.point_ids >= 0]
        counts: dict[int, int] = {}
        with self.map.lock:
            for pid in pids.tolist():
                for k in self.map.observations(pid):
                    counts[k] = counts.get(k, 0) + 1
        if counts:
            self.ref_kf_id = max(counts, key=lambda k: counts[k])

    def _need_keyframe(self, frame: Frame, n_inl: int, idle: bool, queue: int) -> bool:
        n_kfs = len(self.map.keyframes)
        ref = self.map.keyframes.get(self.ref_kf_id) if self.ref_kf_id is not None else None
        n_ref = 0
        if ref is not None:
            rp = ref.point_ids[ref.point_ids >= 0]
            # ORB-SLAM counts points seen by ≥ nMinObs observations. Measured with point
            # fusion on (V102 render, stereo, adaptslam): ≥ 1 keyframe → 159 keyframes, ATE
            # 0.062 m; ≥ 2 → 72, 1.12 m; ≥ 3 → 60, 0.25 m (no monocular triangulation here,
            # so fewer points reach 2-3 observations): every point of the reference counts
            min_obs = 1 if n_kfs <= 2 else self.cfg.ref_min_keyframes
            n_ref = int((self.map.n_observations(rp) >= min_obs).sum())
        close = np.isfinite(frame.depth) & (frame.depth < self.th_depth)
        tracked = frame.point_ids >= 0
        assert self.last_kf is not None
        x = KeyframeDecisionInput(
            frames_since_kf=self.frames_since_kf,
            seconds_since_kf=(frame.t_ns - self.last_kf.t_ns) * 1e-9,
            n_inliers=n_inl, n_ref_matches=n_ref,
            n_tracked_close=int((close & tracked).sum()),
            n_non_tracked_close=int((close & ~tracked).sum()),
            n_keyframes=n_kfs, local_mapping_idle=idle, local_mapping_queue=queue,
            inertial=self.inertial)
        return need_new_keyframe(x, self.max_frames)

    def _make_keyframe(self, frame: Frame) -> KeyFrame:
        """Insert the frame as a keyframe and create map points from its stereo depth
        (all close ones, at least the 100 nearest), as ORB-SLAM3's CreateNewKeyFrame."""
        assert frame.T_c_w is not None
        f = frame.feats
        kf = KeyFrame(id=self.next_kf_id, t_ns=frame.t_ns, T_w_c=se3_inv(frame.T_c_w),
                      keypoints=f.keypoints.copy(), descriptors=f.descriptors.copy(),
                      depth=frame.depth.copy(), point_ids=frame.point_ids.copy(),
                      levels=f.levels.copy(), right_x=frame.right_x.copy())
        self.next_kf_id += 1
        with self.map.lock:
            self.map.add_keyframe(kf)
            cand = np.flatnonzero(np.isfinite(kf.depth) & (kf.point_ids < 0))
            cand = cand[np.argsort(kf.depth[cand], kind="stable")]
            close = kf.depth[cand] < self.th_depth
            n_take = max(int(close.sum()), min(100, len(cand)))
            take = cand[:n_take]
            if len(take):
                P_c = self.cam.backproject(kf.keypoints[take].astype(np.float64),
                                           kf.depth[take])
                self.map.create_points(kf, take, transform(kf.T_w_c, P_c))
        frame.point_ids = kf.point_ids.copy()
        self.last_kf = kf
        self.ref_kf_id = kf.id
        self.frames_since_kf = 0
        return kf
