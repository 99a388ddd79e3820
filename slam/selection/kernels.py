"""Compiled (numba) Alg. 2 beam search with Alg. 3 reuse, and its direct-recomputation twin.

Both modes run the SAME compiled beam (same candidate enumeration, ranking, tie rule and
bookkeeping); they differ only in how the gain log det Ĩ(Λ ∪ {n}) − log det Ĩ(Λ) of a
(state, candidate) pair is obtained, so their speed ratio measures Alg. 3, not the language:

- mode REUSE (Alg. 3, exact rank-s form of reuse.py): from the state's B = Ĩ(Λ)⁻¹, gather
  B_SS on the support S of the candidate's weights a (s = |S|), Cholesky of
  M = I + diag(√a_S) B_SS diag(√a_S) (s × s) and one triangular solve:
  gain = log det M + log(w + √a_Sᵀ M⁻¹ √a_S). O(s³) per candidate. A chosen child's inverse is
  obtained from the parent's by Woodbury on S and bordering, O(m²s) (reuse.grow_inverse).
- mode DIRECT: build Ĩ(Λ ∪ {n}) ((m+1) × (m+1)) from the weights and take its Cholesky
  log det, O(m³) per candidate; no inverses are kept.

Ranking (as greedy.grow): keys rounded to 1e-9, stable descending order over the pairs in
(state, candidate) order, the top h distinct sets kept; budgeted form ranks gain per byte and
keeps every reached state as a possible answer, plus the best feasible single keyframe.

Shared primitives (Cholesky, Alg. 3's rank-s factorisation, `njit`, `AVAILABLE`) are in
kernel_core; Problem 4's compiled lazy greedy in anchor_kernels, Problem 1's exhaustive block in
bruteforce_kernel. All are `numba.njit(cache=True)`; without numba greedy uses its numpy path.
`warm_up()` compiles (or loads from the on-disk cache) every specialisation of all of them once
and returns the time it took (seconds); `cache_stats()` sums their cache hits/misses.
"""

from __future__ import annotations

import math
import time

import numpy as np

from slam.selection.anchor_kernels import lazy_anchors, lazy_anchors_kernel
from slam.selection.bruteforce_kernel import bf_joint_block
from slam.selection.kernel_core import AVAILABLE, chol, factor_m, njit

MODE_REUSE = 0
MODE_DIRECT = 1
MODE_CHECK = 2     # the beam runs on REUSE gains; every pair is also factored directly
NO_LIMIT = -1


@njit
def _support(W: np.ndarray, c: int, F: np.ndarray, m: int, S: np.ndarray, r: np.ndarray
             ) -> int:
    """Indices i < m with W[c, F[i]] > 0 into S (ascending), √weights into r; returns s."""
    s = 0
    for i in range(m):
        x = W[c, F[i]]
        if x > 0.0:
            S[s] = i
            r[s] = math.sqrt(x)
            s += 1
    return s


@njit
def _gain_reuse(W: np.ndarray, wa: np.ndarray, B: np.ndarray, F: np.ndarray, m: int, c: int,
                S: np.ndarray, r: np.ndarray, P: np.ndarray, y: np.ndarray) -> float:
    """Alg. 3 exact gain of adding universe node c to the free set F[:m] (inverse B):
    log det M + log(w + rᵀM⁻¹r), O(s³)."""
    s = _support(W, c, F, m, S, r)
    w = wa[c]
    if s == 0:
        return math.log(w) if w > 0.0 else -math.inf
    ld, q = factor_m(B, S, r, s, P, y)
    t = w + q
    if not t > 0.0 or math.isnan(ld):
        return -math.inf
    return ld + math.log(t)


@njit
def _gain_direct(W: np.ndarray, wa: np.ndarray, F: np.ndarray, m: int, c: int, ld_parent: float,
                 P: np.ndarray, idx: np.ndarray) -> float:
    """Gain of adding c by building Ĩ(F[:m] ∪ {c}) and factoring it (O(m³))."""
    n = m + 1
    for i in range(m):
        idx[i] = F[i]
    idx[m] = c
    for i in range(n):
        u = idx[i]
        deg = wa[u]
        for j in range(n):
            x = W[u, idx[j]]
            deg += x
            P[i, j] = -x
        P[i, i] = deg
    ok, ld = chol(P, n)
    if not ok:
        return -math.inf
    return ld - ld_parent


@njit
def _grow_inverse(B: np.ndarray, m: int, W: np.ndarray, wa: np.ndarray, F: np.ndarray, c: int,
                  out: np.ndarray, S: np.ndarray, r: np.ndarray, P: np.ndarray, y: np.ndarray,
                  X: np.ndarray, u: np.ndarray) -> None:
    """out[:m+1, :m+1] = Ĩ(F[:m] ∪ {c})⁻¹ from B = Ĩ(F[:m])⁻¹, O(m²s): Woodbury on the
    support S, T = (A + diag a)⁻¹ = B − XᵀX with X = U⁻ᵀ diag(r) B[S, :] (UᵀU = M), then
    bordering with u = T a, σ = w + rᵀM⁻¹r: [[T + uuᵀ/σ, u/σ], [uᵀ/σ, 1/σ]]. Exactly
    symmetric when B is (every product pair is formed in the same order)."""
    s = _support(W, c, F, m, S, r)
    w = wa[c]
    q = 0.0
    if s > 0:
        factor_m(B, S, r, s, P, y)
        for i in range(s):
            bi = S[i]
            ri = r[i]
            for col in range(m):
                X[i, col] = ri * B[bi, col]
            for k in range(i):
                uki = P[k, i]
                for col in range(m):
                    X[i, col] -= uki * X[k, col]
            inv = 1.0 / P[i, i]
            for col in range(m):
                X[i, col] *= inv
            q += y[i] * y[i]
    for i in range(m):
        for j in range(m):
            out[i, j] = B[i, j]
        for k in range(s):
            xki = X[k, i]
            for j in range(m):
                out[i, j] -= xki * X[k, j]
        t = 0.0
        for k in range(s):                     # u_i = (T a)_i, row i of T is final
            t += out[i, S[k]] * (r[k] * r[k])
        u[i] = t
    sigma = w + q
    isg = 1.0 / sigma
    for i in range(m):
        ui = u[i]
        for j in range(m):
            out[i, j] += (ui * u[j]) * isg
        out[i, m] = ui / sigma
        out[m, i] = ui / sigma
    out[m, m] = isg


@njit
def _round9(x: float) -> float:
    return np.rint(x * 1e9) / 1e9


@njit
def _same_set(chosen: np.ndarray, chmask: np.ndarray, n_ch: int, j1: int, c1: int, j2: int,
              c2: int) -> bool:
    """chosen[j1] ∪ {c1} == chosen[j2] ∪ {c2} (states hold distinct sets of size n_ch)."""
    if c1 == c2:
        return j1 == j2
    if not (chmask[j2, c1] and chmask[j1, c2]):
        return False
    common = 0
    for t in range(n_ch):
        if chmask[j2, chosen[j1, t]]:
            common += 1
    return common == n_ch - 1


@njit
def grow_kernel(W: np.ndarray, wa: np.ndarray, n_base: int, B0: np.ndarray, ld0: float,
                max_add: int, cost_c: np.ndarray, budget: float, budgeted: bool, H: int,
                l_thr: int, nb_beam: int, mode: int
                ) -> tuple[np.ndarray, float, int, float]:
    """Alg. 2 from the base set (universe 0..n_base-1; candidates n_base..U-1). B0 = Ĩ(base)⁻¹
    (used by REUSE/CHECK only), ld0 its log det. max_add = NO_LIMIT for none. Returns (chosen
    candidate indices 0..C-1 in selection order, log det of the answer, number of evaluated
    pairs, largest |reuse − direct| log det over all evaluated pairs (CHECK only, else 0))."""
    U = W.shape[0]
    C = U - n_base
    cap = C if max_add < 0 else min(max_add, C)
    Lmax = n_base + cap + 1
    F = np.empty((H, Lmax), dtype=np.int64)
    F2 = np.empty((H, Lmax), dtype=np.int64)
    for i in range(n_base):
        F[0, i] = i
    keep_inv = mode != MODE_DIRECT
    nB = Lmax if keep_inv else 1
    Bs = np.empty((H, nB, nB))
    Bs2 = np.empty((H, nB, nB))
    if keep_inv:                  # symmetrised, so that the Woodbury updates stay symmetric
        for i in range(n_base):
            for j in range(n_base):
                Bs[0, i, j] = 0.5 * (B0[i, j] + B0[j, i])
    lds = np.empty(H)
    lds2 = np.empty(H)
    costs = np.zeros(H)
    costs2 = np.zeros(H)
    masks = np.zeros((H, C), dtype=np.bool_)
    masks2 = np.zeros((H, C), dtype=np.bool_)
    chm = np.zeros((H, C), dtype=np.bool_)
    chm2 = np.zeros((H, C), dtype=np.bool_)
    chosen = np.empty((H, cap + 1), dtype=np.int64)
    chosen2 = np.empty((H, cap + 1), dtype=np.int64)
    for c in range(C):
        adj = wa[n_base + c] > 0.0
        for i in range(n_base):
            adj = adj or W[i, n_base + c] > 0.0
        masks[0, c] = adj
    lds[0] = ld0
    n_states = 1
    # work buffers
    S = np.empty(Lmax, dtype=np.int64)
    r = np.empty(Lmax)
    P = np.empty((Lmax + 1, Lmax + 1))
    y = np.empty(Lmax)
    X = np.empty((Lmax, Lmax))
    u = np.empty(Lmax)
    idx = np.empty(Lmax + 1, dtype=np.int64)
    npairs_max = H * C
    pst = np.empty(npairs_max, dtype=np.int64)
    pcc = np.empty(npairs_max, dtype=np.int64)
    gains = np.empty(npairs_max)
    keys = np.empty(npairs_max)
    taken = np.empty(npairs_max, dtype=np.bool_)
    picked = np.empty(H, dtype=np.int64)
    used = np.zeros(H, dtype=np.bool_)
    best_ld = -math.inf
    best_set = np.empty(cap + 1, dtype=np.int64)
    best_n = 0
    single_ld = -math.inf
    single_c = -1
    n_evals = 0
    max_err = 0.0
    n_ch = 0
    while True:
        if (max_add >= 0 and n_ch >= max_add) or C == 0:
            break
        h = H if nb_beam + n_ch <= l_thr else 1
        m = n_base + n_ch
        N = 0
        for j in range(n_states):
            room = budget - costs[j] + 1e-9
            for c in range(C):
                if masks[j, c] and (not budgeted or cost_c[c] <= room):
                    pst[N] = j
                    pcc[N] = c
                    N += 1
        if N == 0:
            break
        for p in range(N):
            j = pst[p]
            cu = n_base + pcc[p]
            if mode == MODE_DIRECT:
                gains[p] = _gain_direct(W, wa, F[j], m, cu, lds[j], P, idx)
            else:
                gains[p] = _gain_reuse(W, wa, Bs[j], F[j], m, cu, S, r, P, y)
            if mode == MODE_CHECK:     # |log det via reuse − log det by direct Cholesky|
                ld_d = _gain_direct(W, wa, F[j], m, cu, 0.0, P, idx)
                ld_r = lds[j] + gains[p]
                if math.isfinite(ld_d) != math.isfinite(ld_r):
                    max_err = math.inf
                elif math.isfinite(ld_d):
                    max_err = max(max_err, abs(ld_r - ld_d))
        n_evals += N
        for p in range(N):
            g = gains[p] / cost_c[pcc[p]] if budgeted else gains[p]
            keys[p] = -_round9(g) if not math.isnan(g) else math.inf
        if budgeted and n_ch == 0:
            bi = 0
            for p in range(1, N):
                if gains[p] > gains[bi]:
                    bi = p
            single_ld = lds[0] + gains[bi]
            single_c = pcc[bi]
        # stable descending order of the rounded keys, consumed lazily: repeatedly take the
        # first smallest unconsumed −key (equal keys keep the (state, candidate) order)
        n_pick = 0
        lim = min(N, h * 8) if h == 1 else N
        taken[:N] = False
        for _t in range(lim):
            p = -1
            for q in range(N):
                if not taken[q] and (p < 0 or keys[q] < keys[p]):
                    p = q
            taken[p] = True
            if n_pick >= h or not math.isfinite(keys[p]):
                break
            dup = False
            for q in range(n_pick):
                if _same_set(chosen, chm, n_ch, pst[p], pcc[p], pst[picked[q]], pcc[picked[q]]):
                    dup = True
                    break
            if not dup:
                picked[n_pick] = p
                n_pick += 1
            if n_pick >= h:
                break
        if n_pick == 0:
            break
        if budgeted:       # states not extended are finished answers (index order)
            used[:n_states] = False
            for q in range(n_pick):
                used[pst[picked[q]]] = True
            for j in range(n_states):
                if not used[j] and lds[j] > best_ld:
                    best_ld = lds[j]
                    best_n = n_ch
                    best_set[:n_ch] = chosen[j, :n_ch]
        last = max_add >= 0 and n_ch + 1 >= max_add
        for q in range(n_pick):
            p = picked[q]
            j = pst[p]
            c = pcc[p]
            cu = n_base + c
            F2[q, :m] = F[j, :m]
            F2[q, m] = cu
            chosen2[q, :n_ch] = chosen[j, :n_ch]
            chosen2[q, n_ch] = c
            chm2[q, :] = chm[j, :]
            chm2[q, c] = True
            for c2 in range(C):
                masks2[q, c2] = (masks[j, c2] or W[cu, n_base + c2] > 0.0) and not chm2[q, c2]
            lds2[q] = lds[j] + gains[p]
            costs2[q] = costs[j] + (cost_c[c] if budgeted else 0.0)
            if keep_inv and not last:
                _grow_inverse(Bs[j], m, W, wa, F[j], cu, Bs2[q], S, r, P, y, X, u)
        F, F2 = F2, F
        Bs, Bs2 = Bs2, Bs
        lds, lds2 = lds2, lds
        costs, costs2 = costs2, costs
        masks, masks2 = masks2, masks
        chm, chm2 = chm2, chm
        chosen, chosen2 = chosen2, chosen
        n_states = n_pick
        n_ch += 1
    for j in range(n_states):
        if lds[j] > best_ld:
            best_ld = lds[j]
            best_n = n_ch
            best_set[:n_ch] = chosen[j, :n_ch]
    if single_c >= 0 and single_ld > best_ld:
        best_ld = single_ld
        best_n = 1
        best_set[0] = single_c
    return best_set[:best_n].copy(), best_ld, n_evals, max_err


@njit
def eval_pairs(W: np.ndarray, wa: np.ndarray, B: np.ndarray, F: np.ndarray, ld: float,
               cands: np.ndarray, mode: int, reps: int) -> float:
    """Benchmark helper: evaluate the gain of every candidate in `cands` for the free set F
    (inverse B, log det ld) `reps` times by REUSE or DIRECT; returns the sum of the gains of
    one pass (timing is done by the caller; isolates Alg. 3's per-candidate cost)."""
    m = F.shape[0]
    L = m + 2
    S = np.empty(L, dtype=np.int64)
    r = np.empty(L)
    P = np.empty((L, L))
    y = np.empty(L)
    idx = np.empty(L, dtype=np.int64)
    total = 0.0
    for _ in range(reps):
        total = 0.0
        for c in cands:
            if mode == MODE_DIRECT:
                total += _gain_direct(W, wa, F, m, c, ld, P, idx)
            else:
                total += _gain_reuse(W, wa, B, F, m, c, S, r, P, y)
    return total


def run(W: np.ndarray, wa: np.ndarray, n_base: int, B0: np.ndarray, ld0: float, *,
        max_add: int | None, costs: np.ndarray | None, budget: float | None, H: int,
        l_thr: int, nb_beam: int, mode: int) -> tuple[list[int], float, int, float]:
    """Python entry: contiguous float64 inputs, returns (chosen universe indices, log det,
    n_evals, max |reuse − direct| (MODE_CHECK))."""
    C = W.shape[0] - n_base
    cost_c = (np.ascontiguousarray(costs[n_base:], dtype=np.float64) if costs is not None
              else np.zeros(C))
    ch, ld, ne, err = grow_kernel(np.ascontiguousarray(W, dtype=np.float64),
                                np.ascontiguousarray(wa, dtype=np.float64), int(n_base),
                                np.ascontiguousarray(B0, dtype=np.float64), float(ld0),
                                NO_LIMIT if max_add is None else int(max_add), cost_c,
                                math.inf if budget is None else float(budget),
                                costs is not None, int(H), int(l_thr), int(nb_beam), int(mode))
    return [int(x) + n_base for x in ch], float(ld), int(ne), float(err)


_WARM: dict[str, float] = {}


def cache_stats() -> dict[str, int]:
    """Numba on-disk cache hits/misses of this process, summed over the kernels."""
    hits = misses = 0
    if AVAILABLE:
        for f in (grow_kernel, lazy_anchors_kernel, eval_pairs, bf_joint_block):
            hits += sum(f.stats.cache_hits.values())
            misses += sum(f.stats.cache_misses.values())
    return {"cache_hits": hits, "cache_misses": misses}


def warm_up() -> float:
    """Compile (or load from numba's cache) every grow_kernel specialisation once, on a tiny
    graph. Returns the seconds this call took (0 after the first call, or without numba)."""
    if not AVAILABLE or "s" in _WARM:
        return 0.0
    t = time.perf_counter()
    W = np.array([[0.0, 3.0, 0.0], [3.0, 0.0, 2.0], [0.0, 2.0, 0.0]])
    wa = np.array([5.0, 0.0, 1.0])
    for mode in (MODE_REUSE, MODE_DIRECT, MODE_CHECK):
        run(W, wa, 0, np.zeros((0, 0)), 0.0, max_add=2, costs=None, budget=None, H=2,
            l_thr=30, nb_beam=0, mode=mode)
        B0 = np.linalg.inv(np.array([[8.0]]))
        run(W, wa, 1, B0, math.log(8.0), max_add=None, costs=np.ones(3), budget=2.0, H=2,
            l_thr=30, nb_beam=1, mode=mode)
    lazy_anchors(np.array([[4.0, -1.0], [-1.0, 3.0]]), np.array([[1.0, 0.0], [2.0, 1.0]]), 1)
    bf_joint_block(W, wa, np.array([[1.0], [0.0], [2.0]]), np.array([[0, 1], [1, 2]]), 1)
    for mode in (MODE_REUSE, MODE_DIRECT):
        eval_pairs(W, wa, np.array([[0.2]]), np.array([1]), math.log(5.0), np.array([0, 2]),
                   mode, 1)
    _WARM["s"] = time.perf_counter() - t
    return _WARM["s"]
