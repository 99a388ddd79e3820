"""Rectified stereo matching along image rows → disparity, right column and depth.

Vectorised: all-pairs Hamming (OpenCV) masked by the row band (scaled by pyramid level),
the disparity range and level compatibility; best match per left keypoint with unique right
keypoints; optional sub-pixel refinement by SAD block matching on the rectified images with a
parabola fit (as ORB-SLAM's Frame::ComputeStereoMatches), then median-based outlier rejection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.camera import StereoCamera
from slam.features import TH_HIGH, TH_LOW, Features, hamming_pairs


@dataclass
class StereoMatches:
    """Per left keypoint: right column u_r (nan = none), depth metres (nan = none)."""

    right_x: np.ndarray
    depth: np.ndarray

    @property
    def n_valid(self) -> int:
        return int(np.isfinite(self.depth).sum())


def match_stereo(left: Features, right: Features, cam: StereoCamera, scales: np.ndarray,
                 left_img: np.ndarray | None = None, right_img: np.ndarray | None = None,
                 row_band_px: float = 2.0, min_depth_m: float = 0.2,
                 max_hamming: int = (TH_HIGH + TH_LOW) // 2,
                 subpixel: bool = True) -> StereoMatches:
    """Match left to right features of a rectified pair (see module doc). Units: px, m."""
    n = len(left)
    right_x = np.full(n, np.nan, np.float32)
    depth = np.full(n, np.nan, np.float32)
    if n == 0 or len(right) == 0:
        return StereoMatches(right_x, depth)
    max_disp = cam.bf / min_depth_m
    li, rj, dist = _row_band_candidates(left, right, scales, row_band_px, max_disp)
    keep = dist <= max_hamming
    li, rj, dist = li[keep], rj[keep], dist[keep]
    # best right per left keypoint, then each right keypoint once (lowest distance wins)
    o = np.lexsort((dist, li))
    li, rj, dist = li[o], rj[o], dist[o]
    first = np.ones(len(li), bool)
    first[1:] = li[1:] != li[:-1]
    li, rj, dist = li[first], rj[first], dist[first]
    o = np.lexsort((dist, rj))
    li, rj = li[o], rj[o]
    first = np.ones(len(rj), bool)
    first[1:] = rj[1:] != rj[:-1]
    li, rj = li[first], rj[first]
    ur = right.keypoints[rj, 0].astype(np.float64)
    ul = left.keypoints[li, 0].astype(np.float64)
    vl = left.keypoints[li, 1].astype(np.float64)
    sad_cost = None
    if subpixel and left_img is not None and right_img is not None and len(li):
        ur, sad_cost, valid = _refine_subpixel(left_img, right_img, ul, vl, ur)
        li, ul, ur, sad_cost = li[valid], ul[valid], ur[valid], sad_cost[valid]
    d = ul - ur
    valid = (d > 0.05) & (d <= max_disp)
    if sad_cost is not None and valid.sum() > 8:
        med = np.median(sad_cost[valid])
        valid &= sad_cost < 1.5 * 1.4 * med
    li, ur, d = li[valid], ur[valid], d[valid]
    right_x[li] = ur
    depth[li] = cam.bf / d
    return StereoMatches(right_x, depth)


def _refine_subpixel(left_img: np.ndarray, right_img: np.ndarray, ul: np.ndarray, vl: np.ndarray,
                     ur: np.ndarray, w: int = 3, L: int = 3) -> tuple[np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    """SAD block matching of a (2w+1)² patch over ±L columns + parabola; full-resolution.

    Returns (refined u_r, SAD cost at the best offset, valid mask)."""
    H, W = left_img.shape
    xl = np.rint(ul).astype(np.int64)
    yl = np.rint(vl).astype(np.int64)
    xr = np.rint(ur).astype(np.int64)
    valid = ((yl - w >= 0) & (yl + w < H) & (xl - w >= 0) & (xl + w < W)
             & (xr - w - L >= 0) & (xr + w + L < W))
    out_ur = ur.copy()
    cost = np.full(len(ul), np.inf)
    idx = np.flatnonzero(valid)
    valid_out = np.zeros(len(ul), bool)
    if len(idx) == 0:
        return out_ur, cost, valid_out
    dy = np.arange(-w, w + 1)[None, :, None]
    dxl = np.arange(-w, w + 1)[None, None, :]
    dxr = np.arange(-w - L, w + L + 1)[None, None, :]
    rows = yl[idx, None, None] + dy
    lp = left_img[rows, xl[idx, None, None] + dxl].astype(np.int16)
    lp -= lp[:, w:w + 1, w:w + 1]
    strip = right_img[rows, xr[idx, None, None] + dxr].astype(np.int16)
    win = np.lib.stride_tricks.sliding_window_view(strip, 2 * w + 1, axis=2)
    win = win - win[:, w:w + 1, :, w:w + 1]
    sads = np.abs(lp[:, :, None, :] - win).sum(axis=(1, 3), dtype=np.int32).astype(np.float32)
    offs = np.arange(-L, L + 1)
    kbest = np.argmin(sads, axis=1)
    inner = (kbest > 0) & (kbest < len(offs) - 1)
    r = np.arange(len(idx))
    kb = np.clip(kbest, 1, len(offs) - 2)
    d1, d2, d3 = sads[r, kb - 1], sads[r, kb], sads[r, kb + 1]
    denom = 2.0 * (d1 + d3 - 2.0 * d2)
    safe = np.where(np.abs(denom) > 1e-6, denom, 1.0)
    delta = np.where(np.abs(denom) > 1e-6, (d1 - d3) / safe, 0.0)
    good = inner & (np.abs(delta) < 1.0)
    new_ur = xr[idx] + offs[kbest] + delta
    out_ur[idx[good]] = new_ur[good]
    cost[idx[good]] = d2[good]
    valid_out[idx[good]] = True
    return out_ur, cost, valid_out


def _row_band_candidates(left: Features, right: Features, scales: np.ndarray, row_band_px: float,
                         max_disp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (left i, right j, Hamming) with |v_l − v_r| ≤ band·scale(level_l),
    0 ≤ u_l − u_r ≤ max_disp and |level_l − level_r| ≤ 1 (rows sorted + searchsorted)."""
    yr = right.keypoints[:, 1]
    order = np.argsort(yr, kind="stable")
    ys = yr[order]
    band = row_band_px * scales[left.levels.astype(np.int64)]
    yl = left.keypoints[:, 1]
    lo = np.searchsorted(ys, yl - band, "left")
    hi = np.searchsorted(ys, yl + band, "right")
    cnt = hi - lo
    tot = int(cnt.sum())
    if tot == 0:
        z = np.zeros(0, np.int64)
        return z, z, z
    li = np.repeat(np.arange(len(left)), cnt)
    start = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)
    rj = order[start + np.arange(tot)]
    disp = left.keypoints[li, 0] - right.keypoints[rj, 0]
    lvl = np.abs(left.levels[li].astype(np.int16) - right.levels[rj].astype(np.int16))
    ok = (disp >= 0) & (disp <= max_disp) & (lvl <= 1)
    li, rj = li[ok], rj[ok]
    dist = hamming_pairs(left.descriptors[li], right.descriptors[rj])
    return li, rj, dist
