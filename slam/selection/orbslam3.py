"""ORB-SLAM3 default baseline (paper §VIII "original ORB-SLAM3").

Written after reading `Optimizer::LocalBundleAdjustment` (UZ-SLAMLab/ORB_SLAM3,
src/Optimizer.cc): the local keyframes are the current keyframe plus all its covisible
keyframes (`GetVectorCovisibleKeyFrames`, i.e. covisibility-graph neighbours with weight above
the threshold), the local map points are those seen by them, and the fixed keyframes are the
keyframes that observe a local map point but are not local. In our pose-graph terms: local =
{k} ∪ (neighbours of k among the candidates), no l_loc limit; fixed = every keyframe adjacent
to a local keyframe that is not local (any keyframe of the graph, anchor pool or not), no l_f
limit. `fixed_rule` is always "orbslam3-covisible".

Upload: the global map holds all keyframes, so every candidate is returned — deliberately
ignoring the byte budget (that is the baseline's definition; the uploader queues the excess).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    LocalSelection,
    covisible_fixed,
    finish_local,
    validate_local,
    validate_upload,
)
from slam.uncertainty import PoseGraph


class Policy:
    """ORB-SLAM3's own local window; uploads everything."""

    name = "orbslam3"
    ignores_budget = True

    def __init__(self, cfg: Any) -> None:
        del cfg

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, _pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        nbs = graph.neighbors(new_kf)
        k_loc = [c for c in cands if c in nbs]
        local = [new_kf, *k_loc]
        fixed = covisible_fixed(graph, local, None, len(graph))
        return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3)

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, _ = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        return list(cands)
