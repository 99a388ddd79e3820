"""Alg. 2 (top-h greedy with Alg. 3 reuse), its budgeted form (Problem 2) and the lazy greedy
for anchors (Problem 4). Pure numpy on dense weight matrices over a small universe.

Universe: indices 0..U-1 = `n_base` always-free nodes followed by the candidates. `W` (U, U)
holds edge weights, `wa` (U,) the total weight of each node to the anchor set. A state Λ is a
set of chosen candidates; its matrix is Ĩ(base ∪ Λ) (graph induced on base ∪ Λ ∪ anchors).

Beam width: h = H while the free set (base ∪ Λ) has at most l_thr keyframes, else 1 (Alg. 2,
line 3). In Problem 2 the existing global map is part of Λ's base (Lemma 4: a large base makes
the objective nearly submodular), so a large K_g,edge runs the plain greedy.

Budgeted form (unequal sizes): each step ranks (Λ, n) pairs by marginal gain per byte among the
candidates that still fit; the beam keeps the top-h distinct sets; at the end the best state by
objective is compared with the best feasible single keyframe and the better one is returned.
For a monotone submodular objective this cost-benefit greedy + best-single check is the
(1 − 1/e)/2 guarantee of Khuller et al. / Leskovec et al. (CELF); with equal sizes it is exactly
Alg. 2 with l_loc = D/d.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from slam.selection import anchor_kernels, kernels
from slam.selection.reuse import (
    approx_gains,
    batched_direct_gains,
    chol_batched,
    direct_gains,
    exact_gains,
    grow_inverse,
    grow_inverse_batched,
    inv_batched,
    logdet_or_ninf,
    reduced_from_weights,
)

ReuseMode = Literal["exact", "approx", "off"]
Engine = Literal["auto", "numba", "numpy"]


@dataclass
class _Beam:
    """The h states of one step, stacked (all have the same free-set size m)."""

    F: np.ndarray               # (h, m) universe indices: base then chosen (matrix order)
    Bs: np.ndarray              # (h, m, m) Ĩ(free)⁻¹
    lds: np.ndarray             # (h,) log det Ĩ(free)
    costs: np.ndarray           # (h,) bytes used
    masks: np.ndarray           # (h, C) candidate not chosen and adjacent to free ∪ anchors
    chosen: list[tuple[int, ...]]


@dataclass
class GrowResult:
    chosen: list[int]           # universe indices of the chosen candidates (selection order)
    logdet: float               # log det Ĩ(base ∪ chosen)
    logdet_base: float
    stats: dict = field(default_factory=dict)


def _gains(mode: str, W: np.ndarray, wa: np.ndarray, beam: _Beam,
           st: np.ndarray, cand: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    if mode == "off":
        return direct_gains(W, wa, list(beam.F), beam.lds.tolist(), st, cand)
    if mode == "batched-direct":      # benchmark reference only
        return batched_direct_gains(W, wa, beam.F, beam.lds, st, cand)
    fn = exact_gains if mode == "exact" else approx_gains
    return fn(beam.Bs, st, a, w)


SMALL_M = 48   # free-set size up to which child inverses may be recomputed in one batched call
WOODBURY_MIN_M = 12     # from this size the batched Woodbury update (O(m²s)) is used instead
WOODBURY_BATCHED = False   # measured: no gain over the batched inverse at m ≤ 48 here


def _child_inverses(W: np.ndarray, wa: np.ndarray, parent_Bs: np.ndarray,
                    frees: np.ndarray, a: np.ndarray, w: np.ndarray, rebuild: bool = True
                    ) -> np.ndarray:
    """Ĩ(free)⁻¹ of each child (frees (h, m+1)). Small m: one batched inverse of the freshly
    built matrices (exact, no drift); large m (or `rebuild` False): Woodbury + bordering from
    the parent's B."""
    if rebuild and frees.shape[1] <= SMALL_M and (frees.shape[1] <= WOODBURY_MIN_M
                                                  or not WOODBURY_BATCHED):
        U = W.shape[0]
        Wb = W.ravel().take((frees * U)[:, :, None] + frees[:, None, :])
        M = np.negative(Wb, out=Wb)
        d = np.arange(frees.shape[1])
        M[:, d, d] = wa[frees] - M.sum(axis=2)
        return inv_batched(M)
    if WOODBURY_BATCHED:
        return grow_inverse_batched(parent_Bs, a, w)
    return np.stack([grow_inverse(B, a[i], float(w[i])) for i, B in enumerate(parent_Bs)])


def grow(W: np.ndarray, wa: np.ndarray, n_base: int, *, max_add: int | None = None,
         costs: np.ndarray | None = None, budget: float | None = None, H: int = 5,
         l_thr: int = 30, mode: ReuseMode = "exact", check: bool = False,
         base_matrix: np.ndarray | None = None, logdet_offset: float = 0.0,
         beam_base_size: int | None = None, engine: Engine = "auto") -> GrowResult:
    """Top-h greedy growth (Alg. 2) from the base set, adding up to `max_add` candidates
    and/or keeping Σ costs ≤ budget. `costs` is indexed by universe index (only candidate
    entries are used). Returns the best state found. `check` (benchmarks/tests) evaluates every
    step with all three forms and records the largest |exact − direct| and |approx − direct|
    in stats.

    `base_matrix` replaces the base block Ĩ(base) (e.g. a Schur complement onto the base nodes
    that touch candidates, with `logdet_offset` the log det of the eliminated block, so the
    reported log det is still that of the full matrix); `beam_base_size` is the base size used
    by the l_thr rule (default n_base). Not combinable with mode "off". Mode "batched-direct"
    (benchmark reference) builds and factors every Ĩ(Λ ∪ {n}) in one batched call.

    `engine`: "numba" runs modes "exact" and "off" in the compiled beam of kernels.py (same
    beam for both, so their ratio measures Alg. 3); "numpy" this module's vectorised path;
    "auto" the compiled one when numba is importable and the mode/`check` allow it."""
    U = W.shape[0]
    C = U - n_base
    budgeted = costs is not None
    if budgeted and budget is None:
        raise ValueError("grow: costs given without a budget")
    if base_matrix is not None and (mode == "off" or check):
        raise ValueError("grow: base_matrix cannot be used with direct evaluation")
    base = np.arange(n_base)
    A0 = reduced_from_weights(W, wa, base) if base_matrix is None else base_matrix
    ld0 = logdet_or_ninf(A0) + logdet_offset
    nb_beam = n_base if beam_base_size is None else beam_base_size
    if not np.isfinite(ld0):
        raise ValueError("grow: base set is not connected to the anchors")
    # compiled beam (kernels.py): modes exact/off; with `check`, engine "numba" runs the
    # compiled CHECK mode (reuse drives the beam, every pair also factored directly)
    compiled = mode in ("exact", "off") and (not check or (engine == "numba"
                                                           and mode == "exact"))
    if engine == "numba" and not (compiled and kernels.AVAILABLE):
        raise ValueError(f"grow: engine 'numba' needs numba and mode exact|off "
                         f"(numba available: {kernels.AVAILABLE}, mode {mode!r})")
    if compiled and engine != "numpy" and kernels.AVAILABLE:
        kmode = (kernels.MODE_CHECK if check else kernels.MODE_REUSE if mode == "exact"
                 else kernels.MODE_DIRECT)
        B0 = np.linalg.inv(A0) if (n_base and kmode != kernels.MODE_DIRECT) else np.zeros((0, 0))
        chosen_k, ld_k, ne, err = kernels.run(
            W, wa, n_base, B0, ld0, max_add=max_add, costs=costs if budgeted else None,
            budget=budget, H=H, l_thr=l_thr, nb_beam=nb_beam, mode=kmode)
        kstats: dict = {"n_evals": ne, "reuse": mode, "engine": "numba"}
        if check:
            kstats["max_abs_err_exact"] = err
        return GrowResult(chosen=chosen_k, logdet=ld_k, logdet_base=ld0, stats=kstats)
    Wc = W[:, n_base:] > 0                                   # (U, C) adjacency to candidates
    mask0 = (wa[n_base:] > 0) | Wc[:n_base].any(axis=0)
    beam = _Beam(F=base[None, :], Bs=np.linalg.inv(A0)[None] if n_base else np.zeros((1, 0, 0)),
                 lds=np.array([ld0]), costs=np.zeros(1), masks=mask0[None, :], chosen=[()])
    finished: list[tuple[float, tuple[int, ...]]] = []
    best_single: tuple[float, int] | None = None
    n_evals = 0
    err_exact = err_approx = 0.0
    cost_c = costs[n_base:] if budgeted else None
    while True:
        n_chosen = len(beam.chosen[0])
        if (max_add is not None and n_chosen >= max_add) or C == 0:
            break
        h = H if nb_beam + n_chosen <= l_thr else 1   # |Λ| counts the base (Problem 2)
        ok = beam.masks
        if budgeted:
            ok = ok & (cost_c[None, :] <= (budget - beam.costs)[:, None] + 1e-9)
        st, cc = np.nonzero(ok)
        if st.size == 0:
            break
        cand = cc + n_base
        a = W.ravel().take((cand * U)[:, None] + beam.F[st])
        w = wa[cand]
        gains = _gains(mode, W, wa, beam, st, cand, a, w)
        n_evals += gains.size
        if check:
            di = _gains("off", W, wa, beam, st, cand, a, w)
            fin_d = np.isfinite(di)
            for m_ in ("exact", "approx"):
                got = _gains(m_, W, wa, beam, st, cand, a, w)
                fin = fin_d & np.isfinite(got)
                e = float(np.abs(got[fin] - di[fin]).max()) if fin.any() else 0.0
                if m_ == "exact":
                    err_exact = max(err_exact, e if (fin == fin_d).all() else np.inf)
                else:
                    err_approx = max(err_approx, e)
        key = gains / cost_c[cc] if budgeted else gains
        if budgeted and n_chosen == 0:
            g_ex = gains if mode != "approx" else _gains("exact", W, wa, beam, st, cand, a, w)
            i = int(np.argmax(g_ex))
            best_single = (float(beam.lds[0] + g_ex[i]), int(cand[i]))
        # ties (symmetric graphs) must not be broken by rounding noise: rank on keys rounded
        # to 1e-9, equal keys keep the (state, candidate) order — identical for every mode
        order = np.argsort(-np.round(key, 9), kind="stable")
        picked: list[int] = []
        seen: set[frozenset[int]] = set()
        for i in order[: h * 8].tolist() if h == 1 else order.tolist():
            if len(picked) >= h or not np.isfinite(key[i]):
                break
            members = frozenset((*beam.chosen[st[i]], int(cand[i])))
            if members not in seen:
                seen.add(members)
                picked.append(i)
        if not picked:
            break
        pk = np.array(picked)
        par = st[pk]
        g = gains[pk]
        if mode == "approx":   # the approximation only ranks; states keep exact values
            g = exact_gains(beam.Bs[par], np.arange(pk.size), a[pk], w[pk])
        if budgeted:           # every reached feasible set is a valid answer
            done = np.setdiff1d(np.arange(len(beam.chosen)), par)
            finished += [(float(beam.lds[j]), beam.chosen[j]) for j in done.tolist()]
        frees = np.column_stack([beam.F[par], cand[pk]])
        last = max_add is not None and n_chosen + 1 >= max_add   # children are final
        masks = beam.masks[par] | Wc[cand[pk]]
        masks[np.arange(pk.size), cc[pk]] = False
        masks[np.arange(pk.size)[:, None], frees[:, n_base:] - n_base] = False
        Bs = (np.zeros((pk.size, 0, 0))
              if last or (mode in ("off", "batched-direct") and not check)
              else _child_inverses(W, wa, beam.Bs[par], frees, a[pk], w[pk],
                                   rebuild=base_matrix is None))
        beam = _Beam(F=frees, Bs=Bs,
                     lds=beam.lds[par] + g,
                     costs=beam.costs[par] + (cost_c[cc[pk]] if budgeted else 0.0),
                     masks=masks,
                     chosen=[(*beam.chosen[j], int(cand[i]))
                             for j, i in zip(par.tolist(), picked, strict=True)])
    finished += [(float(ld), ch) for ld, ch in zip(beam.lds, beam.chosen, strict=True)]
    ld, ch = max(finished, key=lambda t: t[0])
    chosen = list(ch)
    if best_single is not None and best_single[0] > ld:
        chosen, ld = [best_single[1]], best_single[0]
    stats: dict = {"n_evals": n_evals, "reuse": mode, "engine": "numpy"}
    if check:
        stats.update(max_abs_err_exact=err_exact, max_abs_err_approx=err_approx)
    return GrowResult(chosen=chosen, logdet=ld, logdet_base=ld0, stats=stats)


def lazy_greedy_anchors(A: np.ndarray, Wfp: np.ndarray, l_f: int, batch: int = 32,
                        engine: Engine = "auto") -> tuple[list[int], float, dict]:
    """Problem 4: choose ≤ l_f pool anchors maximising log det(A + Σ_f diag(Wfp[:, f])).

    A: (m, m) Ĩ(K_loc ∪ {k}) with k anchored; Wfp: (m, P) weights from the free nodes to each
    pool anchor. The objective is monotone submodular (Lemma 5), so lazy evaluation (stale
    gains are upper bounds; the top is accepted once it is fresh) returns exactly the plain
    greedy's choice. Stale entries are re-evaluated `batch` at a time in one vectorised call
    (numpy engine) or one at a time (compiled engine, anchor_kernels.lazy_anchors). Anchors with no
    positive gain are never chosen. Returns (pool indices in the order chosen, total gain,
    stats)."""
    if engine == "numba" or (engine == "auto" and kernels.AVAILABLE):
        return anchor_kernels.lazy_anchors(A, Wfp, l_f)
    m, P = Wfp.shape
    if l_f <= 0 or P == 0 or m == 0:
        return [], 0.0, {"n_evals": 0}
    a = np.ascontiguousarray(Wfp.T)                        # (P, m)
    A_cur = A.copy()
    B = np.linalg.inv(A_cur)
    ub = _logdet_M(B, a)                                   # gains w.r.t. the empty set
    n_evals = P
    fresh = np.ones(P, dtype=bool)
    alive = ub > 1e-12
    chosen: list[int] = []
    total = 0.0
    while len(chosen) < l_f and alive.any():
        order = np.flatnonzero(alive)[np.argsort(-ub[alive], kind="stable")]
        top = int(order[0])
        if fresh[top]:
            chosen.append(top)
            total += float(ub[top])
            alive[top] = False
            A_cur[np.diag_indices(m)] += Wfp[:, top]
            B = inv_batched(A_cur[None])[0]
            fresh[:] = False
            continue
        stale = order[~fresh[order]][:batch]
        ub[stale] = _logdet_M(B, a[stale])
        fresh[stale] = True
        n_evals += stale.size
        alive &= ub > 1e-12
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
    L = chol_batched(M)
    return 2.0 * np.log(L[:, idx, idx]).sum(axis=1)
