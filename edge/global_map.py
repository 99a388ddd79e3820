"""One device's global map on the edge: keyframes K_g,edge, loops, pose graph, map versions.

Graph: GlobalPoseGraph (camera poses, visual factors) for a stereo device; VIPoseGraph (body
poses + IMU factors, edge.vi_graph) when the device's first keyframe carries an ImuCalib
(stereo-inertial). IMU deltas the map cannot use (no calibration, or a calibration differing
from the first one) are counted in `imu_ignored`. Device-derived between-factors use the
relative poses of one upload (its reference poses, schema v3; see slam.global_pose_graph), not
poses stored from different uploads, which may be in different device world frames.

A map version is a numbered set of keyframe pose changes: `new_version()` compares the current
optimised poses with what the last version published and records every keyframe that is new or
moved (> `move_m` metres or > `move_rad` radians) under the next version number. The device
acks the version it merged; `changes_since(v)` is what it still lacks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge.vi_graph import VIPoseGraph
from slam.global_pose_graph import GlobalPoseGraph
from slam.loop_closure import (
    LoopCandidate,
    LoopDetector,
    depth_agreement,
    guided_fit,
    hull_fraction,
    projected_support,
    verify_pnp,
)
from wire.schemas import KeyframeUpload


@dataclass
class MapParams:
    """Loop detection and versioning parameters (distances m, angles rad)."""

    loop_min_gap: int = 15        # ignore the last N inserted keyframes as loop candidates
    loop_min_inliers: int = 30
    # PnP inliers must cover this share of the image (convex hull, smaller of both views;
    # slam.loop_closure): a loop on one repeated patch fits the patch, not the place. 0.07:
    # `adaptslam loop-replay` on 10 kept stores (V102, room1) found 14 wrong of 217 verified
    # loops, 12 of them at spread ≤ 0.061, and no right one below 0.095
    loop_min_spread: float = 0.07
    # guided matching of the candidate's window (candidate + its `loop_window` best covisible
    # keyframes on the edge; slam.loop_closure): the loop pose is refined on those matches,
    # and the loop refused when they cover less than `loop_min_support_spread` of the image.
    # 0.12: `adaptslam loop-replay` on 12 kept stores (8 V102/V103, 4 room1/room6) refused 4
    # of the 12 wrong hypotheses left after refinement and none of 911 right ones (lowest
    # right 0.152); their count does not separate (wrong 166-458, right from 113)
    loop_guided: bool = True
    loop_window: int = 5
    loop_min_support_spread: float = 0.12
    # geometric validation (ORB-SLAM3): the loop, composed with the device's relative poses,
    # must also be supported in `loop_min_validated` of the query's `loop_validate` best
    # covisible keyframes on the edge (≥ `loop_validate_matches` window points explained in
    # each; a query with fewer neighbours on the edge needs all of them). 0: off. Measured
    # on 12 stores (2 of 3, ≥ 20): refused 5 of 8 wrong and 57 of 911 right hypotheses and
    # doubled a drifting run's edge-map error, so it stays off
    # depth agreement of the support with the query's own stereo depth (disparity within
    # `loop_depth_tol_px`; slam.loop_closure.depth_agreement): a loop is refused when less
    # than `loop_min_depth_agree` of its supporting matches agree, or when their median
    # disparity (loop − query stereo) is off by more than `loop_max_depth_bias_px`. 0: off.
    # Measured on 8 kept V102 stores (496 hypotheses): the share does not separate (wrong
    # 0.84-1.00, right from 0.983); the bias does in part (wrong -1.41..+0.17 px, 17 of 25 below
    # -0.15; right -0.14..+0.22) but with too little margin to turn on, and not elsewhere:
    # on 8 V103/room1/room6 stores 3 of 13 wrong hypotheses have |bias| > 0.15 (10 within
    # 0.12 of 0) and 1 of 442 right ones; 0.15 refused none of the 3 wrong loops accepted
    loop_depth_tol_px: float = 2.0
    loop_min_depth_agree: float = 0.0
    loop_max_depth_bias_px: float = 0.0
    loop_validate: int = 3
    loop_validate_matches: int = 30
    loop_min_validated: int = 0
    loop_top: int = 5
    # a verified loop is only accepted when another loop hypothesis from one of the last
    # `consistency_window` queries agrees with it (the relative pose the two imply between
    # their queries matches the map's, within m / rad): single PnP solutions on repeated
    # texture are the typical false loop
    consistency_window: int = 6
    consistency_m: float = 0.3
    consistency_rad: float = 0.1
    move_m: float = 1e-3
    move_rad: float = 1e-3
    detect_loops: bool = True


def _moved(a: np.ndarray, b: np.ndarray, m: float, rad: float) -> bool:
    if np.linalg.norm(a[:3, 3] - b[:3, 3]) > m:
        return True
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0))) > rad


class DeviceMap:
    """Global map of one device (see module doc). Not thread-safe: one owner thread."""

    def __init__(self, device_id: str, params: MapParams | None = None):
        self.device_id = device_id
        self.p = params or MapParams()
        self.kfs: dict[int, KeyframeUpload] = {}
        self.graph: GlobalPoseGraph | VIPoseGraph = GlobalPoseGraph()
        self.imu_ignored = 0
        self.detector = LoopDetector()
        self.loops: list[tuple[int, int]] = []
        self.loop_poses: list[np.ndarray] = []   # T_a_b of each loop (camera frames, m)
        self._hyp: list[tuple[LoopCandidate, bool]] = []   # recent hypotheses, (loop, used)
        self.last_verified: list[LoopCandidate] = []   # PnP-verified for the last insert
        # loop funnel: queries made, candidates retrieved (votes), verified by PnP, accepted
        # by the consistency check (a hypothesis can be accepted by a later query)
        self.loop_stats = {"queries": 0, "retrieved": 0, "verified": 0, "accepted": 0,
                           "rejected_spread": 0, "rejected_support": 0,
                           "rejected_validation": 0, "rejected_depth": 0}
        self._wanted: dict[int, dict[int, int]] = {}   # absent kf -> {kf on edge: points}
        self._covis: dict[int, dict[int, int]] = {}    # kf -> {kf on edge: shared points}
        self.version = 0
        self.changed_in: dict[int, int] = {}
        self.published: dict[int, np.ndarray] = {}
        self.acked_version = 0
        self.last_seen = 0.0
        self.last_sent_version = 0
        self.last_sent_at = -1e18
        self.down_rtt_s: float | None = None       # downlink send → map ack, EWMA (service s)
        self.down_resends = 0                      # of the last version sent (backoff, Karn)
        self.last_seq_time: float | None = None    # device sequence time of its last heartbeat
        self.last_seq_at = 0.0                     # service clock when it arrived

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self.kfs

    def seq_time(self, now: float) -> float:
        """The device's sequence time now, from its last heartbeat (service clock if none)."""
        if self.last_seq_time is None:
            return now
        return self.last_seq_time + (now - self.last_seq_at)

    def insert(self, kf: KeyframeUpload, detect: bool = True) -> list[LoopCandidate]:
        """Add a (new) keyframe; returns verified loops found for it (already added)."""
        covis = {int(a): int(w) for a, w in kf.covis.tolist()}
        rel = self._relative_poses(kf)
        # keyframes may arrive out of temporal order: links that earlier arrivals declared to
        # this (then absent) keyframe are added now
        for other, w in self._wanted.pop(kf.kf_id, {}).items():
            covis[other] = max(covis.get(other, 0), w)
            if rel is not None and other not in rel:   # the earlier arrival's view of kf
                T_w_k = self.kfs[other].ref_poses().get(kf.kf_id)
                if T_w_k is not None:
                    rel[other] = np.linalg.inv(self.kfs[other].T_w_c) @ T_w_k
        for other, w in covis.items():
            if other not in self.kfs and other != kf.kf_id:
                self._wanted.setdefault(other, {})[kf.kf_id] = w
        self.kfs[kf.kf_id] = kf
        mine = self._covis.setdefault(kf.kf_id, {})
        for other, w in covis.items():
            if other in self.kfs and other != kf.kf_id:
                mine[other] = max(mine.get(other, 0), w)
                theirs = self._covis.setdefault(other, {})
                theirs[kf.kf_id] = max(theirs.get(kf.kf_id, 0), w)
        if len(self.graph) == 0 and kf.imu_cal is not None:
            self.graph = VIPoseGraph(kf.imu_cal)
        g = self.graph
        if isinstance(g, VIPoseGraph) and (kf.imu_cal is None or g.calib.matches(kf.imu_cal)):
            g.add_keyframe(kf.kf_id, kf.T_w_c, covis, imu=kf.imu, t_ns=kf.t_ns, rel=rel)
        else:
            self.imu_ignored += kf.imu is not None
            g.add_keyframe(kf.kf_id, kf.T_w_c, covis, rel=rel)
        found: list[LoopCandidate] = []
        self.last_verified = []
        if detect and self.p.detect_loops:
            recent = set(self.graph.ids()[-self.p.loop_min_gap - 1:])
            exclude = recent | set(covis) | {kf.kf_id}
            est = self.graph.poses()
            st = self.loop_stats
            st["queries"] += 1
            for cand, votes in self.detector.query(kf.descriptors, exclude, self.p.loop_top):
                st["retrieved"] += 1
                lc = self._verify(cand, kf, votes, est)
                if lc is not None:
                    st["verified"] += 1
                    self.last_verified.append(lc)
                    found += self._accept_consistent(lc, est)
            st["accepted"] += len(found)
            for lc in found:
                self.add_loop(lc.cand_id, lc.query_id, lc.T_cand_query)
        self.detector.add(kf.kf_id, kf.descriptors)
        return found

    @staticmethod
    def _relative_poses(kf: KeyframeUpload) -> dict[int, np.ndarray] | None:
        """{r: T_r_kf} from the upload's reference poses (one instant of the device's map,
        frame-independent); None for an upload without them (v1/v2: stored poses are used)."""
        if kf.ref_ids is None:
            return None
        return {r: np.linalg.inv(T_w_r) @ kf.T_w_c for r, T_w_r in kf.ref_poses().items()}

    def _accept_consistent(self, lc: LoopCandidate, est: dict[int, np.ndarray]
                           ) -> list[LoopCandidate]:
        """Keep the hypothesis; return it (and unused consistent earlier ones) when another
        recent hypothesis agrees with it (see MapParams)."""

        def implied(h: LoopCandidate) -> np.ndarray:
            # the query's pose implied by the loop and the candidate's current estimate
            return est[h.cand_id] @ h.T_cand_query

        def consistent(a: LoopCandidate, b: LoopCandidate) -> bool:
            # two loops agree when the relative pose they imply between their queries matches
            # the map's own (locally accurate) relative pose: invariant to the world origin
            rel_loops = np.linalg.inv(implied(a)) @ implied(b)
            rel_map = np.linalg.inv(est[a.query_id]) @ est[b.query_id]
            return not _moved(rel_loops, rel_map, self.p.consistency_m, self.p.consistency_rad)

        recent_q = set(self.graph.ids()[-self.p.consistency_window:])
        self._hyp = [h for h in self._hyp if h[0].query_id in recent_q]
        out: list[LoopCandidate] = []
        ok = False
        for i, (h, used) in enumerate(self._hyp):
            if (h.query_id, h.cand_id) == (lc.query_id, lc.cand_id):
                continue
            if consistent(h, lc):
                ok = True
                if not used:
                    out.append(h)
                    self._hyp[i] = (h, True)
        self._hyp.append((lc, ok))
        if ok:
            out.append(lc)
        return out

    def _verify(self, cand_id: int, q: KeyframeUpload, votes: int,
                est: dict[int, np.ndarray]) -> LoopCandidate | None:
        c = self.kfs[cand_id]
        idx, X = c.points_cam()
        K = np.array([[q.fx, 0, q.cx], [0, q.fy, q.cy], [0, 0, 1.0]])
        res = verify_pnp(q.keypoints, q.descriptors, c.descriptors, idx, X, K,
                         min_inliers=self.p.loop_min_inliers, cand_kp=c.keypoints,
                         image_wh=(q.width, q.height))
        if res is None:
            return None
        if res[2] < self.p.loop_min_spread:
            self.loop_stats["rejected_spread"] += 1
            return None
        T, support, s_spread, nbr = res[0], -1, -1.0, ()
        agree, bias = float("nan"), float("nan")
        if self.p.loop_guided:
            X, D = self._window_points(cand_id, est)
            T_q_c, pi, qi = guided_fit(res[0], q.keypoints, q.descriptors, X, D, K,
                                       (q.width, q.height))
            T, support = np.linalg.inv(T_q_c), int(qi.size)
            s_spread = hull_fraction(q.keypoints[qi].astype(np.float64), q.width, q.height)
            agree, bias, _ = depth_agreement(T_q_c, X[pi], q.depth[qi].astype(np.float64),
                                             q.fx, q.baseline_m, self.p.loop_depth_tol_px)
            if s_spread < self.p.loop_min_support_spread:
                self.loop_stats["rejected_support"] += 1
                return None
            if (self.p.loop_min_depth_agree > 0 and not agree >= self.p.loop_min_depth_agree) \
                    or (self.p.loop_max_depth_bias_px > 0
                        and not abs(bias) <= self.p.loop_max_depth_bias_px):
                self.loop_stats["rejected_depth"] += 1
                return None
            if self.p.loop_min_validated > 0:
                nbr = tuple(self._neighbour_support(q.kf_id, T, X, D, est))
                need = min(self.p.loop_min_validated, len(nbr))
                if sum(n >= self.p.loop_validate_matches for n in nbr) < need:
                    self.loop_stats["rejected_validation"] += 1
                    return None
        return LoopCandidate(cand_id, q.kf_id, T, inliers=res[1], votes=votes, spread=res[2],
                             support=support, support_spread=s_spread, neighbour_support=nbr,
                             depth_agree=agree, depth_bias_px=bias)

    def _best_covisible(self, kf_id: int, est: dict[int, np.ndarray], n: int) -> list[int]:
        """Up to n keyframes on the edge sharing the most points with kf_id (estimated ones)."""
        ranked = sorted(((w, a) for a, w in self._covis.get(kf_id, {}).items() if a in est),
                        reverse=True)
        return [a for _, a in ranked[:n]]

    def _neighbour_support(self, q_id: int, T_cand_query: np.ndarray, X: np.ndarray,
                           D: np.ndarray, est: dict[int, np.ndarray]) -> list[int]:
        """Projected support of the loop (window points X, descriptors D, candidate frame) in
        each of the query's `loop_validate` best covisible keyframes on the edge, placed by
        the graph's estimate relative to the query."""
        if q_id not in est:
            return []
        T_q_c = np.linalg.inv(T_cand_query)
        out = []
        for a in self._best_covisible(q_id, est, self.p.loop_validate):
            n = self.kfs[a]
            T_n_c = np.linalg.inv(est[a]) @ est[q_id] @ T_q_c
            K = np.array([[n.fx, 0, n.cx], [0, n.fy, n.cy], [0, 0, 1.0]])
            out.append(projected_support(T_n_c, n.keypoints, n.descriptors, X, D, K,
                                         (n.width, n.height)))
        return out

    def _window_points(self, cand_id: int, est: dict[int, np.ndarray]
                       ) -> tuple[np.ndarray, np.ndarray]:
        """Map points (m,3, candidate camera frame, metres) and descriptors (m,32) of the
        candidate and its `loop_window` best covisible keyframes (by shared points) on the
        edge, placed by the graph's current estimate."""
        T_c_w = np.linalg.inv(est[cand_id]) if cand_id in est else None
        pts, descs = [], []
        for k in [cand_id, *self._best_covisible(cand_id, est, self.p.loop_window)]:
            idx, X = self.kfs[k].points_cam()
            if k != cand_id:
                if T_c_w is None:
                    continue
                T = T_c_w @ est[k]
                X = X @ T[:3, :3].T + T[:3, 3]
            pts.append(X)
            descs.append(self.kfs[k].descriptors[idx])
        return np.concatenate(pts), np.concatenate(descs)

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray) -> None:
        """Add a loop constraint to the graph."""
        self.graph.add_loop(a, b, T_a_b)
        self.loops.append((a, b))
        self.loop_poses.append(np.asarray(T_a_b, np.float64))

    def imu_counts(self) -> tuple[int, int, int]:
        """(IMU factors in the graph, IMU deltas refused by it, IMU deltas ignored)."""
        g = self.graph
        if isinstance(g, VIPoseGraph):
            return len(g.imu_edges), sum(g.imu_rejected.values()), self.imu_ignored
        return 0, 0, self.imu_ignored

    def optimise(self, n_iter: int = 1) -> None:
        """Run iSAM2 on whatever was added."""
        self.graph.update(n_iter)

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The global map K_g,edge now: (kf ids int64 (N,), t_ns int64 (N,), T_w_c (N,4,4)),
        the current optimised estimate (pending factors solved first; world ← rectified left
        camera, metres, in the device's world frame), ordered by keyframe time."""
        if self.graph.pending():
            self.graph.update()
        poses = self.graph.poses()
        ids = sorted((k for k in self.kfs if k in poses), key=lambda k: (self.kfs[k].t_ns, k))
        if not ids:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4, 4))
        return (np.array(ids, np.int64), np.array([self.kfs[k].t_ns for k in ids], np.int64),
                np.stack([poses[k] for k in ids]))

    def new_version(self) -> tuple[int, np.ndarray, np.ndarray] | None:
        """Bump the version if any keyframe is new or moved: (version, ids, poses) or None."""
        if self.graph.pending():
            self.graph.update()
        poses = self.graph.poses()
        ids = [k for k, T in poses.items() if k not in self.published
               or _moved(T, self.published[k], self.p.move_m, self.p.move_rad)]
        if not ids:
            return None
        self.version += 1
        for k in ids:
            self.published[k] = poses[k]
            self.changed_in[k] = self.version
        arr = np.array(ids, np.int64)
        return self.version, arr, np.stack([poses[k] for k in ids])

    def apply_version(self, version: int, ids: np.ndarray, poses: np.ndarray) -> None:
        """Replay a stored version (restart): published poses and version numbers."""
        for k, T in zip(ids.tolist(), poses, strict=True):
            self.published[k] = T
            self.changed_in[k] = version
        self.version = max(self.version, version)

    def changes_since(self, version: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids, published poses) of keyframes changed after `version`."""
        ids = [k for k, v in self.changed_in.items() if v > version]
        if not ids:
            return np.zeros(0, np.int64), np.zeros((0, 4, 4))
        return np.array(ids, np.int64), np.stack([self.published[k] for k in ids])
