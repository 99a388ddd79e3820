"""BruteForce for Problem 2 (upload): every subset of the candidates nearest the edge's map.

Every subset K' of the searched candidates with d(K') ≤ budget is scored by log det
Ĩ_glob(K_g,edge ∪ K') (gauge and map as `adaptslam.upload_problem` sets them up); the best wins
(first strict maximum, subsets by size, then lexicographically). When the candidates have more
than `max_subsets` subsets, the search covers the m = ⌊log2 max_subsets⌋ candidates nearest the
map (hop distance from the on-edge keyframes in the graph on map ∪ candidates, then larger
weight to the map, then oldest first); the others stay candidates for the next window — as
Problem 1's search covers the keyframes nearest k (bruteforce.py). It is exact on the searched
set. An unrestricted search over every candidate (2^60 subsets for Fig. 4's backlog) refused in
every window and left the baseline's edge map with 6–11 % of the keyframes (session 11).

On-edge keyframes that touch no searched candidate are eliminated once by a Schur complement
(exact: their rows of Ĩ do not change with K'), so a subset costs a Cholesky of (map boundary
+ |K'|) rows instead of (on-edge keyframes + |K'|).
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np

from slam.selection.reuse import reduced_from_weights
from slam.uncertainty import PoseGraph

CHUNK_ENTRIES = 2_000_000           # matrix entries per batch of subsets


def hop_distances(graph: PoseGraph, sources: Sequence[int], allowed: set[int]
                  ) -> dict[int, int]:
    """Breadth-first hop distance from `sources` in the graph induced on `allowed`."""
    hops = dict.fromkeys(sources, 0)
    frontier = list(sources)
    while frontier:
        nxt = []
        for a in frontier:
            for b in graph.neighbors(a):
                if b in allowed and b not in hops:
                    hops[b] = hops[a] + 1
                    nxt.append(b)
        frontier = nxt
    return hops


def nearest_to_map(graph: PoseGraph, map_ids: Sequence[int], pool: Sequence[int]) -> list[int]:
    """`pool` ordered by hop distance from `map_ids` in the graph on map ∪ pool, then by
    larger total edge weight to the map, then oldest first."""
    allowed = set(map_ids) | set(pool)
    on_map = set(map_ids)
    hops = hop_distances(graph, map_ids, allowed)
    w_map = {c: sum(w for b, w in graph.neighbors(c).items() if b in on_map) for c in pool}
    return sorted(pool, key=lambda c: (hops.get(c, len(allowed)), -w_map[c], graph.order(c)))


def _logdets(M: np.ndarray) -> np.ndarray:
    """Cholesky log det of a stack (N, n, n); −inf where not positive definite."""
    N, n = M.shape[0], M.shape[1]
    if n == 0:
        return np.zeros(N)
    d = np.arange(n)
    try:
        return 2.0 * np.log(np.linalg.cholesky(M)[:, d, d]).sum(axis=1)
    except np.linalg.LinAlgError:
        out = np.full(N, -np.inf)
        for i in range(N):
            with contextlib.suppress(np.linalg.LinAlgError):
                out[i] = 2.0 * np.log(np.diagonal(np.linalg.cholesky(M[i]))).sum()
        return out


def subset_logdets(S: np.ndarray, Wbp: np.ndarray, Wpp: np.ndarray, wap: np.ndarray,
                   block: np.ndarray) -> np.ndarray:
    """log det of Ĩ on (map boundary ∪ T) for every row T of `block` (N, r) (pool indices),
    the boundary's block being its Schur complement S (nb, nb); Wbp (nb, p) boundary–pool and
    Wpp (p, p) pool–pool weights, wap (p,) pool–gauge weights. Up to a constant offset."""
    N, r = block.shape
    nb = S.shape[0]
    M = np.zeros((N, nb + r, nb + r))
    M[:, :nb, :nb] = S
    if r:
        Wbt = np.transpose(Wbp[:, block], (1, 0, 2))           # (N, nb, r)
        Wtt = Wpp[block[:, :, None], block[:, None, :]]         # (N, r, r)
        b, e = np.arange(nb), np.arange(r)
        M[:, b, b] += Wbt.sum(axis=2)
        M[:, :nb, nb:] = -Wbt
        M[:, nb:, :nb] = -np.transpose(Wbt, (0, 2, 1))
        M[:, nb:, nb:] = -Wtt
        M[:, nb + e, nb + e] = Wtt.sum(axis=2) + Wbt.sum(axis=1) + wap[block]
    return _logdets(M)


def exhaustive_upload(graph: PoseGraph, gauge: int, base: list[int], pool: list[int],
                      sizes: Mapping[int, int], room: float) -> list[int]:
    """The feasible subset of `pool` (Σ sizes ≤ room bytes) maximising log det Ĩ_glob over
    base ∪ subset, anchored on `gauge` (enumerates all 2^|pool| subsets)."""
    universe = base + pool
    W = graph.weight_matrix(universe)
    wa = graph.weight_to_set(universe, [gauge])
    nb, p = len(base), len(pool)
    A = reduced_from_weights(W, wa, np.arange(nb))
    touch = (W[:nb, nb:] > 0).any(axis=1)
    bnd, inner = np.flatnonzero(touch), np.flatnonzero(~touch)
    S = A[np.ix_(bnd, bnd)]
    if inner.size:
        Aib = A[np.ix_(inner, bnd)]
        S = S - Aib.T @ np.linalg.solve(A[np.ix_(inner, inner)], Aib)
    Wbp = W[np.ix_(bnd, nb + np.arange(p))]
    Wpp, wap = W[nb:, nb:], wa[nb:]
    cost = np.array([float(sizes[c]) for c in pool])
    best_ld, best = -math.inf, np.zeros(0, int)
    for r in range(p + 1):
        per = max(16, CHUNK_ENTRIES // max(1, (bnd.size + r) ** 2))
        it = itertools.combinations(range(p), r)
        while block_list := list(itertools.islice(it, per)):
            block = np.array(block_list, dtype=int).reshape(len(block_list), r)
            block = block[cost[block].sum(axis=1) <= room + 1e-9]
            if not len(block):
                continue
            lds = subset_logdets(S, Wbp, Wpp, wap, block)
            i = int(np.argmax(lds))
            if lds[i] > best_ld:
                best_ld, best = float(lds[i]), block[i]
    return [pool[i] for i in best]
