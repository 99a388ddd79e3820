"""Random baseline (paper §VIII): keyframes chosen uniformly at random, seeded.

Local: K_loc = a uniform sample of min(l_loc, n) candidates connected to k (base.py);
K_fixed = a uniform sample of ≤ l_f anchor-pool keyframes adjacent to the local map (ORB-SLAM3
covisible rule when the pool is empty). Upload: candidates in random order, each taken if it
still fits the byte budget. One numpy Generator per policy instance (seed = cfg.seed): the
same seed and the same call sequence give the same selections.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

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
    """Seeded random selection."""

    name = "random"

    def __init__(self, cfg: Any) -> None:
        self.seed = int(cfg.seed)
        self.rng = np.random.default_rng(self.seed)

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        comp = local_component(graph, new_kf, cands, pool)
        n = min(l_loc, len(comp))
        k_loc = [comp[i] for i in sorted(self.rng.choice(len(comp), n, replace=False))]
        local = [new_kf, *k_loc]
        if not pool:
            fixed = covisible_fixed(graph, local, None, l_f)
            return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3)
        adj = covisible_fixed(graph, local, pool, len(pool))
        adj.sort(key=graph.order)
        m = min(l_f, len(adj))
        fixed = [adj[i] for i in sorted(self.rng.choice(len(adj), m, replace=False))]
        return finish_local(graph, new_kf, k_loc, fixed, "random-adjacent")

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, _ = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        order = [cands[i] for i in self.rng.permutation(len(cands))]
        return upload_fill(order, sizes, float(budget_bytes))
