"""BruteForce baseline (paper §VIII): exhaustive search for Problems 1 and 2.

Local (Problem 1, K_loc and K_fixed jointly): every K_loc with |K_loc| ≤ l_loc among the n
candidates of the component of k (base.local_component), and for each every K_fixed of size
min(l_f, #adjacent anchors) among the anchor-pool keyframes adjacent to that K_loc. Adding an
anchor never lowers log det (it adds a PSD diagonal), so only maximal K_fixed are enumerated.
K_loc sizes below min(l_loc, n) are enumerated too: a smaller K_loc can win when the remaining
candidates only reach k through anchors that are not chosen. Empty anchor pool → Problem 3
exhaustively (then only |K_loc| = min(l_loc, n): with weights ≥ 1 adding a keyframe adjacent
to K_loc ∪ {k} raises log det and a smaller connected set can always be extended), followed by
the ORB-SLAM3 covisible fixed rule (base.py).

Upload (Problem 2): every subset of the reachable candidates (see adaptslam.upload_problem),
the feasible one (Σ sizes ≤ budget) with the largest log det Ĩ_glob wins; above
`cfg.bruteforce_upload_max_subsets` subsets the search covers the candidates nearest the map
(bruteforce_upload.py; with `bruteforce_restrict = False` it refuses above the cap below).

Problem 1 searches the keyframes nearest k (candidates and anchors; hop distance in the pose
graph, then edge weight to k, then newest): the largest such set whose combination count
stays within `cfg.bruteforce_max_combinations`
(all of k's component when it fits; `stats` reports "component" and "searched"). With dense
covisibility the component holds every keyframe — C(150, 10) ≈ 1e15 subsets — which no
exhaustive search affords per keyframe; the paper's BruteForce (863 ms per keyframe, Table I)
cannot have searched more either. It is exact on the searched set. With
`cfg.bruteforce_restrict = False` (and for Problem 2) the search refuses (ValueError stating
the count) when the number of combinations exceeds `cfg.bruteforce_max_combinations` (for
Problem 1 the count is exact: each K_loc only enumerates the anchors adjacent to it).
Evaluation is batched: Cholesky of stacks of matrices; Problem 1's joint enumeration runs
compiled (bruteforce_kernel.bf_joint_block) when numba is importable, in the same order
(first strict maximum wins).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from slam.selection import bruteforce_kernel, kernels
from slam.selection.adaptslam import upload_problem
from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    LocalSelection,
    covisible_fixed,
    finish_local,
    local_component,
    upload_segments,
    validate_local,
    validate_upload,
)
from slam.selection.bruteforce_upload import (
    combination_blocks,
    exhaustive_upload,
    hop_distances,
    nearest_to_map,
)
from slam.selection.reuse import logdets_or_ninf
from slam.uncertainty import PoseGraph


class TooManyCombinationsError(ValueError):
    """The exhaustive search would exceed bruteforce_max_combinations."""


def batch_logdet(W: np.ndarray, wa: np.ndarray, idx: np.ndarray,
                 extra_diag: np.ndarray | None = None) -> np.ndarray:
    """log det of Ĩ over universe indices idx[i] (N, n) (+ extra_diag (N, n)); −inf if
    singular."""
    N, n = idx.shape
    if n == 0:
        return np.zeros(N)
    Wb = W[idx[:, :, None], idx[:, None, :]]
    M = -Wb
    d = np.arange(n)
    M[:, d, d] = Wb.sum(axis=2) + wa[idx] + (0.0 if extra_diag is None else extra_diag)
    return logdets_or_ninf(M)


def nearest_first(graph: PoseGraph, new_kf: int, comp: Sequence[int],
                  pool: Sequence[int]) -> list[int]:
    """comp ordered by hop distance from new_kf in the graph induced on comp ∪ pool ∪
    {new_kf}, then by larger edge weight to new_kf, then newest first."""
    allowed = set(comp) | set(pool) | {new_kf}
    hops = hop_distances(graph, [new_kf], allowed)
    w_k = graph.neighbors(new_kf)
    return sorted(comp, key=lambda c: (hops.get(c, len(allowed)), -w_k.get(c, 0.0),
                                       -graph.order(c)))


class Policy:
    """Exhaustive search with a combination cap (see module doc)."""

    name = "bruteforce"

    def __init__(self, cfg: Any) -> None:
        self.max_combinations = int(cfg.bruteforce_max_combinations)
        self.compiled = True      # Problem 1 enumeration compiled if numba is importable
        # Problem 1: search the candidates nearest k, as many as the cap allows (False:
        # the whole component or refuse)
        self.restrict = bool(getattr(cfg, "bruteforce_restrict", True))
        # Problem 2: subsets searched per window (restrict: the candidates nearest the map)
        self.max_upload_subsets = int(getattr(cfg, "bruteforce_upload_max_subsets", 4096))

    def _check(self, count: int, what: str) -> None:
        if count > self.max_combinations:
            raise TooManyCombinationsError(
                f"bruteforce: {what} needs {count} combinations, above "
                f"selection.bruteforce_max_combinations = {self.max_combinations}")

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        full = local_component(graph, new_kf, cands, pool if l_f > 0 else ())
        pool_set = set(pool)

        def search_set(size: int) -> tuple[list[int], list[int], int, int, bool, range | list,
                                           int]:
            """(K_loc candidates, adjacent anchors, n, nf, joint, sizes, count bound) of the
            `size` keyframes nearest k."""
            near = set(ranked[:size])
            comp = [c for c in full if c in near]
            rel = sorted({nb for c in comp for nb in graph.neighbors(c)
                          if nb in pool_set and nb in near}, key=graph.order)
            n = min(l_loc, len(comp))
            nf = min(l_f, len(rel))
            joint = bool(pool) and nf > 0
            sizes = range(n, -1, -1) if joint else [n]
            bound = sum(math.comb(len(comp), r) for r in sizes) * (
                math.comb(len(rel), nf) if joint else 1)
            return comp, rel, n, nf, joint, sizes, bound

        adjacent = {nb for c in full for nb in graph.neighbors(c) if nb in pool_set}
        ranked = nearest_first(graph, new_kf, [*full, *sorted(adjacent)], pool)
        size = len(ranked)
        if self.restrict and search_set(size)[-1] > self.max_combinations:
            lo, hi = 0, size              # largest prefix whose bound fits (monotone in size)
            while lo < hi:
                mid = (lo + hi + 1) // 2
                if search_set(mid)[-1] <= self.max_combinations:
                    lo = mid
                else:
                    hi = mid - 1
            size = lo
        comp, rel, n, nf, joint, sizes, _ = search_set(size)
        n_loc = sum(math.comb(len(comp), r) for r in sizes)
        n_fix = math.comb(len(rel), nf) if joint else 1
        W = graph.weight_matrix(comp)
        wa = graph.weight_to_set(comp, [new_kf])
        if joint:
            Wfr = graph.weight_block(comp, rel)
        if n_loc * n_fix > self.max_combinations and joint and n_loc <= self.max_combinations:
            # the bound assumes every K_loc touches all of `rel`; count exactly instead
            # (each K_loc only enumerates the anchors adjacent to it)
            adj_mask = Wfr > 0
            exact = 0
            for r in sizes:
                for block in combination_blocks(itertools.combinations(range(len(comp)), r), r):
                    na = adj_mask[block].any(axis=1).sum(axis=1) if r else np.zeros(1, int)
                    exact += sum(math.comb(int(a), min(l_f, int(a))) for a in na.tolist())
                    if exact > self.max_combinations:
                        break
            self._check(exact, f"Problem 1 (Σ over K_loc ⊆ C({len(comp)}, ≤{n}) of "
                               f"C(adjacent anchors, ≤{nf}))")
        else:
            self._check(n_loc * n_fix, f"Problem 1 (Σ_r≤{n} C({len(comp)},r) local × "
                                       f"C({len(rel)},{nf}) fixed)")
        best_ld, best_loc, best_fix = -np.inf, (), ()
        count = 0
        blocks = (b for r in sizes
                  for b in combination_blocks(itertools.combinations(range(len(comp)), r), r))
        for block in blocks:
            if not joint:
                lds = batch_logdet(W, wa, block)
                count += len(block)
                i = int(np.argmax(lds))
                if lds[i] > best_ld:
                    best_ld, best_loc, best_fix = float(lds[i]), tuple(block[i]), ()
                continue
            if kernels.AVAILABLE and self.compiled:
                ld_b, i_b, c_b, n_b = bruteforce_kernel.bf_joint_block(W, wa, Wfr, block, l_f)
                count += int(n_b)
                if i_b >= 0 and ld_b > best_ld:
                    best_ld, best_loc = float(ld_b), tuple(block[i_b].tolist())
                    best_fix = tuple(rel[j] for j in c_b.tolist() if j >= 0)
                continue
            for row in block:
                adj = [j for j in range(len(rel)) if Wfr[row, j].any()]
                k = min(l_f, len(adj))
                combos = np.array(list(itertools.combinations(adj, k)), dtype=int).reshape(
                    max(1, math.comb(len(adj), k)), k)
                extra = Wfr[row][:, combos].sum(axis=2).T          # (n_combos, n)
                lds_f = batch_logdet(W, wa, np.tile(row, (len(combos), 1)), extra)
                count += len(combos)
                i = int(np.argmax(lds_f))
                if lds_f[i] > best_ld:
                    best_ld = float(lds_f[i])
                    best_loc, best_fix = tuple(row), tuple(rel[j] for j in combos[i])
        k_loc = [comp[i] for i in best_loc]
        stats = {"n_combinations": count, "component": len(full), "searched": len(comp),
                 "searched_ids": list(comp), "searched_anchor_ids": list(rel)}
        if not pool:
            fixed = covisible_fixed(graph, [new_kf, *k_loc], None, l_f)
            return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3, stats)
        return finish_local(graph, new_kf, k_loc, list(best_fix), "bruteforce-joint", stats)

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, edge = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        left, chosen = float(budget_bytes), []
        for seg_cands, seg_edge in upload_segments(graph, cands, edge):   # as AdaptSLAM
            more = self._upload_segment(graph, seg_cands, seg_edge, sizes, left)
            chosen += more
            left -= sum(sizes[c] for c in more)
        return chosen

    def _upload_segment(self, graph: PoseGraph, cands: list[int], edge: list[int],
                        sizes: Mapping[int, int], budget: float) -> list[int]:
        """Problem 2 exactly on one map segment (bruteforce_upload.py; restricted to the
        candidates nearest the map above `max_upload_subsets`)."""
        gauge, prefix, base, pool, room = upload_problem(graph, cands, edge, sizes, budget)
        if gauge is None or not pool:
            return prefix
        if not self.restrict:                   # the whole pool or refuse
            self._check(2 ** len(pool), f"Problem 2 (2^{len(pool)} subsets)")
        elif 2 ** len(pool) > self.max_upload_subsets:
            m = max(1, int(math.log2(self.max_upload_subsets)))
            pool = nearest_to_map(graph, [gauge, *base], pool)[:m]
        return prefix + exhaustive_upload(graph, gauge, base, pool, sizes, room)
