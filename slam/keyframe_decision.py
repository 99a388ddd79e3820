"""Keyframe decision in the spirit of ORB-SLAM3's Tracking::NeedNewKeyFrame (own code).

Stereo rules: a new keyframe is needed when (a) enough frames passed since the last one
(≥ max_frames, i.e. one second), or local mapping is idle, or tracking is weak (inliers
< 25% of the reference keyframe's well-observed points, or too few close points tracked
while many close untracked ones exist), AND (b) tracking has become different enough from
the reference keyframe (inliers < 75% of its points, or the close-points condition) with
more than 15 inliers. Stereo-inertial adds: at least every 0.5 s.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class KeyframeDecisionInput:
    """What the tracker knows about the current frame (counts are numbers of points)."""

    frames_since_kf: int
    seconds_since_kf: float
    n_inliers: int
    n_ref_matches: int          # points of the reference keyframe observed by ≥ n_min_obs kfs
    n_tracked_close: int        # close (depth < th_depth) stereo points tracked
    n_non_tracked_close: int    # close stereo points not matched to the map
    n_keyframes: int
    local_mapping_idle: bool
    local_mapping_queue: int
    inertial: bool = False


def need_new_keyframe(x: KeyframeDecisionInput, max_frames: int, min_frames: int = 0,
                      max_queue: int = 3) -> bool:
    """True if a keyframe should be inserted now (see module doc)."""
    if not x.local_mapping_idle and x.local_mapping_queue >= max_queue:
        return False
    th_ref_ratio = 0.4 if x.n_keyframes < 2 else 0.75
    need_close = x.n_tracked_close < 100 and x.n_non_tracked_close > 70
    c1a = x.frames_since_kf >= max_frames
    c1b = x.frames_since_kf >= min_frames and x.local_mapping_idle
    c1c = x.n_inliers < x.n_ref_matches * 0.25 or need_close
    c2 = (x.n_inliers < x.n_ref_matches * th_ref_ratio or need_close) and x.n_inliers > 15
    c3 = x.inertial and x.seconds_since_kf >= 0.5
    return bool(((c1a or c1b or c1c) and c2) or (c3 and x.n_inliers > 15))
