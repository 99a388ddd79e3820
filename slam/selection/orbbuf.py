"""ORBBuf baseline (paper §VIII, after Wang et al., ORBBuf, IROS 2021): keep the set that
maximises the minimal edge weight between temporally adjacent selected keyframes.

The keyframes form a temporal chain (insertion order); the quality of a kept set is the
minimum, over consecutive kept keyframes, of their total edge weight in the pose graph (0 when
they share no edge). Like ORBBuf's buffer, when the set is over its limit we repeatedly drop
the keyframe whose removal hurts that quality least, i.e. leaves the largest minimum (ties:
the larger new adjacent weight, then the oldest keyframe). Keyframes that must stay (the new
keyframe k; on the upload side the on-edge keyframes) are in the chain but never dropped.

Local: chain = {k} ∪ candidates connected to k, reduced to l_loc candidates. K_fixed = the l_f
anchor-pool keyframes with the largest total weight to the local map (ORB-SLAM3 covisible rule
when the pool is empty). Upload: chain = on-edge ∪ candidates, candidates dropped until their
sizes fit the byte budget.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    LocalSelection,
    covisible_fixed,
    finish_local,
    local_component,
    validate_local,
    validate_upload,
)
from slam.uncertainty import PoseGraph


def buffer_reduce(graph: PoseGraph, chain: Sequence[int], keep: set[int],
                  done: Callable[[list[int]], bool]) -> list[int]:
    """Drop from the temporal `chain` (oldest first) until `done(kept)`; ids in `keep` are
    never dropped. Returns the kept chain (temporal order)."""
    seq = list(chain)
    W = graph.weight_matrix(seq)
    pos = np.arange(len(seq))                 # indices into W of the current sequence
    removable = np.array([kf not in keep for kf in seq])
    while not done([seq[i] for i in pos]) and removable[pos].any():
        L = pos.size
        e = W[pos[:-1], pos[1:]] if L > 1 else np.zeros(0)     # adjacent weights
        big = np.inf
        pref = np.minimum.accumulate(np.concatenate([[big], e]))          # pref[i]=min e[:i]
        suf = np.minimum.accumulate(np.concatenate([e, [big]])[::-1])[::-1]  # suf[i]=min e[i:]
        idx = np.arange(L)
        left = pref[np.maximum(idx - 1, 0)]                 # min e[: p-1]
        right = suf[np.minimum(idx + 1, L - 1)]             # min e[p+1 :]
        bridge = np.full(L, big)
        if L > 2:
            bridge[1:-1] = W[pos[:-2], pos[2:]]
        rest = np.minimum(left, right)
        rest[0] = suf[1] if L > 1 else big                  # dropping the first keyframe
        rest[-1] = pref[L - 2] if L > 1 else big            # dropping the last keyframe
        quality = np.minimum(rest, bridge)
        quality = np.where(removable[pos], quality, -big)
        bridge_tie = np.where(np.isfinite(bridge), bridge, 0.0)
        best = np.lexsort((idx, -bridge_tie, -quality))[0]   # max quality, max bridge, oldest
        pos = np.delete(pos, best)
    return [seq[i] for i in pos]


class Policy:
    """ORBBuf-style buffer selection."""

    name = "orbbuf"

    def __init__(self, cfg: Any) -> None:
        del cfg

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        comp = local_component(graph, new_kf, cands, pool)
        chain = sorted([new_kf, *comp], key=graph.order)
        kept = buffer_reduce(graph, chain, {new_kf}, lambda s: len(s) <= l_loc + 1)
        k_loc = [kf for kf in kept if kf != new_kf]
        local = [new_kf, *k_loc]
        if not pool:
            fixed = covisible_fixed(graph, local, None, l_f)
            return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3)
        fixed = covisible_fixed(graph, local, pool, l_f)
        return finish_local(graph, new_kf, k_loc, fixed, "covisible-weight")

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, edge = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        cset = set(cands)
        chain = sorted([*edge, *cands], key=graph.order)

        def fits(kept: list[int]) -> bool:
            return sum(sizes[k] for k in kept if k in cset) <= budget_bytes

        kept = buffer_reduce(graph, chain, set(edge), fits)
        return [k for k in kept if k in cset]
