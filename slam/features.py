"""ORB features (OpenCV) with the ORB-SLAM3 pyramid, and vectorised descriptor distances.

Keypoints are pixel coordinates in the (rectified) image they were extracted from; `levels`
is the pyramid octave (scale = scale_factor**level). Descriptors are (n, 32) uint8.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

TH_HIGH = 100   # ORB-SLAM's loose Hamming threshold (projection search)
TH_LOW = 50     # strict threshold


@dataclass
class Features:
    """ORB features of one image: keypoints (n,2) float32 px, levels (n,) int8, descriptors."""

    keypoints: np.ndarray
    levels: np.ndarray
    descriptors: np.ndarray
    angles: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @staticmethod
    def empty() -> Features:
        return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.int8),
                        np.zeros((0, 32), np.uint8), np.zeros(0, np.float32))


class OrbExtractor:
    """cv2.ORB with the ORB-SLAM3 pyramid; retries with the low FAST threshold if too few."""

    def __init__(self, n_features: int = 1000, scale_factor: float = 1.2, n_levels: int = 8,
                 ini_th_fast: int = 20, min_th_fast: int = 7) -> None:
        if n_features < 1 or n_levels < 1 or scale_factor <= 1.0:
            raise ValueError(
                f"OrbExtractor: bad settings n_features={n_features} n_levels={n_levels} "
                f"scale_factor={scale_factor}"
            )
        self.n_features = n_features
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.scales = scale_factor ** np.arange(n_levels)
        self.inv_sigma2 = 1.0 / self.scales**2
        self._orbs = [self._make(ini_th_fast) for _ in range(2)]
        self._orbs_low = [self._make(min_th_fast) for _ in range(2)]
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="orb")

    def _make(self, fast: int) -> cv2.ORB:
        return cv2.ORB_create(nfeatures=self.n_features, scaleFactor=self.scale_factor,
                              nlevels=self.n_levels, edgeThreshold=19, patchSize=31,
                              fastThreshold=fast)

    def _extract(self, image: np.ndarray, slot: int) -> Features:
        kps, desc = self._orbs[slot].detectAndCompute(image, None)
        if len(kps) < self.n_features // 4:
            kps, desc = self._orbs_low[slot].detectAndCompute(image, None)
        if desc is None or len(kps) == 0:
            return Features.empty()
        xy = np.array([k.pt for k in kps], dtype=np.float32)
        lv = np.array([k.octave for k in kps], dtype=np.int8)
        ang = np.array([k.angle for k in kps], dtype=np.float32)
        return Features(xy, lv, desc, ang)

    def extract(self, image: np.ndarray) -> Features:
        """Features of one grayscale uint8 image."""
        return self._extract(image, 0)

    def extract_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[Features, Features]:
        """Features of a stereo pair, extracted in two threads (OpenCV releases the GIL)."""
        fut = self._pool.submit(self._extract, right, 1)
        fl = self._extract(left, 0)
        return fl, fut.result()


def hamming_pairs(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distance between (m,32) uint8 arrays d1[i] and d2[i] → (m,) int."""
    x = np.bitwise_xor(d1.view(np.uint64), d2.view(np.uint64))
    return np.bitwise_count(x).sum(axis=1, dtype=np.int32)


def hamming_matrix(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """All-pairs Hamming distances (n1, n2) int32 (OpenCV batchDistance, SIMD)."""
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros((len(d1), len(d2)), np.int32)
    dist, _ = cv2.batchDistance(d1, d2, cv2.CV_32S, normType=cv2.NORM_HAMMING)
    return dist


def radius_pairs(points_xy: np.ndarray, query_xy: np.ndarray, radius: np.ndarray,
                 cell: float) -> tuple[np.ndarray, np.ndarray]:
    """All (query i, point j) with |query_i − point_j| ≤ radius_i, via a uniform grid.

    `cell` must be ≥ max(radius). The grid has cells of 2·cell, so a query's disc lies in
    the 2×2 block of cells nearest to it: 4 vectorised lookups. Returns (qi, pj) int arrays.
    """
    if len(points_xy) == 0 or len(query_xy) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    size = 2.0 * max(float(cell), 1e-3)
    off = 2
    pg = np.floor(points_xy / size).astype(np.int64) + off
    qf = query_xy / size
    qg = np.floor(qf).astype(np.int64) + off
    side = np.where(qf - np.floor(qf) < 0.5, -1, 1)         # nearer neighbour per axis
    ncols = int(max(pg[:, 0].max(), qg[:, 0].max())) + 3
    pkey = pg[:, 1] * ncols + pg[:, 0]
    order = np.argsort(pkey, kind="stable")
    skey = pkey[order]
    qis, pjs = [], []
    ar = np.arange(len(query_xy))
    for dy in (0, 1):
        for dx in (0, 1):
            k = (qg[:, 1] + dy * side[:, 1]) * ncols + (qg[:, 0] + dx * side[:, 0])
            lo = np.searchsorted(skey, k, "left")
            hi = np.searchsorted(skey, k, "right")
            cnt = hi - lo
            tot = int(cnt.sum())
            if tot == 0:
                continue
            qis.append(np.repeat(ar, cnt))
            start = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)
            pjs.append(order[start + np.arange(tot)])
    if not qis:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    qi = np.concatenate(qis)
    pj = np.concatenate(pjs)
    d2 = ((query_xy[qi] - points_xy[pj]) ** 2).sum(axis=1)
    keep = d2 <= radius[qi] ** 2
    return qi[keep], pj[keep]


def best_unique_matches(qi: np.ndarray, pj: np.ndarray, dist: np.ndarray, max_dist: int,
                        ratio: float | None, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """From candidate pairs keep each query's best (lowest distance, ties: lowest j; ratio
    test vs its 2nd best), then make each point j used once (lowest distance wins, ties:
    lowest query). Returns (query idx, point idx) ordered by point idx."""
    if len(qi) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    o = np.lexsort((pj, dist, qi))          # ties: lowest point index first
    qi, pj, dist = qi[o], pj[o], dist[o]
    first = np.ones(len(qi), bool)
    first[1:] = qi[1:] != qi[:-1]
    idx_first = np.flatnonzero(first)
    bq, bp, bd = qi[idx_first], pj[idx_first], dist[idx_first]
    keep = bd <= max_dist
    if ratio is not None:
        nxt = idx_first + 1
        has2 = (nxt < len(qi))
        has2[has2] = qi[nxt[has2]] == bq[has2]
        second = np.full(len(bq), np.iinfo(np.int32).max, dtype=np.int64)
        second[has2] = dist[nxt[has2]]
        keep &= ~has2 | (bd < ratio * second)
    bq, bp, bd = bq[keep], bp[keep], bd[keep]
    o = np.lexsort((bd, bp))
    bq, bp = bq[o], bp[o]
    first = np.ones(len(bp), bool)
    first[1:] = bp[1:] != bp[:-1]
    return bq[first], bp[first]
