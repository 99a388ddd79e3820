"""Compiled Alg. 2/3 kernels (slam/selection/kernels.py): reuse == direct in the compiled
beam, compiled == numpy path (local, budgeted with a base, Problem 4), numpy fallback."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from selection_graphs import random_graph

from slam.selection import kernels
from slam.selection.greedy import grow, lazy_greedy_anchors
from slam.selection.reuse import reduced_from_weights
from slam.uncertainty import uncertainty

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not importable")
graphs = st.tuples(st.integers(3, 14), st.integers(0, 2**31 - 1))


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    kernels.warm_up()


@settings(max_examples=30, deadline=None)
@given(graphs, st.integers(1, 8), st.integers(1, 5), st.integers(0, 6))
def test_compiled_reuse_equals_direct_and_numpy(spec: tuple[int, int], l_loc: int, H: int,
                                                l_thr: int) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.25)
    others = list(range(n - 1))
    W, wa = g.weight_matrix(others), g.weight_to_set(others, [n - 1])
    kw = {"max_add": l_loc, "H": H, "l_thr": l_thr}
    r_re = grow(W, wa, 0, mode="exact", engine="numba", **kw)
    r_di = grow(W, wa, 0, mode="off", engine="numba", **kw)
    r_np = grow(W, wa, 0, mode="exact", engine="numpy", **kw)
    r_ck = grow(W, wa, 0, mode="exact", engine="numba", check=True, **kw)
    assert r_re.stats["engine"] == "numba" and r_np.stats["engine"] == "numpy"
    assert r_re.logdet == pytest.approx(r_di.logdet, abs=1e-9)
    assert r_re.logdet == pytest.approx(r_np.logdet, abs=1e-9)
    assert r_re.stats["n_evals"] == r_di.stats["n_evals"] == r_np.stats["n_evals"]
    assert r_ck.stats["max_abs_err_exact"] <= 1e-9
    assert len(r_re.chosen) == len(set(r_re.chosen)) <= l_loc
    assert -r_re.logdet == pytest.approx(
        uncertainty(g, [others[i] for i in r_re.chosen], [n - 1]), abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(graphs, st.integers(0, 4), st.floats(0.0, 1.0), st.integers(1, 5))
def test_compiled_budgeted_with_base_equals_numpy(spec: tuple[int, int], n_base: int,
                                                  frac: float, H: int) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.3)
    others = list(range(1, n))              # node 0 is the gauge anchor
    n_base = min(n_base, len(others) - 1)
    W, wa = g.weight_matrix(others), g.weight_to_set(others, [0])
    rng = np.random.default_rng(seed)
    costs = rng.uniform(1.0, 3.0, size=len(others))
    budget = frac * costs[n_base:].sum()
    kw = {"costs": costs, "budget": budget, "H": H, "l_thr": 3}
    r_re = grow(W, wa, n_base, mode="exact", engine="numba", **kw)
    r_di = grow(W, wa, n_base, mode="off", engine="numba", **kw)
    r_np = grow(W, wa, n_base, mode="exact", engine="numpy", **kw)
    assert r_re.logdet == pytest.approx(r_np.logdet, abs=1e-9)
    assert r_re.logdet == pytest.approx(r_di.logdet, abs=1e-9)
    assert costs[r_re.chosen].sum() <= budget + 1e-9
    assert all(i >= n_base for i in r_re.chosen)
    free = np.concatenate([np.arange(n_base), np.asarray(r_re.chosen, dtype=int)])
    want = np.linalg.slogdet(reduced_from_weights(W, wa, free))[1] if free.size else 0.0
    assert r_re.logdet == pytest.approx(want, abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(graphs, st.integers(1, 5))
def test_compiled_lazy_anchors_equal_numpy(spec: tuple[int, int], l_f: int) -> None:
    n, seed = spec
    g = random_graph(n + 4, seed, extra=0.4)
    ids = list(range(n + 4))
    k, free, pool = ids[-1], ids[4:-1], ids[:4]
    if not free:
        return
    W, wa = g.weight_matrix(free), g.weight_to_set(free, [k])
    A = reduced_from_weights(W, wa, np.arange(len(free)))
    Wfp = g.weight_block(free, pool)
    c_nb, gain_nb, st_nb = lazy_greedy_anchors(A, Wfp, l_f, engine="numba")
    c_np, gain_np, _ = lazy_greedy_anchors(A, Wfp, l_f, engine="numpy")
    assert st_nb["engine"] == "numba"
    assert gain_nb == pytest.approx(gain_np, abs=1e-9)
    assert sorted(c_nb) == sorted(c_np)
    fixed = [pool[i] for i in c_nb]
    assert -uncertainty(g, free, [k]) + gain_nb == pytest.approx(
        -uncertainty(g, free, [k, *fixed]), abs=1e-9)


def test_engine_numba_refuses_unsupported_modes() -> None:
    W = np.array([[0.0, 2.0], [2.0, 0.0]])
    with pytest.raises(ValueError, match="engine 'numba'"):
        grow(W, np.array([1.0, 0.0]), 0, max_add=1, mode="approx", engine="numba")


def test_numpy_fallback_without_numba() -> None:
    """ADAPTSLAM_NO_NUMBA: the kernels report unavailable and grow() runs the numpy path."""
    code = ("import numpy as np; from slam.selection import kernels; "
            "from slam.selection.greedy import grow; assert not kernels.AVAILABLE; "
            "W = np.array([[0., 2.], [2., 0.]]); "
            "r = grow(W, np.array([1., 0.]), 0, max_add=2); "
            "assert r.stats['engine'] == 'numpy' and sorted(r.chosen) == [0, 1]; print('ok')")
    env = {**os.environ, "ADAPTSLAM_NO_NUMBA": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


@settings(max_examples=15, deadline=None)
@given(graphs, st.integers(1, 4), st.integers(1, 3))
def test_compiled_bruteforce_problem1_equals_numpy(spec: tuple[int, int], l_loc: int,
                                                   l_f: int) -> None:
    from types import SimpleNamespace

    from slam.selection.base import get_policy

    n, seed = spec
    g = random_graph(n + 5, seed, extra=0.3)
    ids = list(range(n + 5))
    k, cands, pool = ids[-1], ids[5:-1], ids[:5]
    cfg = SimpleNamespace(bruteforce_max_combinations=10**6)
    got = {}
    for compiled in (True, False):
        bf = get_policy("bruteforce", cfg)
        bf.compiled = compiled
        got[compiled] = bf.select_local(g, k, cands, pool, l_loc, l_f)
    assert got[True].unc == pytest.approx(got[False].unc, abs=1e-9)
    assert got[True].stats["n_combinations"] == got[False].stats["n_combinations"]
    assert len(got[True].local) - 1 <= l_loc and len(got[True].fixed) <= l_f
