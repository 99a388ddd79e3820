"""Selection policies: constraints, optimality (brute force), approximation guarantees,
Problem 4 submodularity, seeded Random, bad input."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from selection_graphs import random_graph

from adaptslam.config import SelectionConfig
from slam.selection import FIXED_RULE_ORBSLAM3, POLICY_MODULES, get_policy
from slam.selection.bruteforce import TooManyCombinationsError
from slam.selection.greedy import lazy_greedy_anchors
from slam.selection.reuse import logdet_or_ninf
from slam.uncertainty import DisconnectedError, uncertainty

graphs = st.tuples(st.integers(4, 11), st.integers(0, 2**31 - 1))


def _split(n: int, seed: int, n_pool: int) -> tuple[int, list[int], list[int]]:
    """k = newest, pool = n_pool oldest, candidates = the rest."""
    return n - 1, list(range(n_pool)), list(range(n_pool, n - 1))


def _local_logdet(g, k: int, k_loc, fixed) -> float:
    try:
        return -uncertainty(g, list(k_loc), [k, *fixed])
    except DisconnectedError:
        return -math.inf


@settings(max_examples=15, deadline=None)
@given(graphs, st.integers(0, 4), st.integers(1, 5), st.integers(0, 3), st.data())
def test_every_policy_respects_constraints(spec, n_pool, l_loc, l_f, data) -> None:
    n, seed = spec
    n_pool = min(n_pool, n - 2)
    g = random_graph(n, seed, extra=0.3)
    k, pool, cands = _split(n, seed, n_pool)
    rng = np.random.default_rng(seed)
    sizes = {i: int(rng.integers(100, 1000)) for i in range(n)}
    budget = float(data.draw(st.integers(0, 3000)))
    on_edge = pool
    ids = set(g.ids())
    for name in POLICY_MODULES:
        pol = get_policy(name, SelectionConfig())
        sel = pol.select_local(g, k, cands, pool, l_loc, l_f)
        assert sel.local[0] == k and set(sel.local[1:]) <= set(cands)
        assert set(sel.fixed) <= ids and not set(sel.fixed) & set(sel.local)
        if name != "orbslam3":
            assert len(sel.local) <= l_loc + 1 and len(sel.fixed) <= l_f
            if pool:
                assert set(sel.fixed) <= set(pool)
        if not pool or name == "orbslam3":
            assert sel.fixed_rule == FIXED_RULE_ORBSLAM3
        if sel.unc is not None:
            assert sel.unc == pytest.approx(uncertainty(g, sel.local[1:], [k, *sel.fixed]),
                                            abs=1e-9)
        up = pol.select_upload(g, [*cands, k], on_edge, sizes, budget)
        assert len(set(up)) == len(up) and set(up) <= set([*cands, k])
        if name == "orbslam3":
            assert sorted(up) == sorted([*cands, k])        # uploads everything
        else:
            assert sum(sizes[i] for i in up) <= budget


@settings(max_examples=12, deadline=None)
@given(st.tuples(st.integers(4, 8), st.integers(0, 2**31 - 1)), st.integers(1, 3),
       st.integers(1, 2))
def test_bruteforce_is_optimal_and_bounds_adaptslam(spec, l_loc, l_f) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.4)
    k, pool, cands = _split(n, seed, 2)
    bf = get_policy("bruteforce").select_local(g, k, cands, pool, l_loc, l_f)
    # independent exhaustive reference over all K_loc (|.| ≤ l_loc), K_fixed (|.| ≤ l_f)
    best = -math.inf
    for r in range(l_loc + 1):
        for kl in itertools.combinations(cands, r):
            for rf in range(l_f + 1):
                for kf in itertools.combinations(pool, rf):
                    best = max(best, _local_logdet(g, k, kl, kf))
    assert -bf.unc == pytest.approx(best, abs=1e-9)
    ad = get_policy("adaptslam").select_local(g, k, cands, pool, l_loc, l_f)
    assert ad.unc >= bf.unc - 1e-9
    # upload: brute force vs independent enumeration of the global-map objective
    rng = np.random.default_rng(seed)
    sizes = {i: int(rng.integers(1, 5)) for i in range(n)}
    budget = 6.0
    up_c = list(range(2, n))
    up_bf = get_policy("bruteforce").select_upload(g, up_c, [0, 1], sizes, budget)
    up_ad = get_policy("adaptslam").select_upload(g, up_c, [0, 1], sizes, budget)

    def glob(sel) -> float:
        try:
            return -uncertainty(g, [1, *sel], [0])
        except DisconnectedError:
            return -math.inf
    ref = max(glob(s) for r in range(len(up_c) + 1) for s in itertools.combinations(up_c, r)
              if sum(sizes[i] for i in s) <= budget)
    assert glob(up_bf) == pytest.approx(ref, abs=1e-9)
    assert glob(up_ad) <= ref + 1e-9


def _anchor_instance(seed: int, m: int = 6, p: int = 7):
    rng = np.random.default_rng(seed)
    g = random_graph(m + p + 1, seed, extra=0.45)
    k, free, pool = m + p, list(range(m)), list(range(m, m + p))
    A = g.reduced_laplacian(free, [k])
    if not set(free) <= g.component([k], free):
        A = A + np.eye(m) * 10.0        # keep the instance well-posed (as if tied to k)
    Wfp = np.array([[g.weight(a, f) for f in pool] for a in free])
    del rng
    return A, Wfp


def _f(A: np.ndarray, Wfp: np.ndarray, S) -> float:
    M = A.copy()
    M[np.diag_indices_from(M)] += Wfp[:, list(S)].sum(axis=1)
    return logdet_or_ninf(M) - logdet_or_ninf(A)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4))
def test_greedy_anchors_reach_1_minus_1_over_e(seed: int, l_f: int) -> None:
    A, Wfp = _anchor_instance(seed)
    chosen, gain, _ = lazy_greedy_anchors(A, Wfp, l_f)
    assert gain == pytest.approx(_f(A, Wfp, chosen), abs=1e-9)
    opt = max(_f(A, Wfp, S) for S in itertools.combinations(range(Wfp.shape[1]), l_f))
    assert gain >= (1 - 1 / math.e) * opt - 1e-9
    # lazy evaluation must equal plain (non-lazy) greedy
    plain: list[int] = []
    for _ in range(l_f):
        rest = [f for f in range(Wfp.shape[1]) if f not in plain]
        gains = [_f(A, Wfp, [*plain, f]) - _f(A, Wfp, plain) for f in rest]
        if not rest or max(gains) <= 1e-12:
            break
        plain.append(rest[int(np.argmax(gains))])
    assert gain == pytest.approx(_f(A, Wfp, plain), abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_problem4_objective_monotone_submodular(seed: int) -> None:
    A, Wfp = _anchor_instance(seed)
    rng = np.random.default_rng(seed)
    p = Wfp.shape[1]
    for _ in range(20):
        Y = [int(i) for i in np.flatnonzero(rng.random(p) < 0.5)]
        X = [y for y in Y if rng.random() < 0.5]
        rest = [x for x in range(p) if x not in Y]
        if not rest:
            continue
        x = int(rng.choice(rest))
        gx = _f(A, Wfp, [*X, x]) - _f(A, Wfp, X)
        gy = _f(A, Wfp, [*Y, x]) - _f(A, Wfp, Y)
        assert _f(A, Wfp, Y) >= _f(A, Wfp, X) - 1e-12        # monotone
        assert gx >= gy - 1e-9 and gy >= -1e-12               # diminishing returns


def test_seeded_random_is_reproducible() -> None:
    g = random_graph(12, 3)
    cfg = SelectionConfig(seed=42)
    runs = []
    for _ in range(2):
        pol = get_policy("random", cfg)
        runs.append([(pol.select_local(g, 11, list(range(2, 11)), [0, 1], 4, 1).local,
                      pol.select_upload(g, list(range(2, 12)), [0, 1],
                                        dict.fromkeys(range(12), 10), 55.0))
                     for _ in range(3)])
    assert runs[0] == runs[1]


def test_empty_pool_uses_orbslam3_rule() -> None:
    g = random_graph(10, 5)
    for name in POLICY_MODULES:
        sel = get_policy(name).select_local(g, 9, list(range(9)), [], 3, 2)
        assert sel.fixed_rule == FIXED_RULE_ORBSLAM3
        assert not set(sel.fixed) & set(sel.local)
        for f in sel.fixed:       # fixed = covisible with a local keyframe
            assert any(g.weight(f, x) > 0 for x in sel.local)


def test_disconnected_candidates_are_not_chosen() -> None:
    g = random_graph(6, 1)
    for i in (10, 11):
        g.add_keyframe(i)
    g.set_covisibility(10, 11, 50)          # an island, not connected to k = 5
    for name in POLICY_MODULES:
        sel = get_policy(name).select_local(g, 5, [0, 1, 2, 3, 10, 11], [4], 6, 1)
        assert not {10, 11} & set(sel.local)


def test_bad_input_raises_clear_errors() -> None:
    g = random_graph(6, 2)
    pol = get_policy("adaptslam")
    with pytest.raises(ValueError, match="candidates: keyframe 99"):
        pol.select_local(g, 5, [0, 99], [], 3, 1)
    with pytest.raises(ValueError, match="new_kf"):
        pol.select_local(g, 77, [0], [], 3, 1)
    with pytest.raises(ValueError, match="anchor_pool: keyframe 42"):
        pol.select_local(g, 5, [0], [42], 3, 1)
    with pytest.raises(ValueError, match="l_loc"):
        pol.select_local(g, 5, [0], [], -1, 1)
    with pytest.raises(ValueError, match="both a candidate"):
        pol.select_local(g, 5, [0, 1], [1], 3, 1)
    with pytest.raises(ValueError, match="budget_bytes"):
        pol.select_upload(g, [1, 2], [0], {1: 5, 2: 5}, -1.0)
    with pytest.raises(ValueError, match="sizes"):
        pol.select_upload(g, [1, 2], [0], {1: 5}, 10.0)
    with pytest.raises(ValueError, match="on_edge: keyframe 50"):
        pol.select_upload(g, [1, 2], [50], {1: 5, 2: 5}, 10.0)
    with pytest.raises(ValueError, match="≥ 0"):
        g.set_covisibility(0, 1, -5)
    with pytest.raises(ValueError, match="unknown selection policy"):
        get_policy("nope", SelectionConfig())


@pytest.mark.parametrize("cap", [100, 400])
def test_bruteforce_restricts_to_the_nearest_keyframes_within_the_cap(cap: int) -> None:
    g = random_graph(12, 4)
    full = get_policy("bruteforce", SelectionConfig(bruteforce_max_combinations=10**7))
    whole = full.select_local(g, 11, list(range(2, 11)), [0, 1], 4, 1)
    small = get_policy("bruteforce", SelectionConfig(bruteforce_max_combinations=cap))
    sel = small.select_local(g, 11, list(range(2, 11)), [0, 1], 4, 1)
    assert whole.stats["n_combinations"] > cap >= sel.stats["n_combinations"] > 0
    assert (sel.stats["searched"] < sel.stats["component"] == 9
            or len(sel.stats["searched_anchor_ids"]) < len(whole.stats["searched_anchor_ids"]))
    ids, anchors = sel.stats["searched_ids"], sel.stats["searched_anchor_ids"]
    ref = full.select_local(g, 11, ids, anchors, 4, 1) if anchors else None
    if ref is not None:                    # exact on the searched set
        assert (sel.local, sel.fixed) == (ref.local, ref.fixed)
    else:                                  # no anchor searched: Problem 3 on the candidates
        p3 = full.select_local(g, 11, ids, [], 4, 1)
        assert sel.local == p3.local and sel.fixed == []


def test_bruteforce_refuses_with_the_count() -> None:
    g = random_graph(12, 4)
    pol = get_policy("bruteforce", SelectionConfig(bruteforce_max_combinations=100,
                                                   bruteforce_restrict=False))
    with pytest.raises(TooManyCombinationsError, match=r"needs \d+ combinations.*100"):
        pol.select_local(g, 11, list(range(2, 11)), [0, 1], 4, 1)
    with pytest.raises(ValueError, match=r"2\^\d+ subsets"):
        pol.select_upload(g, list(range(2, 12)), [0, 1], dict.fromkeys(range(12), 1), 5.0)


def test_upload_unequal_sizes_best_single() -> None:
    """One huge-gain keyframe that alone fills the budget beats many cheap weak ones."""
    from slam.uncertainty import PoseGraph
    g = PoseGraph()
    for i in range(5):
        g.add_keyframe(i)
    g.set_covisibility(0, 1, 1000)           # 1: big gain, big size
    for i in (2, 3, 4):
        g.set_covisibility(0, i, 2)          # weak, cheap
    sizes = {1: 100, 2: 34, 3: 33, 4: 33}
    up = get_policy("adaptslam").select_upload(g, [1, 2, 3, 4], [0], sizes, 100.0)
    assert up == [1]


def test_upload_schur_reduction_is_exact() -> None:
    """A large on-edge map is reduced to its boundary first; the choice must not change."""
    from slam.selection import adaptslam as ad
    from slam.selection.graphgen import RunModel, grow_graph
    g = grow_graph(RunModel(n_keyframes=140, laps=2.0, seed=5))
    edge, cands = list(range(100)), list(range(100, 140))
    rng = np.random.default_rng(1)
    sizes = {c: int(rng.integers(20_000, 60_000)) for c in cands}
    budget = 0.4 * sum(sizes.values())
    picked = ad.budgeted_upload(g, cands, edge, sizes, budget, H=5, l_thr=30, mode="exact")
    old = ad.SCHUR_MIN_BASE
    try:
        ad.SCHUR_MIN_BASE = 10**9                       # no reduction
        plain = ad.budgeted_upload(g, cands, edge, sizes, budget, H=5, l_thr=30, mode="exact")
    finally:
        ad.SCHUR_MIN_BASE = old
    assert picked == plain and sum(sizes[c] for c in picked) <= budget


def _chain(n: int):
    """Chain 0..n-1: edges i–i+1 (weight 50) and i–i+2 (weight 30)."""
    from slam.uncertainty import PoseGraph

    g = PoseGraph(min_covis_weight=1)
    for i in range(n):
        g.add_keyframe(i)
    for i in range(n - 1):
        g.set_covisibility(i, i + 1, 50)
        if i + 2 < n:
            g.set_covisibility(i, i + 2, 30)
    return g


def test_fixed_fallback_when_no_anchor_touches_the_local_map() -> None:
    """selection.fixed_fallback (ablation): the edge's keyframes (pool = {0}) are far behind the
    local map of k = 9 in a chain, so every policy but ORB-SLAM3's (whose rule ignores the pool)
    fixes nothing; the fallback then fixes the
    ORB-SLAM3 covisible keyframes of that same local map. A selection that fixes a keyframe is
    left as it is."""
    from slam.selection.base import FIXED_FALLBACK_SUFFIX, with_fixed_fallback

    g = _chain(10)
    for name in POLICY_MODULES:
        sel = get_policy(name).select_local(g, 9, [7, 8], [0], 2, 2)
        if name == "orbslam3":      # its rule ignores the pool: nothing to fall back from
            assert sel.fixed == [6, 5] and with_fixed_fallback(g, sel, 2) is sel
            continue
        assert sel.fixed == [], (name, sel.fixed)
        fb = with_fixed_fallback(g, sel, 2)
        assert fb.local == sel.local and fb.fixed, name
        assert fb.fixed_rule == sel.fixed_rule + FIXED_FALLBACK_SUFFIX
        assert not set(fb.fixed) & set(fb.local) and set(fb.fixed) <= {5, 6}
        assert fb.unc is not None and fb.stats["n_fixed"] == len(fb.fixed)
        near = get_policy(name).select_local(g, 9, [7, 8], [6], 2, 2)     # 6 touches 7, 8
        assert near.fixed == [6] and with_fixed_fallback(g, near, 2) is near


def test_pool_minus_local_lets_a_left_out_neighbour_of_k_be_fixed() -> None:
    """selection.anchor_pool = "minus-local" (ablation): k = 9's neighbours 7, 8 are both on
    the edge (K_g,user = 0..8 minus 8, i.e. 0..7), l_loc = 1. With the covisible rule the pool
    is K_g,user minus k's neighbours (0..6), so 7 cannot be fixed even when K_loc = [8] leaves
    it out; re-chosen from K_g,user minus K_loc, every policy fixes 7 and 6 (all that touch
    {9, 8}), keeps its K_loc, and labels the rule."""
    from slam.selection.base import POOL_MINUS_LOCAL_SUFFIX, with_pool_minus_local

    g = _chain(10)
    k_g_user = list(range(8))
    for name in POLICY_MODULES:
        if name == "orbslam3":              # its fixed rule ignores the pool
            continue
        pol = get_policy(name, SelectionConfig())
        sel = pol.select_local(g, 9, [7, 8], list(range(7)), 1, 2)
        out = with_pool_minus_local(pol, g, sel, k_g_user, 2)
        assert out.local == sel.local, name
        assert not set(out.fixed) & set(out.local) and set(out.fixed) <= set(k_g_user)
        if sel.local == [9, 8]:
            assert sel.fixed == [6], (name, sel.fixed)
            assert sorted(out.fixed) == [6, 7], (name, out.fixed)
            assert out.fixed_rule == sel.fixed_rule + POOL_MINUS_LOCAL_SUFFIX
            assert out.stats["pool_minus_local"] == "applied"
            assert out.unc is not None and out.unc < sel.unc
        else:                                   # K_loc = [7]: 7 is local, 5 and 6 fixed
            assert sorted(out.fixed) == [5, 6], (name, out.fixed)


class _ShrinkingPolicy:
    """A policy that drops a local keyframe when asked again (tests the guard)."""

    name = "shrinking"

    def select_local(self, graph, new_kf, candidates, anchor_pool, l_loc, l_f):
        from slam.selection.base import covisible_fixed, finish_local

        k_loc = list(candidates)[: max(0, l_loc - 1) if len(candidates) < 3 else l_loc]
        fixed = covisible_fixed(graph, [new_kf, *k_loc], anchor_pool, l_f)
        return finish_local(graph, new_kf, k_loc, fixed, "test")


def test_pool_minus_local_keeps_the_selection_when_the_policy_changes_k_loc() -> None:
    from slam.selection.base import with_pool_minus_local

    g = _chain(10)
    pol = _ShrinkingPolicy()
    sel = pol.select_local(g, 9, [6, 7, 8], [0, 1, 2, 3, 4, 5], 3, 2)
    assert sel.local == [9, 6, 7, 8]
    out = with_pool_minus_local(pol, g, sel, list(range(9)), 2)     # asks with 3 candidates
    assert out.local == sel.local and out.stats["pool_minus_local"] == "applied"
    sel2 = pol.select_local(g, 9, [7, 8], [0, 1, 2, 3, 4, 5], 2, 2)  # first call: [8] dropped
    out2 = with_pool_minus_local(pol, g, sel2, list(range(9)), 2)
    assert out2 is sel2 and out2.stats["pool_minus_local"] == "local-changed"


@settings(max_examples=15, deadline=None)
@given(st.tuples(st.integers(5, 9), st.integers(0, 2**31 - 1)), st.integers(1, 3),
       st.integers(1, 2))
def test_pool_minus_local_bruteforce_fixes_the_best_anchors(spec, l_loc, l_f) -> None:
    """BruteForce re-asked with the chosen K_loc fixes the best ≤ l_f anchors of K_g,user
    minus K_loc (exhaustive reference); every policy keeps the constraints."""
    from slam.selection.base import with_pool_minus_local

    n, seed = spec
    g = random_graph(n, seed, extra=0.4)
    k = n - 1
    nbs = set(g.neighbors(k))
    k_g_user = list(range(n - 1))[: n // 2 + 1]                     # the oldest on the edge
    cands = [c for c in range(n - 1) if c in nbs]
    pool = [a for a in k_g_user if a not in nbs]
    for name in POLICY_MODULES:
        pol = get_policy(name, SelectionConfig())
        sel = pol.select_local(g, k, cands, pool, l_loc, l_f)
        out = with_pool_minus_local(pol, g, sel, k_g_user, l_f)
        assert set(out.local) == set(sel.local)
        if name != "orbslam3":
            assert set(out.fixed) <= set(k_g_user) - set(out.local) and len(out.fixed) <= l_f
        if name != "bruteforce" or out is sel or len(sel.local) < 2:
            continue
        wide = [a for a in k_g_user if a not in set(sel.local)]
        best = max(_local_logdet(g, k, sel.local[1:], F) for r in range(l_f + 1)
                   for F in itertools.combinations(wide, r))
        assert _local_logdet(g, k, out.local[1:], out.fixed) == pytest.approx(best, abs=1e-7)
