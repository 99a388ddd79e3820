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

import itertools
import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np

from slam.selection.reuse import boundary_schur, logdets_or_ninf
from slam.uncertainty import PoseGraph

CHUNK = 4096                        # combinations per block at most
CHUNK_ENTRIES = 2_000_000           # matrix entries per block of subsets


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


def combination_blocks(it: Iterator[tuple[int, ...]], n: int, dim: int | None = None
                       ) -> Iterator[np.ndarray]:
    """Blocks of combinations as (b, n) arrays; b keeps b·dim² matrix entries ≤ ~2M."""
    size = CHUNK if dim is None else max(16, min(CHUNK, CHUNK_ENTRIES // max(1, dim * dim)))
    while True:
        block = list(itertools.islice(it, size))
        if not block:
            return
        yield np.array(block, dtype=int).reshape(len(block), n)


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
    return logdets_or_ninf(M)


def exhaustive_upload(graph: PoseGraph, gauge: int, base: list[int], pool: list[int],
                      sizes: Mapping[int, int], room: float) -> list[int]:
    """The feasible subset of `pool` (Σ sizes ≤ room bytes) maximising log det Ĩ_glob over
    base ∪ subset, anchored on `gauge` (enumerates all 2^|pool| subsets)."""
    universe = base + pool
    W = graph.weight_matrix(universe)
    wa = graph.weight_to_set(universe, [gauge])
    nb, p = len(base), len(pool)
    bnd, S, _ = boundary_schur(W, wa, (W[:nb, nb:] > 0).any(axis=1))
    Wbp = W[np.ix_(bnd, nb + np.arange(p))]
    Wpp, wap = W[nb:, nb:], wa[nb:]
    cost = np.array([float(sizes[c]) for c in pool])
    best_ld, best = -math.inf, np.zeros(0, int)
    for r in range(p + 1):
        for block in combination_blocks(itertools.combinations(range(p), r), r, bnd.size + r):
            block = block[cost[block].sum(axis=1) <= room + 1e-9]
            if not len(block):
                continue
            lds = subset_logdets(S, Wbp, Wpp, wap, block)
            i = int(np.argmax(lds))
            if lds[i] > best_ld:
                best_ld, best = float(lds[i]), block[i]
    return [pool[i] for i in best]
