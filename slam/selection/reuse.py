"""Alg. 3 — computation reuse: the gain log det Ĩ(Λ ∪ {n}) − log det Ĩ(Λ) of every candidate n.

Notation (paper §VII-A-2, generalised so that Problem 2 can use it too): A = Ĩ(Λ) is the
reduced Laplacian over the current free set (m × m; in Problem 3 the new keyframe k is the
anchor), B = A⁻¹. A candidate n has weights a (m,) to the free set and w ≥ 0 to the anchors;
d = w + Σ aᵢ. Adding n gives

    Ĩ(Λ ∪ {n}) = [[A + diag(a), −a], [−aᵀ, d]]
    det Ĩ(Λ ∪ {n}) = det(A + diag(a)) · (d − aᵀ (A + diag(a))⁻¹ a)              (14)

Exact form used here (rank-s update restricted to the s nonzero aᵢ, S = supp(a)): with
r = √a_S and M = I_s + diag(r) B_SS diag(r) (s × s, SPD),
    det(A + diag(a)) = det(A) · det(M)                         (determinant lemma, rank s)
    d − aᵀ(A + diag(a))⁻¹a = w + rᵀ M⁻¹ r                     (Woodbury; no cancellation)
so  gain(n) = log det M + log(w + rᵀ M⁻¹ r). Both terms come from ONE Cholesky factorisation
of the bordered matrix [[M, r], [rᵀ, Σa + 1]] (its last row is (L_M⁻¹ r)ᵀ), batched over all
(Λ, n) pairs with numpy; only B_SS is needed, which is reused across candidates. This equals
direct recomputation to rounding (tests: 1e-9).

Approximate form (the paper's eq. (15)/(16)): (A + diag(a))⁻¹ ≈ B − Σᵢ cᵢ BᵢBᵢᵀ with
cᵢ = aᵢ/(1 + aᵢBᵢᵢ) (rank-1 corrections summed independently), and eq. (16)'s product
Πᵢ (1 + aᵢ[B − Σ_{j<i} cⱼBⱼBⱼᵀ]ᵢᵢ) for det(A + diag(a))/det(A). Exact when s ≤ 1; its error
otherwise is measured by the benchmark (`approx_max_abs_err`).

Direct form: build Ĩ(Λ ∪ {n}) for each candidate and take its Cholesky log det (the
reference and the benchmark's baseline).
"""

from __future__ import annotations

import contextlib

import numpy as np

_TRIL_CACHE: dict[int, np.ndarray] = {}

try:   # numpy's batched LAPACK gufuncs without the Python wrapper overhead (~10 µs a call)
    from numpy.linalg import _umath_linalg as _ul

    def chol_batched(P: np.ndarray) -> np.ndarray:
        """Lower Cholesky factors of a stack of SPD matrices (LinAlgError if one is not)."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return chol_batched_raw(P)

    def chol_batched_raw(P: np.ndarray) -> np.ndarray:
        """chol_batched for callers already inside np.errstate(invalid="ignore")."""
        L = _ul.cholesky_lo(P, signature="d->d")
        if np.isnan(L[..., -1, -1]).any():
            return np.linalg.cholesky(P)          # raises LinAlgError with numpy's message
        return L

    def inv_batched(M: np.ndarray) -> np.ndarray:
        """Inverses of a stack of non-singular matrices."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            out = _ul.inv(M, signature="d->d")
        if not np.isfinite(out).all():
            return np.linalg.inv(M)
        return out
except (ImportError, AttributeError, TypeError):   # pragma: no cover - other numpy builds
    chol_batched = chol_batched_raw = np.linalg.cholesky
    inv_batched = np.linalg.inv


def _gather(Bs: np.ndarray, st: np.ndarray, a: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, int]:
    """Support-restricted gather. Returns (a_S (N, s), B_SS (N, s, s), s); padding entries
    have a = 0 (they reduce to identity rows in M, so padding is exact)."""
    nz = a > 0
    smax = int(nz.sum(axis=1).max()) if a.shape[1] else 0
    if smax == 0:
        return np.zeros((a.shape[0], 0)), np.zeros((a.shape[0], 0, 0)), 0
    if smax * 4 >= a.shape[1] * 3:     # dense supports: gathering would not pay off
        return a, Bs[st], a.shape[1]
    m = a.shape[1]
    order = np.argsort(~nz, axis=1, kind="stable")[:, :smax]
    aS = np.take_along_axis(a, order, axis=1)
    lin = (st * (m * m))[:, None, None] + (order * m)[:, :, None] + order[:, None, :]
    BSS = Bs.ravel().take(lin)
    return aS, BSS, smax


def exact_gains(Bs: np.ndarray, st: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Exact gains (N,) for pairs (state st[i], candidate with weights a[i], w[i]).

    Bs: (n_states, m, m) inverses B = A⁻¹; st: (N,) int; a: (N, m) ≥ 0; w: (N,) ≥ 0.
    −inf where the candidate has no edge into the free set or anchors (d = 0).
    """
    aS, BSS, s = _gather(Bs, st, a)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        if s == 0:
            return np.log(w)
        r = np.sqrt(aS)
        P = np.empty((a.shape[0], s + 1, s + 1))
        M = P[:, :s, :s]
        np.multiply(BSS, r[:, :, None], out=M)
        M *= r[:, None, :]
        d1 = _DIAG.get(s + 1)
        if d1 is None:
            d1 = _DIAG.setdefault(s + 1, np.arange(s + 1))
        idx = d1[:s]
        M[:, idx, idx] += 1.0
        P[:, :s, s] = r
        P[:, s, :s] = r
        P[:, s, s] = aS.sum(axis=1) + 1.0
        L = chol_batched_raw(P)
        logdet_M = 2.0 * np.log(L[:, idx, idx]).sum(axis=1)
        last = L[:, s, :s]
        rMr = np.einsum("ij,ij->i", last, last)
        return logdet_M + np.log(w + rMr)


_DIAG: dict[int, np.ndarray] = {}


def approx_gains(Bs: np.ndarray, st: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The paper's approximate gains via eq. (15)/(16) (same arguments as exact_gains).
    −inf where the approximation leaves the domain of log (or d = 0)."""
    aS, BSS, s = _gather(Bs, st, a)
    with np.errstate(divide="ignore", invalid="ignore"):
        if s == 0:
            return np.log(w)
        idx = np.arange(s)
        Bd = BSS[:, idx, idx]
        c = aS / (1.0 + aS * Bd)
        u = np.einsum("nij,nj->ni", BSS, aS)
        q = (aS * u).sum(axis=1) - (c * u * u).sum(axis=1)          # a (A')⁻¹ aᵀ by (15)
        tril = _TRIL_CACHE.get(s)
        if tril is None:
            tril = _TRIL_CACHE.setdefault(s, np.tril(np.ones((s, s)), -1))
        corr = np.einsum("nij,nj,ij->ni", BSS * BSS, c, tril)        # Σ_{j<i} c_j B_ij²
        fac = 1.0 + aS * (Bd - corr)                                  # eq. (16) factors
        logdet_ratio = np.log(fac).sum(axis=1)
        out = logdet_ratio + np.log(w + aS.sum(axis=1) - q)
        out[~np.isfinite(out)] = -np.inf
        return out


def reduced_from_weights(W: np.ndarray, wa: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Ĩ over universe indices `free`: induced weights W[free, free], anchor weights wa."""
    Wf = W[np.ix_(free, free)]
    L = -Wf
    L[np.diag_indices_from(L)] = Wf.sum(axis=1) + wa[free]
    return L


def logdet_or_ninf(M: np.ndarray) -> float:
    """Cholesky log det, −inf if M is not positive definite; 0 for an empty matrix."""
    if M.shape[0] == 0:
        return 0.0
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return -np.inf
    return 2.0 * float(np.log(np.diagonal(L)).sum())


def logdets_or_ninf(M: np.ndarray) -> np.ndarray:
    """Cholesky log det of a stack (N, n, n); −inf where not positive definite, 0 if n = 0."""
    N, n = M.shape[0], M.shape[1]
    if n == 0:
        return np.zeros(N)
    d = np.arange(n)
    try:
        return 2.0 * np.log(np.linalg.cholesky(M)[:, d, d]).sum(axis=1)
    except np.linalg.LinAlgError:
        out = np.full(N, -np.inf)
        for i in range(N):       # some are singular: do them one by one
            with contextlib.suppress(np.linalg.LinAlgError):
                out[i] = 2.0 * np.log(np.diagonal(np.linalg.cholesky(M[i]))).sum()
        return out


def boundary_schur(W: np.ndarray, wa: np.ndarray, touch: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A map of len(touch) keyframes (universe indices 0..nb-1) whose members touching a
    candidate are `touch`: (boundary indices, Schur complement of Ĩ_map's interior onto the
    boundary, the interior block Ĩ_ii). Exact while candidates see only the boundary:
    log det Ĩ(map ∪ T) = log det Ĩ_ii + log det(S + T's terms)."""
    A = reduced_from_weights(W, wa, np.arange(touch.size))
    inner, bnd = np.flatnonzero(~touch), np.flatnonzero(touch)
    Aii = A[np.ix_(inner, inner)]
    S = A[np.ix_(bnd, bnd)]
    if inner.size:
        Aib = A[np.ix_(inner, bnd)]
        S = S - Aib.T @ np.linalg.solve(Aii, Aib)
    return bnd, S, Aii


def direct_gains(W: np.ndarray, wa: np.ndarray, frees: list[np.ndarray], logdets: list[float],
                 st: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Reference gains by recomputing the Cholesky log det of Ĩ(Λ ∪ {n}) for each pair.

    W: (U, U) weights; wa: (U,) weights to the anchors; frees[j]: universe indices of state
    j's free set; logdets[j]: its log det; st, cand: (N,) state index and candidate index."""
    out = np.empty(len(st))
    for i, (j, n) in enumerate(zip(st.tolist(), cand.tolist(), strict=True)):
        free = np.append(frees[j], n)
        out[i] = logdet_or_ninf(reduced_from_weights(W, wa, free)) - logdets[j]
    return out


def batched_direct_gains(W: np.ndarray, wa: np.ndarray, F: np.ndarray, lds: np.ndarray,
                         st: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Direct form without Python loops (benchmark reference): every Ĩ(Λ ∪ {n}) is built and
    Cholesky-factored in one batched call. F: (n_states, m) free sets, lds: their log dets."""
    U = W.shape[0]
    idx = np.concatenate([F[st], cand[:, None]], axis=1)             # (N, m+1)
    Wb = W.ravel().take((idx * U)[:, :, None] + idx[:, None, :])
    M = np.negative(Wb, out=Wb)
    d = np.arange(idx.shape[1])
    M[:, d, d] = wa[idx] - M.sum(axis=2)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        try:
            L = _ul.cholesky_lo(M, signature="d->d")                 # NaN rows: not PD
        except NameError:                                            # pragma: no cover
            L = np.linalg.cholesky(M)
        out = 2.0 * np.log(L[:, d, d]).sum(axis=1) - lds[st]
    out[~np.isfinite(out)] = -np.inf
    return out


def grow_inverse_batched(Bs: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """grow_inverse for a stack: Bs (h, m, m), a (h, m), w (h,) → (h, m+1, m+1).
    Supports are padded to the largest one with r = 0 (exact: identity rows in M)."""
    h, m, _ = Bs.shape
    nz = a > 0
    s = int(nz.sum(axis=1).max())
    out = np.empty((h, m + 1, m + 1))
    top = out[:, :m, :m]
    if s == 0:
        top[...] = Bs
        schur = w.astype(float).copy()
        u = np.zeros((h, m))
    else:
        S = np.argsort(~nz, axis=1, kind="stable")[:, :s]                 # (h, s)
        aS = np.take_along_axis(a, S, axis=1)
        r = np.sqrt(aS)
        G = np.take_along_axis(Bs, S[:, None, :], axis=2) * r[:, None, :]  # (h, m, s)
        M = np.take_along_axis(G, S[:, :, None], axis=1) * r[:, :, None]   # (h, s, s)
        idx = np.arange(s)
        M[:, idx, idx] += 1.0
        rhs = np.concatenate([np.swapaxes(G, 1, 2), r[:, :, None]], axis=2)  # (h, s, m+1)
        X = np.linalg.solve(M, rhs)
        np.matmul(G, X[:, :, :m], out=top)
        np.subtract(Bs, top, out=top)                                       # (A + diag a)⁻¹
        schur = w + np.einsum("hs,hs->h", r, X[:, :, m])
        u = np.einsum("hms,hs->hm", np.take_along_axis(top, S[:, None, :], axis=2), aS)
    v = u / schur[:, None]
    top += v[:, :, None] * u[:, None, :]
    out[:, :m, m] = v
    out[:, m, :m] = v
    out[:, m, m] = 1.0 / schur
    return out


def grow_inverse(B: np.ndarray, a: np.ndarray, w: float) -> np.ndarray:
    """Inverse of Ĩ(Λ ∪ {n}) from B = Ĩ(Λ)⁻¹ (Woodbury on supp(a), then bordering), O(m²s).
    The new node is the last row/column."""
    m = B.shape[0]
    S = np.flatnonzero(a > 0)
    out = np.empty((m + 1, m + 1))
    top = out[:m, :m]
    if S.size:
        r = np.sqrt(a[S])
        G = B[:, S] * r                                    # (m, s)
        M = r[:, None] * B[np.ix_(S, S)] * r[None, :]
        M[np.diag_indices_from(M)] += 1.0
        X = np.linalg.solve(M, np.column_stack([G.T, r]))  # (s, m+1)
        np.matmul(G, X[:, :m], out=top)
        np.subtract(B, top, out=top)                       # (A + diag a)⁻¹
        schur = w + float(r @ X[:, m])                     # d − aᵀ(A')⁻¹a
        u = top[:, S] @ a[S]
    else:
        top[...] = B
        schur, u = w, np.zeros(m)
    v = u / schur
    top += np.multiply.outer(v, u)
    out[:m, m] = v
    out[m, :m] = v
    out[m, m] = 1.0 / schur
    return out
