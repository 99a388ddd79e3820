"""Compiled Problem 4 (anchor choice K_fixed) by lazy greedy: the same objective, order and
stopping rule as greedy.lazy_greedy_anchors; a chosen anchor's inverse is recomputed by
Cholesky (m ≤ l_loc + 1, so O(m³) per accepted anchor is cheap).
"""

from __future__ import annotations

import math

import numpy as np

from slam.selection.kernel_core import chol, factor_m, njit


@njit
def _spd_inverse(A: np.ndarray, m: int, out: np.ndarray, U: np.ndarray) -> bool:
    """out[:m, :m] = A[:m, :m]⁻¹ via Cholesky A = UᵀU (U work buffer), row-oriented solves
    Uᵀ Y = I then U X = Y; the result is symmetrised. False if A is not PD."""
    for i in range(m):
        for j in range(i, m):
            U[i, j] = A[i, j]
    ok, _ = chol(U, m)
    if not ok:
        return False
    for i in range(m):
        for j in range(m):
            out[i, j] = 1.0 if i == j else 0.0
        for k in range(i):
            uki = U[k, i]
            for j in range(m):
                out[i, j] -= uki * out[k, j]
        inv = 1.0 / U[i, i]
        for j in range(m):
            out[i, j] *= inv
    for i in range(m - 1, -1, -1):
        for k in range(i + 1, m):
            uik = U[i, k]
            for j in range(m):
                out[i, j] -= uik * out[k, j]
        inv = 1.0 / U[i, i]
        for j in range(m):
            out[i, j] *= inv
    for i in range(m):
        for j in range(i):
            t = 0.5 * (out[i, j] + out[j, i])
            out[i, j] = t
            out[j, i] = t
    return True


@njit
def _anchor_gain(B: np.ndarray, Wfp: np.ndarray, f: int, m: int, S: np.ndarray, r: np.ndarray,
                 P: np.ndarray, y: np.ndarray) -> float:
    """log det(A + diag(Wfp[:, f])) − log det A = log det(I + diag(r) B_SS diag(r))."""
    s = 0
    for i in range(m):
        x = Wfp[i, f]
        if x > 0.0:
            S[s] = i
            r[s] = math.sqrt(x)
            s += 1
    if s == 0:
        return 0.0
    ld, _ = factor_m(B, S, r, s, P, y)
    return ld


@njit
def lazy_anchors_kernel(A: np.ndarray, Wfp: np.ndarray, l_f: int
                        ) -> tuple[np.ndarray, float, int]:
    """Problem 4 by lazy greedy (greedy.lazy_greedy_anchors, one stale entry at a time):
    returns (pool indices in the order chosen, total gain, number of gain evaluations)."""
    m, Pn = Wfp.shape
    out = np.empty(max(0, min(l_f, Pn)), dtype=np.int64)
    if l_f <= 0 or Pn == 0 or m == 0:
        return out[:0].copy(), 0.0, 0
    A_cur = A.copy()
    B = np.empty((m, m))
    L = np.empty((m, m))
    if not _spd_inverse(A_cur, m, B, L):
        return out[:0].copy(), -math.inf, 0
    S = np.empty(m, dtype=np.int64)
    r = np.empty(m)
    P = np.empty((m, m))
    y = np.empty(m)
    ub = np.empty(Pn)
    fresh = np.ones(Pn, dtype=np.bool_)
    alive = np.empty(Pn, dtype=np.bool_)
    for f in range(Pn):
        ub[f] = _anchor_gain(B, Wfp, f, m, S, r, P, y)
        alive[f] = ub[f] > 1e-12
    n_evals = Pn
    n = 0
    total = 0.0
    while n < l_f:
        top = -1
        for f in range(Pn):       # first index among equal upper bounds (stable order)
            if alive[f] and (top < 0 or ub[f] > ub[top]):
                top = f
        if top < 0:
            break
        if fresh[top]:
            out[n] = top
            n += 1
            total += ub[top]
            alive[top] = False
            for i in range(m):
                A_cur[i, i] += Wfp[i, top]
            _spd_inverse(A_cur, m, B, L)
            fresh[:] = False
            continue
        ub[top] = _anchor_gain(B, Wfp, top, m, S, r, P, y)
        fresh[top] = True
        n_evals += 1
        if not ub[top] > 1e-12:
            alive[top] = False
    return out[:n].copy(), total, n_evals


def lazy_anchors(A: np.ndarray, Wfp: np.ndarray, l_f: int) -> tuple[list[int], float, dict]:
    """Python entry of lazy_anchors_kernel (same return as greedy.lazy_greedy_anchors)."""
    ch, total, ne = lazy_anchors_kernel(np.ascontiguousarray(A, dtype=np.float64),
                                        np.ascontiguousarray(Wfp, dtype=np.float64), int(l_f))
    return [int(x) for x in ch], float(total), {"n_evals": int(ne), "engine": "numba"}
