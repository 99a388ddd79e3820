"""slam.uncertainty: pose graph bookkeeping, Unc vs a dense slogdet reference, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from selection_graphs import dense_reduced, random_graph

from slam.uncertainty import (
    KRONECKER_DIM,
    DisconnectedError,
    PoseGraph,
    pose_uncertainty,
    uncertainty,
)

graphs = st.tuples(st.integers(2, 12), st.integers(0, 2**31 - 1))


def test_weights_are_summed_and_thresholded() -> None:
    g = PoseGraph(imu_weight=500.0, min_covis_weight=15)
    for i in range(3):
        g.add_keyframe(i, imu_to_previous=True)
    g.set_covisibility(0, 1, 40)
    g.set_covisibility(0, 2, 10)              # below threshold: no edge
    assert g.weight(0, 1) == 540.0            # IMU + covisibility
    assert g.weight(1, 2) == 500.0
    assert g.weight(0, 2) == 0.0 and 2 not in g.neighbors(0)
    g.add_covisibility(0, 2, 5)               # 15 shared points: now an edge
    assert g.weight(0, 2) == 15.0 and g.covisibility(0, 2) == 15
    g.set_covisibility(0, 1, 0)
    assert g.weight(0, 1) == 500.0
    assert g.ids() == [0, 1, 2] and len(g) == 3 and 1 in g


def test_remove_keyframe_reconnects_imu() -> None:
    g = PoseGraph()
    for i in range(4):
        g.add_keyframe(i, imu_to_previous=True)
    g.set_covisibility(1, 3, 30)
    g.remove_keyframe(2)
    assert g.has_imu_edge(1, 3) and g.weight(1, 3) == 530.0
    assert 2 not in g and g.ids() == [0, 1, 3]
    g.add_keyframe(7, imu_to_previous=True)   # previous = newest remaining (3)
    assert g.has_imu_edge(3, 7)


@settings(max_examples=40, deadline=None)
@given(graphs, st.data())
def test_unc_equals_dense_slogdet(spec: tuple[int, int], data: st.DataObject) -> None:
    n, seed = spec
    g = random_graph(n, seed)
    nodes = list(range(n))
    n_anchor = data.draw(st.integers(1, n - 1))
    perm = np.random.default_rng(seed).permutation(nodes).tolist()
    anchors, free = perm[:n_anchor], perm[n_anchor:]
    sign, ref = np.linalg.slogdet(dense_reduced(g, free, anchors))
    assert sign > 0
    assert uncertainty(g, free, anchors) == pytest.approx(-ref, abs=1e-9, rel=1e-12)
    assert pose_uncertainty(g, free, anchors) == pytest.approx(-KRONECKER_DIM * ref, rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(graphs, st.integers(1, 300))
def test_adding_an_edge_never_increases_unc(spec: tuple[int, int], w: int) -> None:
    n, seed = spec
    g = random_graph(n, seed, extra=0.2, imu=False)
    rng = np.random.default_rng(seed + 1)
    free = [int(x) for x in rng.permutation(n)[: max(1, n - 1)]]
    anchors = [i for i in range(n) if i not in free]
    before = uncertainty(g, free, anchors)
    a, b = (int(x) for x in rng.choice(n, 2, replace=False))
    g.add_covisibility(a, b, w)
    assert uncertainty(g, free, anchors) <= before + 1e-12


def test_component_with_hop_limit() -> None:
    g = PoseGraph()
    for i in range(6):
        g.add_keyframe(i, imu_to_previous=True)      # chain 0-1-2-3-4-5
    assert g.component([0], range(6)) == set(range(6))
    assert g.component([0], range(6), max_hops=2) == {0, 1, 2}
    assert g.component([0], [1, 3, 4]) == {0, 1}    # 2 not allowed: 3, 4 unreachable


def test_disconnected_node_is_named() -> None:
    g = PoseGraph()
    for i in range(4):
        g.add_keyframe(i)
    g.set_covisibility(0, 1, 20)
    g.set_covisibility(2, 3, 20)             # {2, 3} has no path to anchor 0
    with pytest.raises(DisconnectedError) as e:
        uncertainty(g, [1, 2, 3], [0])
    assert e.value.node in (2, 3) and "not connected" in str(e.value)
    assert isinstance(e.value, ValueError)
    with pytest.raises(DisconnectedError):
        uncertainty(g, [1], [])               # no anchor at all
    assert uncertainty(g, [], [0]) == 0.0


def test_bad_input() -> None:
    g = PoseGraph()
    g.add_keyframe(0)
    g.add_keyframe(1)
    with pytest.raises(ValueError, match="keyframe 5"):
        uncertainty(g, [5], [0])
    with pytest.raises(ValueError, match="≥ 0"):
        g.set_covisibility(0, 1, -3)
    with pytest.raises(ValueError, match="itself"):
        g.set_covisibility(0, 0, 3)
    with pytest.raises(ValueError, match="already"):
        g.add_keyframe(1)
    with pytest.raises(ValueError, match="both free and anchored"):
        uncertainty(g, [0, 1], [1])
    with pytest.raises(ValueError):
        PoseGraph(imu_weight=-1.0)
    with pytest.raises(ValueError, match="not in the pose graph"):
        g.weight(0, 9)
