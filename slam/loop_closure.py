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
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class LoopCandidate:
    """A verified loop: keyframes (cand_id, query_id), relative pose, inlier count."""

    cand_id: int
    query_id: int
    T_cand_query: np.ndarray
    inliers: int
    votes: int
    spread: float = 1.0       # inliers' convex hull / image area (smaller of the two views)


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
    proj = (obj @ R.T + tvec.ravel())
    front = proj[:, 2] > 1e-6
    uv = np.full((obj.shape[0], 2), np.inf)
    uv[front] = (proj[front, :2] / proj[front, 2:3]) @ K[:2, :2].T + K[:2, 2]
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
