"""BruteForce Problem 2: exact on the searched set (against an independent enumeration of the
global-map objective), the Schur elimination of the map interior changes nothing, the
restricted search covers the candidates nearest the map, bad config is one clear error."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adaptslam.config import ConfigError, SelectionConfig, config_from_dict
from slam.selection import get_policy
from slam.selection.adaptslam import upload_problem
from slam.selection.bruteforce_upload import exhaustive_upload, nearest_to_map
from slam.selection.graphgen import RunModel, grow_graph
from slam.uncertainty import DisconnectedError, uncertainty


def _glob(g, gauge: int, base: list[int], sel) -> float:
    try:
        return -uncertainty(g, [*base, *sel], [gauge])
    except DisconnectedError:
        return -math.inf


def _best(g, gauge, base, pool, sizes, room) -> float:
    return max(_glob(g, gauge, base, s) for r in range(len(pool) + 1)
               for s in itertools.combinations(pool, r) if sum(sizes[c] for c in s) <= room)


def _instance(seed: int, n: int = 70, n_edge: int = 55, inertial: bool = False):
    g = grow_graph(RunModel(n_keyframes=n, laps=1.5, seed=seed, inertial=inertial))
    rng = np.random.default_rng(seed)
    cands = list(range(n_edge, n))
    sizes = {c: int(rng.integers(20_000, 60_000)) for c in cands}
    return g, cands, list(range(n_edge)), sizes


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 2**16), st.floats(0.15, 0.7), st.booleans())
def test_exact_on_the_searched_set_with_the_interior_eliminated(seed, share, inertial) -> None:
    """A 55-keyframe map (most of it interior to the candidates) and 10 candidates: the
    pick's objective equals the best feasible subset by direct enumeration."""
    g, cands, edge, sizes = _instance(seed, n=65, inertial=inertial)
    budget = share * sum(sizes.values())
    gauge, prefix, base, pool, room = upload_problem(g, cands, edge, sizes, budget)
    assert gauge is not None and not prefix and len(pool) >= 2
    interior = [b for b in base if not set(g.neighbors(b)) & set(pool)]
    assert len(interior) > len(base) // 2           # the Schur elimination is exercised
    pick = exhaustive_upload(g, gauge, base, pool, sizes, room)
    assert sum(sizes[c] for c in pick) <= room
    assert _glob(g, gauge, base, pick) == pytest.approx(_best(g, gauge, base, pool, sizes, room),
                                                        abs=1e-7)


def test_restricted_search_covers_the_candidates_nearest_the_map() -> None:
    """15 candidates (32768 subsets) with a 256-subset cap: the policy searches the 8 nearest
    the map and returns their best feasible subset; nothing is refused."""
    g, cands, edge, sizes = _instance(3)
    budget = 0.4 * sum(sizes.values())
    pol = get_policy("bruteforce", SelectionConfig(bruteforce_upload_max_subsets=256))
    pick = pol.select_upload(g, cands, edge, sizes, budget)
    gauge, _, base, pool, room = upload_problem(g, cands, edge, sizes, budget)
    near = nearest_to_map(g, [gauge, *base], pool)[:8]
    assert pick and set(pick) <= set(near) and sum(sizes[c] for c in pick) <= budget
    assert _glob(g, gauge, base, pick) == pytest.approx(_best(g, gauge, base, near, sizes, room),
                                                        abs=1e-7)
    hops_first = nearest_to_map(g, [gauge, *base], pool)
    assert set(hops_first[:len(near)]) == set(near) and sorted(hops_first) == sorted(pool)


def test_nearest_to_map_orders_by_hops_then_weight_then_age() -> None:
    from slam.uncertainty import PoseGraph
    g = PoseGraph()
    for i in range(6):
        g.add_keyframe(i)
    g.set_covisibility(0, 1, 20)
    g.set_covisibility(0, 2, 50)         # 2 before 1: heavier to the map
    g.set_covisibility(0, 3, 20)         # 3 ties 1 on weight: 1 is older
    g.set_covisibility(3, 4, 90)         # 4 is two hops away
    assert nearest_to_map(g, [0], [4, 3, 2, 1, 5]) == [2, 1, 3, 4, 5]   # 5: unreachable


def test_upload_cap_below_two_is_one_config_error() -> None:
    with pytest.raises(ConfigError, match="bruteforce_upload_max_subsets"):
        config_from_dict({"selection": {"bruteforce_upload_max_subsets": 1}})
