"""Alg. 2 (top-h greedy with Alg. 3 reuse), its budgeted form (Problem 2) and the lazy greedy
for anchors (Problem 4). Pure numpy on dense weight matrices over a small universe.

Universe: indices 0..U-1 = `n_base` always-free nodes followed by the candidates. `W` (U, U)
holds edge weights, `wa` (U,) the total weight of each node to the anchor set. A state Λ is a
set of chosen candidates; its matrix is Ĩ(base ∪ Λ) (graph induced on base ∪ Λ ∪ anchors).

Budgeted form (unequal sizes): each step ranks (Λ, n) pairs by marginal gain per byte among the
candidates that still fit; the beam keeps the top-h distinct sets; at the end the best state by
objective is compared with the best feasible single keyframe and the better one is returned.
For a monotone submodular objective this cost-benefit greedy + best-single check is the
(1 − 1/e)/2 guarantee of Khuller et al. / Leskovec et al. (CELF); with equal sizes it is exactly
Alg. 2 with l_loc = D/d.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from slam.selection.reuse import (
    approx_gains,
    direct_gains,
    exact_gains,
    grow_inverse,
    logdet_or_ninf,
    reduced_from_weights,
)

ReuseMode = Literal["exact", "approx", "off"]


@dataclass
class _State:
    free: np.ndarray            # universe indices: base then chosen (matrix order)
    chosen: tuple[int, ...]     # chosen candidate universe indices, in selection order
    B: np.ndarray               # Ĩ(free)⁻¹
    logdet: float
    cost: float = 0.0


@dataclass
class GrowResult:
    chosen: list[int]           # universe indices of the chosen candidates (selection order)
    logdet: float               # log det Ĩ(base ∪ chosen)
    logdet_base: float
    stats: dict = field(default_factory=dict)


def _gains(mode: ReuseMode, W: np.ndarray, wa: np.ndarray, states: list[_State],
           st: np.ndarray, cand: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    if mode == "off":
        return direct_gains(W, wa, [s.free for s in states], [s.logdet for s in states],
                            st, cand)
    Bs = np.stack([s.B for s in states])
    fn = exact_gains if mode == "exact" else approx_gains
    return fn(Bs, st, a, w)


SMALL_M = 48   # free-set size up to which child inverses are recomputed in one batched call


def _child_inverses(W: np.ndarray, wa: np.ndarray, parents: list[_State],
                    frees: np.ndarray, a: np.ndarray, w: np.ndarray) -> list[np.ndarray]:
    """Ĩ(free)⁻¹ of each child (frees (h, m+1)). Small m: one batched inverse of the freshly
    built matrices (exact, no drift); large m: Woodbury + bordering from the parent's B."""
    if frees.shape[1] <= SMALL_M:
        Wb = W[frees[:, :, None], frees[:, None, :]]
        M = -Wb
        d = np.arange(frees.shape[1])
        M[:, d, d] = Wb.sum(axis=2) + wa[frees]
        return list(np.linalg.inv(M))
    return [grow_inverse(p.B, a[i], float(w[i])) for i, p in enumerate(parents)]


def grow(W: np.ndarray, wa: np.ndarray, n_base: int, *, max_add: int | None = None,
         costs: np.ndarray | None = None, budget: float | None = None, H: int = 5,
         l_thr: int = 30, mode: ReuseMode = "exact") -> GrowResult:
    """Top-h greedy growth (Alg. 2) from the base set, adding up to `max_add` candidates
    and/or keeping Σ costs ≤ budget. `costs` is indexed by universe index (only candidate
    entries are used). Returns the best state found."""
    U = W.shape[0]
    base = np.arange(n_base)
    cand_all = np.arange(n_base, U)
    C = cand_all.size
    budgeted = costs is not None
    if budgeted and budget is None:
        raise ValueError("grow: costs given without a budget")
    A0 = reduced_from_weights(W, wa, base)
    ld0 = logdet_or_ninf(A0)
    if not np.isfinite(ld0):
        raise ValueError("grow: base set is not connected to the anchors")
    B0 = np.linalg.inv(A0) if n_base else np.zeros((0, 0))
    active = [_State(base, (), B0, ld0)]
    finished: list[_State] = []
    best_single: tuple[float, int] | None = None
    n_evals = 0
    has_edge = (W[:, n_base:] > 0).any(axis=0) | (wa[n_base:] > 0)   # per candidate
    while active:
        n_chosen = len(active[0].chosen)
        if (max_add is not None and n_chosen >= max_add) or C == 0:
            finished += active
            break
        h = H if n_chosen <= l_thr else 1
        nA = len(active)
        F = np.stack([s.free for s in active])                       # (A, m)
        st = np.repeat(np.arange(nA), C)
        cand = np.tile(cand_all, nA)
        in_state = np.zeros((nA, U), dtype=bool)
        in_state[np.arange(nA)[:, None], F] = True
        ok = ~in_state[st, cand] & has_edge[cand - n_base]
        if budgeted:
            room = budget - np.array([s.cost for s in active])
            ok &= costs[cand] <= room[st] + 1e-9
        st, cand = st[ok], cand[ok]
        a = W[cand[:, None], F[st]]
        w = wa[cand]
        ok = (w > 0) | (a > 0).any(axis=1)
        if not ok.all():
            st, cand, a, w = st[ok], cand[ok], a[ok], w[ok]
        if st.size == 0:
            finished += active
            break
        gains = _gains(mode, W, wa, active, st, cand, a, w)
        n_evals += gains.size
        key = gains / costs[cand] if budgeted else gains
        if budgeted and n_chosen == 0:
            g_ex = gains if mode != "approx" else _gains("exact", W, wa, active, st, cand,
                                                         a, w)
            i = int(np.argmax(g_ex))
            best_single = (active[0].logdet + float(g_ex[i]), int(cand[i]))
        order = np.argsort(-key, kind="stable")
        picked: list[int] = []
        seen: set[frozenset[int]] = set()
        for i in order.tolist():
            if len(picked) >= h or not np.isfinite(key[i]):
                break
            members = frozenset((*active[st[i]].chosen, int(cand[i])))
            if members not in seen:
                seen.add(members)
                picked.append(i)
        if not picked:
            finished += active
            break
        pk = np.array(picked)
        g = gains[pk]
        if mode == "approx":   # the approximation only ranks; states keep exact values
            g = exact_gains(np.stack([active[j].B for j in st[pk]]), np.arange(pk.size),
                            a[pk], w[pk])
        parents = [active[j] for j in st[pk].tolist()]
        frees = np.column_stack([F[st[pk]], cand[pk]])
        invs = _child_inverses(W, wa, parents, frees, a[pk], w[pk])
        extended = set(st[pk].tolist())
        if budgeted:   # every reached feasible set is a valid answer
            finished += [s for j, s in enumerate(active) if j not in extended]
        active = [
            _State(free=frees[c], chosen=(*p.chosen, int(cand[i])), B=invs[c],
                   logdet=p.logdet + float(g[c]),
                   cost=p.cost + (float(costs[cand[i]]) if budgeted else 0.0))
            for c, (i, p) in enumerate(zip(picked, parents, strict=True))]
    pool = finished or active
    best = max(pool, key=lambda s: s.logdet)
    chosen, ld = list(best.chosen), best.logdet
    if best_single is not None and best_single[0] > ld:
        chosen, ld = [best_single[1]], best_single[0]
    return GrowResult(chosen=chosen, logdet=ld, logdet_base=ld0,
                      stats={"n_evals": n_evals, "reuse": mode})


def lazy_greedy_anchors(A: np.ndarray, Wfp: np.ndarray, l_f: int
                        ) -> tuple[list[int], float, dict]:
    """Problem 4: choose ≤ l_f pool anchors maximising log det(A + Σ_f diag(Wfp[:, f])).

    A: (m, m) Ĩ(K_loc ∪ {k}) with k anchored; Wfp: (m, P) weights from the free nodes to each
    pool anchor. The objective is monotone submodular (Lemma 5), so lazy evaluation is exact
    w.r.t. plain greedy. Anchors with no positive gain are never chosen.
    Returns (pool indices in order chosen, total gain, stats)."""
    m, P = Wfp.shape
    if l_f <= 0 or P == 0 or m == 0:
        return [], 0.0, {"n_evals": 0}
    B = np.linalg.inv(A)
    # initial gains log det(I + D^½ B D^½), batched over the pool
    a = Wfp.T                                              # (P, m)
    g0 = _logdet_M(B, a)
    n_evals = P
    heap = [(-g, f) for f, g in enumerate(g0.tolist()) if g > 1e-12]
    heapq.heapify(heap)
    A_cur = A.copy()
    ld_cur = logdet_or_ninf(A_cur)
    chosen: list[int] = []
    total = 0.0
    stale: dict[int, bool] = {}
    while heap and len(chosen) < l_f:
        neg, f = heapq.heappop(heap)
        if stale.get(f, False):
            cand = A_cur.copy()
            cand[np.diag_indices(m)] += Wfp[:, f]
            g = logdet_or_ninf(cand) - ld_cur
            n_evals += 1
            stale[f] = False
            if g <= 1e-12:
                continue
            if heap and g < -heap[0][0]:
                heapq.heappush(heap, (-g, f))
                continue
            neg = -g
        gain = -neg
        chosen.append(f)
        total += gain
        A_cur[np.diag_indices(m)] += Wfp[:, f]
        ld_cur = logdet_or_ninf(A_cur)
        for _, other in heap:
            stale[other] = True
    return chosen, total, {"n_evals": n_evals}


def _logdet_M(B: np.ndarray, a: np.ndarray) -> np.ndarray:
    """log det(I + diag(√a) B diag(√a)) for each row of a (N, m), support-restricted."""
    nz = a > 0
    s = int(nz.sum(axis=1).max()) if a.size else 0
    if s == 0:
        return np.zeros(a.shape[0])
    order = np.argsort(~nz, axis=1, kind="stable")[:, :s]
    r = np.sqrt(np.take_along_axis(a, order, axis=1))
    M = r[:, :, None] * B[order[:, :, None], order[:, None, :]] * r[:, None, :]
    idx = np.arange(s)
    M[:, idx, idx] += 1.0
    L = np.linalg.cholesky(M)
    return 2.0 * np.log(L[:, idx, idx]).sum(axis=1)
