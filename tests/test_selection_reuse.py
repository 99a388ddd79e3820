"""Alg. 3 computation reuse: exact form == direct recomputation; the paper's approximation's
error is measured; Alg. 2 with reuse == Alg. 2 with direct evaluation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from selection_graphs import random_graph

from slam.selection.greedy import grow
from slam.selection.reuse import (
    approx_gains,
    direct_gains,
    exact_gains,
    grow_inverse,
    grow_inverse_batched,
    reduced_from_weights,
)
from slam.uncertainty import uncertainty

graphs = st.tuples(st.integers(3, 12), st.integers(0, 2**31 - 1))
APPROX_ERRORS: list[float] = []


def _connected_prefix(g, k: int, others: list[int], size: int, seed: int) -> list[int]:
    """A random set of `size` nodes grown from k through edges (so Ĩ is non-singular)."""
    rng = np.random.default_rng(seed)
    chosen: list[int] = []
    frontier = {k}
    while len(chosen) < size:
        nb = sorted({x for f in frontier for x in g.neighbors(f)} & set(others) - set(chosen))
        if not nb:
            break
        x = int(rng.choice(nb))
        chosen.append(x)
        frontier.add(x)
    return chosen


@settings(max_examples=40, deadline=None)
@given(graphs, st.data())
def test_exact_reuse_equals_direct(spec: tuple[int, int], data: st.DataObject) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.3)
    k = n - 1
    others = list(range(n - 1))
    lam = _connected_prefix(g, k, others, data.draw(st.integers(0, n - 2)), seed)
    W = g.weight_matrix(others)
    wa = g.weight_to_set(others, [k])
    free = np.array([others.index(x) for x in lam], dtype=int)
    A = reduced_from_weights(W, wa, free)
    ld = float(np.linalg.slogdet(A)[1]) if free.size else 0.0
    B = np.linalg.inv(A) if free.size else np.zeros((0, 0))
    cand = np.array([i for i in range(len(others)) if i not in set(free.tolist())], dtype=int)
    if cand.size == 0:
        return
    st_idx = np.zeros(cand.size, dtype=int)
    a = W[cand[:, None], free[None, :]] if free.size else np.zeros((cand.size, 0))
    w = wa[cand]
    ex = exact_gains(B[None], st_idx, a, w)
    di = direct_gains(W, wa, [free], [ld], st_idx, cand)
    base_unc = uncertainty(g, lam, [k])
    for i, c in enumerate(cand.tolist()):
        if np.isfinite(di[i]):
            ref = base_unc - uncertainty(g, [*lam, others[c]], [k])   # gain via the graph
            assert ex[i] == pytest.approx(di[i], abs=1e-9)
            assert ex[i] == pytest.approx(ref, abs=1e-9)
        else:
            assert ex[i] == -np.inf
    ap = approx_gains(B[None], st_idx, a, w)
    fin = np.isfinite(di) & np.isfinite(ap)
    if fin.any():
        APPROX_ERRORS.append(float(np.max(np.abs(ap[fin] - di[fin]))))
    one = (a > 0).sum(axis=1) <= 1        # a single nonzero a_i: (15)/(16) are exact
    assert np.allclose(ap[one & fin], di[one & fin], atol=1e-9)


def test_approx_error_is_reported(record_property) -> None:
    """The approximate eq. (15)/(16) is not exact in general; its error is measured."""
    g = random_graph(12, 7, extra=0.6)
    others = list(range(11))
    W, wa = g.weight_matrix(others), g.weight_to_set(others, [11])
    lam = _connected_prefix(g, 11, others, 6, 1)
    free = np.array([others.index(x) for x in lam])
    B = np.linalg.inv(reduced_from_weights(W, wa, free))
    cand = np.array([i for i in range(11) if i not in set(free.tolist())])
    a, w, z = W[cand[:, None], free[None, :]], wa[cand], np.zeros(cand.size, dtype=int)
    err = np.abs(approx_gains(B[None], z, a, w) - exact_gains(B[None], z, a, w))
    record_property("approx_max_abs_err", float(np.nanmax(err)))
    record_property("approx_max_abs_err_hypothesis", max(APPROX_ERRORS, default=0.0))
    assert np.nanmax(err) > 1e-9      # with multi-support a, (15) is an approximation


@settings(max_examples=30, deadline=None)
@given(graphs)
def test_grow_inverse_matches_inv(spec: tuple[int, int]) -> None:
    n, seed = spec
    g = random_graph(n, seed)
    others = list(range(n - 1))
    W, wa = g.weight_matrix(others), g.weight_to_set(others, [n - 1])
    lam = _connected_prefix(g, n - 1, others, n - 2, seed)
    if len(lam) < 2:
        return
    idx = np.array([others.index(x) for x in lam])
    B = np.linalg.inv(reduced_from_weights(W, wa, idx[:-1]))
    got = grow_inverse(B, W[idx[-1], idx[:-1]], float(wa[idx[-1]]))
    want = np.linalg.inv(reduced_from_weights(W, wa, idx))
    assert np.allclose(got, want, rtol=1e-9, atol=1e-12)
    got_b = grow_inverse_batched(np.stack([B, B]), np.stack([W[idx[-1], idx[:-1]]] * 2),
                                 np.array([wa[idx[-1]]] * 2))
    assert np.allclose(got_b[1], want, rtol=1e-9, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(graphs, st.integers(1, 6), st.integers(1, 5))
def test_alg2_reuse_equals_direct(spec: tuple[int, int], l_loc: int, H: int) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.25)
    others = list(range(n - 1))
    W, wa = g.weight_matrix(others), g.weight_to_set(others, [n - 1])
    r_ex = grow(W, wa, 0, max_add=l_loc, H=H, l_thr=3, mode="exact")
    r_di = grow(W, wa, 0, max_add=l_loc, H=H, l_thr=3, mode="off")
    assert r_ex.logdet == pytest.approx(r_di.logdet, abs=1e-9)
    assert -r_ex.logdet == pytest.approx(
        uncertainty(g, [others[i] for i in r_ex.chosen], [n - 1]), abs=1e-9)
