"""Characterisation behind docs/paper-reproduction-fig6.md: on a temporal covisibility chain
(weights by id distance as measured in the Fig. 6 uploads) whose first 41 keyframes are on the
edge with gaps, Problem 2 as written (every keyframe not on the edge is a candidate) makes
AdaptSLAM and ORBBuf fill gaps behind the edge map's frontier rather than extend it; Random
and DropOldest reach the newer keyframes. This is why their edge maps stall in Fig. 5/6."""

from __future__ import annotations

import pytest

from adaptslam.config import SelectionConfig
from slam.selection import get_policy
from slam.uncertainty import PoseGraph

SHARED_BY_ID_DISTANCE = {1: 470, 2: 390, 3: 320, 4: 270, 5: 230, 6: 190, 7: 175, 8: 150,
                         9: 130, 10: 120}   # median shared points, Fig. 6 AdaptSLAM foot1 run


def _chain(n: int) -> PoseGraph:
    g = PoseGraph(imu_weight=500.0, min_covis_weight=15)
    for i in range(n):
        g.add_keyframe(i)
        for d, w in SHARED_BY_ID_DISTANCE.items():
            if i - d >= 0:
                g.set_covisibility(i, i - d, w)
    return g


@pytest.mark.parametrize("spacing", [2, 3, 5])
def test_objective_policies_fill_gaps_behind_the_frontier(spacing: int) -> None:
    n, frontier = 120, 40
    g = _chain(n)
    edge = list(range(0, frontier + 1, spacing))
    cands = [k for k in range(n) if k not in edge]
    sizes = dict.fromkeys(range(n), 40_000)
    picks = {name: get_policy(name, SelectionConfig()).select_upload(
        g, cands, edge, sizes, 3 * 40_000.0) for name in ("adaptslam", "orbbuf", "drop_oldest")}
    assert all(len(p) == 3 for p in picks.values()), picks
    assert max(picks["adaptslam"]) < frontier and max(picks["orbbuf"]) < frontier, picks
    assert min(picks["drop_oldest"]) > frontier, picks
