"""Problem 2 with candidates split into components not connected to the edge's map."""

import pytest

from adaptslam.config import SelectionConfig
from slam.selection import get_policy
from slam.uncertainty import PoseGraph


def _graph() -> PoseGraph:
    g = PoseGraph(imu_weight=500.0, min_covis_weight=1)
    for i in range(6):
        g.add_keyframe(i)
    g.set_covisibility(0, 1, 50)
    g.set_covisibility(1, 2, 40)
    g.set_covisibility(3, 4, 60)   # 3-5: a segment with no path to the map {0, 1}
    g.set_covisibility(4, 5, 30)
    g.set_covisibility(3, 5, 20)
    return g


def test_budget_is_used_across_disconnected_components() -> None:
    pol = get_policy("adaptslam", SelectionConfig())
    sizes = {i: 100 for i in range(6)}
    out = pol.select_upload(_graph(), [2, 3, 4, 5], [0, 1], sizes, 250.0)
    assert 2 in out                    # the map's own candidate first
    assert len(out) == 2               # 250 B of budget: two 100 B keyframes fit
    assert sum(sizes[c] for c in out) <= 250
    assert out[1] in {3, 4, 5}


def test_connected_only_case_is_unchanged() -> None:
    pol = get_policy("adaptslam", SelectionConfig())
    sizes = {i: 100 for i in range(6)}
    assert pol.select_upload(_graph(), [2], [0, 1], sizes, 250.0) == [2]
    assert pol.select_upload(_graph(), [2, 3, 4, 5], [0, 1], sizes, 50.0) == []


@pytest.mark.parametrize("name", ["adaptslam", "bruteforce"])
def test_a_segment_alone_is_still_uploaded(name: str) -> None:
    """No candidate in the map's segment (every new keyframe after a tracking reset): the old
    loop stopped there and uploaded nothing, window after window (V102 fig5: 4 of 223)."""
    pol = get_policy(name, SelectionConfig())
    sizes = {i: 100 for i in range(6)}
    out = pol.select_upload(_graph(), [3, 4, 5], [0, 1], sizes, 250.0)
    assert len(out) == 2 and set(out) <= {3, 4, 5}
    assert 3 in out                    # its oldest keyframe anchors the segment
    # next window: 3 is on the edge and anchors its segment; 4 and 5 fit the budget
    assert sorted(pol.select_upload(_graph(), [4, 5], [0, 1, 3], sizes, 250.0)) == [4, 5]
    assert pol.select_upload(_graph(), [4, 5], [0, 1, 3], sizes, 150.0) == [4]   # stronger
