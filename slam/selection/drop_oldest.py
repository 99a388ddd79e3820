"""DropOldest baseline (paper §VIII): when the number of keyframes is constrained, the oldest
are dropped, i.e. the newest are kept.

Local: K_loc = the l_loc newest candidates connected to k (base.py); K_fixed = the l_f newest
anchor-pool keyframes adjacent to the local map (ORB-SLAM3 covisible rule when the pool is
empty). Upload: candidates newest first, each taken if it still fits the byte budget.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    LocalSelection,
    covisible_fixed,
    finish_local,
    local_component,
    upload_fill,
    validate_local,
    validate_upload,
)
from slam.uncertainty import PoseGraph


class Policy:
    """Keep the newest keyframes."""

    name = "drop_oldest"

    def __init__(self, cfg: Any) -> None:
        del cfg

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        comp = sorted(local_component(graph, new_kf, cands, pool), key=graph.order, reverse=True)
        k_loc = comp[:l_loc]
        local = [new_kf, *k_loc]
        if not pool:
            fixed = covisible_fixed(graph, local, None, l_f)
            return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3)
        adj = sorted(covisible_fixed(graph, local, pool, len(pool)), key=graph.order,
                     reverse=True)
        return finish_local(graph, new_kf, k_loc, adj[:l_f], "newest-adjacent")

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, _ = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        order = sorted(cands, key=graph.order, reverse=True)
        return upload_fill(order, sizes, float(budget_bytes))
