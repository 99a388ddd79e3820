"""Shared numba primitives of the selection kernels: the `njit` decorator (or a no-op), the
in-place Cholesky with its log det, and the rank-s factorisation of Alg. 3's gain.

`AVAILABLE` is False when numba cannot be imported or ADAPTSLAM_NO_NUMBA is set (callers then
use their numpy paths). Every function is `numba.njit(cache=True, nogil=True)`.
"""

from __future__ import annotations

import math

import numpy as np

from slam.numba_jit import AVAILABLE, njit  # noqa: F401 (AVAILABLE: callers read it here)

_RESCALE_HI = 1e200   # pivot products are folded into a log before they can overflow
_RESCALE_LO = 1e-200


@njit
def chol(P: np.ndarray, n: int) -> tuple[bool, float]:
    """In-place upper Cholesky P[:n, :n] = UᵀU from the upper triangle (right-looking, every
    inner loop runs along a row: contiguous, vectorisable). Returns (positive definite,
    log det P); the log det is the log of the product of the pivots (folded into a running log
    only when the product leaves [1e-200, 1e200]), so one log per factorisation. Shared by the
    reuse and the direct mode."""
    prod = 1.0
    acc = 0.0
    for k in range(n):
        d = P[k, k]
        if not d > 0.0:
            return False, -math.inf
        prod *= d
        if prod > _RESCALE_HI or prod < _RESCALE_LO:
            acc += math.log(prod)
            prod = 1.0
        ukk = math.sqrt(d)
        P[k, k] = ukk
        inv = 1.0 / ukk
        for j in range(k + 1, n):
            P[k, j] *= inv
        for i in range(k + 1, n):
            uki = P[k, i]
            for j in range(i, n):
                P[i, j] -= uki * P[k, j]
    return True, acc + math.log(prod)


@njit
def factor_m(B: np.ndarray, S: np.ndarray, r: np.ndarray, s: int, P: np.ndarray,
              y: np.ndarray) -> tuple[float, float]:
    """Cholesky UᵀU of M = I + diag(r) B_SS diag(r) into P (upper); y = U⁻ᵀ r.
    Returns (log det M, rᵀ M⁻¹ r); (nan, nan) if M is not PD (B not SPD)."""
    for i in range(s):
        bi = S[i]
        ri = r[i]
        for j in range(i, s):
            P[i, j] = ri * B[bi, S[j]] * r[j]
        P[i, i] += 1.0
    ok, ld = chol(P, s)
    if not ok:
        return math.nan, math.nan
    q = 0.0
    for i in range(s):
        t = r[i]
        for k in range(i):
            t -= P[k, i] * y[k]
        t /= P[i, i]
        y[i] = t
        q += t * t
    return ld, q
