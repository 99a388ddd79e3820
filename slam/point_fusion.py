"""Map-point fusion between a new keyframe and its neighbours (in the spirit of ORB-SLAM3's
LocalMapping::SearchInNeighbors + ORBmatcher::Fuse; own code).

Each keyframe creates its own stereo points, so without fusion the same 3-D landmark exists
once per keyframe that saw it first, and keyframes share few points: the covisibility graph
(the weighted pose graph of the selection policies) stays a thin chain. Fusion, for a new
keyframe k and its target keyframes (best covisible, their best covisible, and the last few
keyframes by time):
  forward  — k's points are projected into every target; a point that lands on a keypoint
             with a close descriptor becomes an observation of that keypoint, or, if the
             keypoint already has a point, the two points are merged (the one with more
             observations survives, as ORB-SLAM's Replace);
  backward — the targets' points are projected into k in the same way.
Acceptance per (point, keypoint) pair: keypoint level in [pred−1, pred] of the point's
predicted pyramid level, within `radius_px`·scale(pred) of the projection, reprojection χ²
(σ² = scale²) ≤ 5.99 (no right coordinate) / 7.81 (stereo: u, v, u_right), distance within
the point's scale-invariance range, Hamming ≤ TH_LOW; per point the best keypoint, per
keypoint the best point. Poses are T_w_c (world ← rectified left camera), metres, pixels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from slam.camera import StereoCamera, se3_inv, transform
from slam.features import TH_LOW, best_unique_matches, hamming_pairs, radius_pairs
from slam.map import KeyFrame, Map

CHI2_MONO = 5.991    # 2 dof, 95 %
CHI2_STEREO = 7.815  # 3 dof, 95 %


@dataclass
class FusionStats:
    """What one fusion pass did (counts; ms wall time)."""

    targets: int = 0
    added: int = 0          # new observations of an existing point
    merged: int = 0         # duplicate points merged into one
    ms: float = 0.0
    changed: tuple[int, ...] = ()   # keyframes whose observations changed (incl. k):
                                    # their covisibility rows must be recomputed


def fusion_targets(map_: Map, kf_id: int, n_covisible: int = 10, n_second: int = 5,
                   n_temporal: int = 5) -> list[int]:
    """Target keyframes of kf_id: its n_covisible best covisible keyframes, n_second best of
    each of those, and the n_temporal keyframes inserted just before it (so a keyframe whose
    covisibility is still thin is fused with its time neighbours)."""
    with map_.lock:
        first = map_.covisibility(kf_id)
        best = sorted(first, key=lambda k: (-first[k], -k))[:n_covisible]
        out = list(best)
        for b in best:
            if b not in map_.keyframes:
                continue
            cv = map_.covisibility(b)
            out += [k for k in sorted(cv, key=lambda k: (-cv[k], -k))[:n_second]]
        older = [k for k in map_.keyframes if k < kf_id]
        out += older[-n_temporal:]
    return [k for k in dict.fromkeys(out) if k != kf_id and k in map_.keyframes]


def _match_into(map_: Map, kf: KeyFrame, pids: np.ndarray, cam: StereoCamera,
                scales: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(point ids, keypoint indices of kf) accepted for fusion (see module doc); pure
    geometry + descriptors, no map change."""
    empty = np.zeros(0, np.int64)
    pids = pids[map_.is_valid(pids)]
    seen = kf.point_ids[kf.point_ids >= 0]
    pids = pids[~np.isin(pids, seen)]
    if len(pids) == 0 or len(kf) == 0:
        return empty, empty
    P_c = transform(se3_inv(kf.T_w_c), map_.points(pids))
    z = P_c[:, 2]
    front = z > 0.1
    pids, P_c = pids[front], P_c[front]
    if len(pids) == 0:
        return empty, empty
    uvr = cam.project(P_c)
    dist = np.linalg.norm(P_c, axis=1)
    maxd = map_.max_distance(pids).astype(np.float64)
    mind = maxd / scales[-1]
    ok = cam.in_image(uvr[:, :2]) & (dist >= 0.8 * mind) & (dist <= 1.2 * maxd)
    pids, uvr, dist, maxd = pids[ok], uvr[ok], dist[ok], maxd[ok]
    if len(pids) == 0:
        return empty, empty
    sf = map_.scale_factor
    pred = np.ceil(np.log(np.maximum(maxd, 1e-9) / dist) / np.log(sf))
    pred = np.clip(pred, 0, len(scales) - 1).astype(np.int64)
    rad = radius_px * scales[pred]
    kp = kf.keypoints.astype(np.float64)
    qi, kj = radius_pairs(kp, uvr[:, :2], rad, float(rad.max()))
    lv = kf.levels[kj].astype(np.int64)
    keep = (lv >= pred[qi] - 1) & (lv <= pred[qi])
    qi, kj, lv = qi[keep], kj[keep], lv[keep]
    inv_s2 = 1.0 / scales[lv] ** 2
    e2 = ((uvr[qi, :2] - kp[kj]) ** 2).sum(axis=1)
    rx = kf.right_x[kj].astype(np.float64)
    stereo = np.isfinite(rx)
    e2 = e2 + np.where(stereo, (uvr[qi, 2] - np.where(stereo, rx, 0.0)) ** 2, 0.0)
    keep = e2 * inv_s2 <= np.where(stereo, CHI2_STEREO, CHI2_MONO)
    qi, kj = qi[keep], kj[keep]
    if len(qi) == 0:
        return empty, empty
    d = hamming_pairs(map_.descriptors(pids[qi]), kf.descriptors[kj])
    bq, bk = best_unique_matches(qi, kj, d, TH_LOW, None, len(kf))
    return pids[bq], bk


def _apply(map_: Map, kf: KeyFrame, pids: np.ndarray, kps: np.ndarray,
           touched: set[int]) -> tuple[int, int]:
    """Link/merge accepted pairs into kf (under the map lock). Returns (added, merged); adds
    to `touched` the keyframes whose observations changed."""
    added = merged = 0
    with map_.lock:
        for pid, i in zip(pids.tolist(), kps.tolist(), strict=True):
            if not map_.is_valid(np.array([pid]))[0] or kf.id in map_.observations(pid):
                continue
            cur = int(kf.point_ids[i])
            if cur >= 0 and map_.is_valid(np.array([cur]))[0]:
                if cur == pid:
                    continue
                if len(map_.observations(cur)) > len(map_.observations(pid)):
                    touched.update(map_.replace_point(pid, cur))
                else:
                    touched.update(map_.replace_point(cur, pid))
                merged += 1
            else:
                map_.add_observation(pid, kf, i)
                added += 1
            touched.add(kf.id)
    return added, merged


def fuse_keyframe(map_: Map, kf_id: int, cam: StereoCamera, radius_px: float = 3.0,
                  targets: list[int] | None = None) -> FusionStats:
    """Forward + backward fusion of keyframe kf_id with its targets (`fusion_targets` by
    default). Returns counts and the keyframes whose observations changed."""
    t0 = time.perf_counter()
    st = FusionStats()
    kf = map_.keyframes.get(kf_id)
    if kf is None:
        return st
    tg = fusion_targets(map_, kf_id) if targets is None else list(targets)
    st.targets = len(tg)
    scales = map_.scale_factor ** np.arange(map_.n_levels, dtype=np.float64)
    changed = {kf_id}
    for t in tg:                                    # forward: k's points into each target
        tkf = map_.keyframes.get(t)
        if tkf is None:
            continue
        with map_.lock:
            own = kf.point_ids[kf.point_ids >= 0].copy()
            pids, kps = _match_into(map_, tkf, own, cam, scales, radius_px)
        a, m = _apply(map_, tkf, pids, kps, changed)
        st.added += a
        st.merged += m
    with map_.lock:                                 # backward: the targets' points into k
        arrs = [map_.keyframes[t].point_ids for t in tg if t in map_.keyframes]
        cand = np.unique(np.concatenate(arrs)) if arrs else np.zeros(0, np.int64)
        cand = cand[cand >= 0]
        pids, kps = _match_into(map_, kf, cand, cam, scales, radius_px)
    a, m = _apply(map_, kf, pids, kps, changed)
    st.added += a
    st.merged += m
    st.changed = tuple(sorted(changed))
    st.ms = (time.perf_counter() - t0) * 1e3
    return st
