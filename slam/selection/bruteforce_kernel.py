"""Compiled exhaustive search for Problem 1 (K_loc and K_fixed jointly) over one block of
K_loc candidates, in bruteforce.py's enumeration order (first strict maximum wins).
"""

from __future__ import annotations

import math

import numpy as np

from slam.selection.kernel_core import chol, njit


@njit
def bf_joint_block(W: np.ndarray, wa: np.ndarray, Wfr: np.ndarray, block: np.ndarray, l_f: int
                   ) -> tuple[float, int, np.ndarray, int]:
    """Brute force for Problem 1 over the K_loc rows of `block` (N, r) (universe indices):
    for each row, every K_fixed of size min(l_f, #adjacent anchors) among the anchors (columns
    of Wfr) adjacent to that row, in lexicographic order, log det by Cholesky. Returns (best
    log det, its row, its anchor columns (padded with −1), number of evaluated sets); the
    first strict maximum wins (bruteforce.py's order)."""
    N, r = block.shape
    nA = Wfr.shape[1]
    P = np.empty((r + 1, r + 1))
    base = np.empty((r, r))
    adj = np.empty(nA, dtype=np.int64)
    comb = np.empty(max(l_f, 1), dtype=np.int64)
    best = -math.inf
    best_row = -1
    best_c = -np.ones(max(l_f, 1), dtype=np.int64)
    count = 0
    for row in range(N):
        for i in range(r):                       # Ĩ(K_loc) with k anchored
            u = block[row, i]
            deg = wa[u]
            for j in range(r):
                x = W[u, block[row, j]]
                deg += x
                base[i, j] = -x
            base[i, i] = deg
        na = 0
        for a in range(nA):
            hit = False
            for i in range(r):
                if Wfr[block[row, i], a] > 0.0:
                    hit = True
                    break
            if hit:
                adj[na] = a
                na += 1
        q = min(l_f, na)
        for t in range(q):
            comb[t] = t
        while True:
            for i in range(r):
                for j in range(i, r):
                    P[i, j] = base[i, j]
                extra = 0.0
                u = block[row, i]
                for t in range(q):
                    extra += Wfr[u, adj[comb[t]]]
                P[i, i] += extra
            ok, ld = chol(P, r)
            if not ok:
                ld = -math.inf
            count += 1
            if ld > best:
                best = ld
                best_row = row
                best_c[:] = -1
                for t in range(q):
                    best_c[t] = adj[comb[t]]
            t = q - 1                             # next combination (lexicographic)
            while t >= 0 and comb[t] == na - q + t:
                t -= 1
            if t < 0:
                break
            comb[t] += 1
            for t2 in range(t + 1, q):
                comb[t2] = comb[t2 - 1] + 1
    return best, best_row, best_c, count
