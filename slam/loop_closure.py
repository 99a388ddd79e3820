"""Loop detection for the edge's global map: ORB descriptor retrieval + PnP verification.

Retrieval: every keyframe keeps a seeded subsample of its descriptors (`n_retrieval`, default
300) in one stacked database; a query matches its own subsample against the whole database
with brute-force Hamming (OpenCV) and each match closer than `max_hamming` votes for its
keyframe. Candidates are the top-voted keyframes not in the query's exclusion set (temporal /
covisible neighbours). Verification: full descriptor matching with Lowe's ratio test between
the query's keypoints and the candidate's features that have stereo depth, then
`cv2.solvePnPRansac` on the candidate's 3D points (candidate camera frame) and the query's 2D
keypoints (rectified pinhole, no distortion). Accepted when ≥ `min_inliers` inliers.
The result is T_cand_query (4×4): the query camera pose expressed in the candidate camera frame.

Spread: the share of the image the inliers cover, the area of their convex hull over the
image's (the smaller of query and candidate). Many inliers packed in a few per cent of the
image are one textured patch seen twice: a poster, or in the renders one real-image patch
pasted at two places of the room. Such a PnP solution fits the patch, not the place
(`experiments.loop_replay` on 14 kept stores: the 9 grossly wrong loops, 1–2.4 m and 17–47°
off, cover 0.3–6.1 %; right loops 8.9–65 %).

Support (guided matching, after ORB-SLAM3's loop closing, which projects the candidate's
covisible window into the query): the map points of the candidate and of its best covisible
neighbours, in the candidate's frame, are projected into the query with the PnP pose; each
takes the query keypoint within `radius_px` whose descriptor is nearest (≤ `max_hamming`),
one point per keypoint. The pose is refined on those matches and the support is the number of
them that reproject within `reproj_px`. A loop fitted on one patch has the patch's matches
only; a right loop is supported by the rest of the place too, so the image coverage of the
support (`support_spread`) separates them better than the PnP inliers' (12 kept stores, after
refinement: right loops from 0.152, the wrong ones from 0.071). The count does not: the
window's neighbours see the same patch, so a patch loop gains matches too.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree


@dataclass
class LoopCandidate:
    """A verified loop: keyframes (cand_id, query_id), relative pose, inlier count."""

    cand_id: int
    query_id: int
    T_cand_query: np.ndarray
    inliers: int
    votes: int
    spread: float = 1.0       # inliers' convex hull / image area (smaller of the two views)
    support: int = -1         # guided matches of the candidate's window (-1: not computed)
    support_spread: float = -1.0   # their convex hull / image area (query view)
    neighbour_support: tuple[int, ...] = ()   # window points explained in the query's
                                              # covisible keyframes (validation on only)
    depth_agree: float = float("nan")   # share of the support at the query's stereo depth
    depth_bias_px: float = float("nan")  # median disparity, loop − query stereo (px)


def hull_fraction(px: np.ndarray, width: int, height: int) -> float:
    """Area of the convex hull of pixel points (n,2) over the image area (0 below 3 points)."""
    if px.shape[0] < 3:
        return 0.0
    hull = cv2.convexHull(np.ascontiguousarray(px, np.float32))
    return float(cv2.contourArea(hull)) / float(width * height)


class LoopDetector:
    """Keyframe database for retrieval (see module doc). Not thread-safe."""

    def __init__(self, n_retrieval: int = 300, max_hamming: int = 40, min_votes: int = 15,
                 seed: int = 0):
        self.n_retrieval, self.max_hamming, self.min_votes = n_retrieval, max_hamming, min_votes
        self._rng = np.random.default_rng(seed)
        self._db = np.zeros((0, 32), np.uint8)
        self._owner = np.zeros(0, np.int64)
        self._ids: set[int] = set()
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._ids

    def _subsample(self, desc: np.ndarray) -> np.ndarray:
        if desc.shape[0] <= self.n_retrieval:
            return desc
        idx = np.sort(self._rng.choice(desc.shape[0], self.n_retrieval, replace=False))
        return desc[idx]

    def add(self, kf_id: int, descriptors: np.ndarray) -> None:
        """Insert a keyframe's descriptors (n, 32) uint8 into the database (once per id)."""
        if kf_id in self._ids or descriptors.shape[0] == 0:
            return
        sub = np.ascontiguousarray(self._subsample(descriptors), np.uint8)
        self._db = np.vstack([self._db, sub])
        self._owner = np.concatenate([self._owner, np.full(sub.shape[0], kf_id, np.int64)])
        self._ids.add(kf_id)

    def remove(self, kf_id: int) -> None:
        """Drop a keyframe from the database."""
        keep = self._owner != kf_id
        self._db, self._owner = self._db[keep], self._owner[keep]
        self._ids.discard(kf_id)

    def query(self, descriptors: np.ndarray, exclude: set[int], top: int = 3
              ) -> list[tuple[int, int]]:
        """[(kf_id, votes)] best first, at most `top`, votes ≥ min_votes, ids not excluded."""
        if self._db.shape[0] == 0 or descriptors.shape[0] == 0:
            return []
        q = np.ascontiguousarray(self._subsample(descriptors), np.uint8)
        matches = self._matcher.match(q, self._db)
        owners = [int(self._owner[m.trainIdx]) for m in matches if m.distance <= self.max_hamming]
        if not owners:
            return []
        ids, votes = np.unique(np.array(owners, np.int64), return_counts=True)
        order = np.argsort(-votes, kind="stable")
        out = [(int(ids[i]), int(votes[i])) for i in order
               if int(ids[i]) not in exclude and votes[i] >= self.min_votes]
        return out[:top]


def verify_pnp(query_kp: np.ndarray, query_desc: np.ndarray, cand_desc: np.ndarray,
               cand_pts_idx: np.ndarray, cand_pts_cam: np.ndarray, K: np.ndarray,
               ratio: float = 0.8, min_inliers: int = 30, reproj_px: float = 3.0,
               cand_kp: np.ndarray | None = None, image_wh: tuple[int, int] | None = None
               ) -> tuple[np.ndarray, int, float] | None:
    """Relative pose T_cand_query (4×4), inlier count and spread (module doc; 1.0 without
    `image_wh`), or None if not verified.

    cand_pts_idx: indices into cand_desc of features with depth; cand_pts_cam (m,3) their
    positions in the candidate camera frame (metres). query_kp (n,2), cand_kp (all of the
    candidate's, n_c×2) rectified pixels; image_wh (width, height) pixels."""
    if cand_pts_idx.size < min_inliers or query_desc.shape[0] < min_inliers:
        return None
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    pairs = matcher.knnMatch(np.ascontiguousarray(query_desc),
                             np.ascontiguousarray(cand_desc[cand_pts_idx]), k=2)
    qi, ci = [], []
    for p in pairs:
        if len(p) == 2 and p[0].distance < ratio * p[1].distance and p[0].distance <= 64:
            qi.append(p[0].queryIdx)
            ci.append(p[0].trainIdx)
    if len(qi) < min_inliers:
        return None
    obj = cand_pts_cam[np.array(ci)].astype(np.float64)
    img = query_kp[np.array(qi)].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, K.astype(np.float64), None, iterationsCount=200,
        reprojectionError=reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel()
    ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], K.astype(np.float64), None, rvec, tvec,
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    T_q_c = np.eye(4)
    T_q_c[:3, :3], T_q_c[:3, 3] = R, tvec.ravel()
    # re-count inliers after refinement
    uv, _ = _project(T_q_c, obj, K, min_z=1e-6)
    ok_in = np.linalg.norm(uv - img, axis=1) < reproj_px
    n_in = int(np.sum(ok_in))
    if n_in < min_inliers:
        return None
    spread = 1.0
    if image_wh is not None:
        w, h = image_wh
        spread = hull_fraction(img[ok_in], w, h)
        if cand_kp is not None:
            c_px = cand_kp[cand_pts_idx[np.array(ci)]][ok_in]
            spread = min(spread, hull_fraction(c_px, w, h))
    return np.linalg.inv(T_q_c), n_in, spread


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances (bits) of two (n,32) uint8 descriptor arrays."""
    return np.bitwise_count(np.bitwise_xor(a, b)).sum(axis=1, dtype=np.int32)


def _project(T_q_c: np.ndarray, X: np.ndarray, K: np.ndarray, min_z: float = 0.05
             ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n,2) of camera-c points X (n,3) in camera q (inf behind), and a mask of those
    more than min_z metres in front."""
    P = X @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    front = P[:, 2] > min_z
    uv = np.full((X.shape[0], 2), np.inf)
    uv[front] = (P[front, :2] / P[front, 2:3]) @ K[:2, :2].T + K[:2, 2]
    return uv, front


def guided_matches(T_q_c: np.ndarray, query_kp: np.ndarray, query_desc: np.ndarray,
                   pts_cam: np.ndarray, pts_desc: np.ndarray, K: np.ndarray,
                   image_wh: tuple[int, int], radius_px: float, max_hamming: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(point indices, query keypoint indices) of guided matches (module doc): points pts_cam
    (m,3) in camera c projected with T_q_c (4×4, q ← c) into the query image."""
    empty = np.zeros(0, np.int64)
    if pts_cam.shape[0] == 0 or query_kp.shape[0] == 0:
        return empty, empty
    uv, front = _project(T_q_c, pts_cam, K)
    w, h = image_wh
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    pi = np.flatnonzero(inside)
    if pi.size == 0:
        return empty, empty
    near = cKDTree(query_kp.astype(np.float64)).query_ball_point(uv[pi], r=radius_px)
    counts = np.fromiter((len(n) for n in near), np.int64, pi.size)
    if counts.sum() == 0:
        return empty, empty
    p_all = np.repeat(pi, counts)
    q_all = np.fromiter((j for n in near for j in n), np.int64, int(counts.sum()))
    d = hamming(pts_desc[p_all], query_desc[q_all])
    ok = d <= max_hamming
    p_all, q_all, d = p_all[ok], q_all[ok], d[ok]
    # best keypoint per point, then best point per keypoint
    for by_point in (True, False):
        key = p_all if by_point else q_all
        order = np.lexsort((d, key))
        first = np.ones(order.size, bool)
        first[1:] = key[order][1:] != key[order][:-1]
        keep = order[first]
        p_all, q_all, d = p_all[keep], q_all[keep], d[keep]
    return p_all, q_all


def _refine(T_q_c: np.ndarray, obj: np.ndarray, img: np.ndarray, K: np.ndarray
            ) -> np.ndarray | None:
    """T_q_c refined by Levenberg–Marquardt on 3D–2D matches (None if OpenCV fails)."""
    rvec, _ = cv2.Rodrigues(T_q_c[:3, :3])
    tvec = T_q_c[:3, 3].reshape(3, 1).copy()
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec, tvec, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return T


def guided_fit(T_cand_query: np.ndarray, query_kp: np.ndarray, query_desc: np.ndarray,
               pts_cam: np.ndarray, pts_desc: np.ndarray, K: np.ndarray,
               image_wh: tuple[int, int], radius_px: float = 8.0, max_hamming: int = 50,
               reproj_px: float = 3.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(refined T_q_c (q ← c), point indices, query keypoint indices) of the support of a PnP
    loop (module doc; arguments as `guided_support`). Twice: matches are searched within
    radius_px, the pose refined on all of them, then on those within reproj_px of it; the
    support is the matches within reproj_px of the final pose (empty when OpenCV fails)."""
    Kd = K.astype(np.float64)
    T_q_c = np.linalg.inv(np.asarray(T_cand_query, np.float64))
    empty = np.zeros(0, np.int64)
    pi = qi = empty
    keep = np.zeros(0, bool)
    for _ in range(2):          # match, refine on all matches, then on those within reproj_px
        pi, qi = guided_matches(T_q_c, query_kp, query_desc, pts_cam, pts_desc, Kd, image_wh,
                                radius_px, max_hamming)
        obj, img = pts_cam[pi].astype(np.float64), query_kp[qi].astype(np.float64)
        keep = np.ones(pi.size, bool)
        for _ in range(2):
            T_new = _refine(T_q_c, obj[keep], img[keep], Kd) if keep.sum() >= 6 else None
            if T_new is None:
                return T_q_c, empty, empty
            T_q_c = T_new
            uv, _ = _project(T_q_c, obj, Kd)
            keep = np.linalg.norm(uv - img, axis=1) < reproj_px
    return T_q_c, pi[keep], qi[keep]


def guided_support(T_cand_query: np.ndarray, query_kp: np.ndarray, query_desc: np.ndarray,
                   pts_cam: np.ndarray, pts_desc: np.ndarray, K: np.ndarray,
                   image_wh: tuple[int, int], radius_px: float = 8.0, max_hamming: int = 50,
                   reproj_px: float = 3.0) -> tuple[np.ndarray, int, float]:
    """(refined T_cand_query, support, support spread) of a PnP loop (module doc; `guided_fit`).
    pts_cam (m,3): the window's points in the candidate camera frame (metres), pts_desc
    (m,32) their descriptors; query_kp (n,2) rectified pixels; image_wh (width, height)
    pixels. The spread is the support's convex hull over the image area."""
    T_q_c, _, qi = guided_fit(T_cand_query, query_kp, query_desc, pts_cam, pts_desc, K,
                              image_wh, radius_px, max_hamming, reproj_px)
    return (np.linalg.inv(T_q_c), int(qi.size),
            hull_fraction(query_kp[qi].astype(np.float64), *image_wh))


def depth_agreement(T_q_c: np.ndarray, pts_cam: np.ndarray, query_depth: np.ndarray,
                    fx: float, baseline_m: float, tol_px: float = 2.0
                    ) -> tuple[float, float, int]:
    """How well a loop pose agrees with the query's own stereo depth: (share of matches whose
    disparity under the loop, fx·b / z, is within tol_px of the query's measured one, median
    signed disparity difference predicted − measured in px, matches with a query depth).
    pts_cam (m,3): the matched window points (candidate frame, metres); query_depth (m,):
    the matched query keypoints' stereo depth (metres, NaN: none). A place fitted on a copy of
    its texture at another scale projects right but lies at the wrong depth. (NaN, NaN, 0)
    without matches that have a depth."""
    ok = np.isfinite(query_depth) & (query_depth > 0)
    n = int(ok.sum())
    if n == 0:
        return float("nan"), float("nan"), 0
    P = pts_cam[ok] @ T_q_c[:3, :3].T + T_q_c[:3, 3]
    front = P[:, 2] > 1e-3
    if not np.any(front):
        return 0.0, float("nan"), n
    diff = fx * baseline_m / P[front, 2] - fx * baseline_m / query_depth[ok][front]
    return float(np.sum(np.abs(diff) < tol_px)) / n, float(np.median(diff)), n


def projected_support(T_q_c: np.ndarray, query_kp: np.ndarray, query_desc: np.ndarray,
                      pts_cam: np.ndarray, pts_desc: np.ndarray, K: np.ndarray,
                      image_wh: tuple[int, int], radius_px: float = 8.0,
                      max_hamming: int = 50, reproj_px: float = 3.0) -> int:
    """Guided matches of points pts_cam (camera c, metres) in view q at the fixed pose T_q_c
    (q ← c) that reproject within reproj_px: the support of a loop in one of the query's
    covisible keyframes (geometric validation; no refinement)."""
    Kd = K.astype(np.float64)
    pi, qi = guided_matches(T_q_c, query_kp, query_desc, pts_cam, pts_desc, Kd, image_wh,
                            radius_px, max_hamming)
    if pi.size == 0:
        return 0
    uv, _ = _project(T_q_c, pts_cam[pi].astype(np.float64), Kd)
    return int(np.sum(np.linalg.norm(uv - query_kp[qi], axis=1) < reproj_px))
