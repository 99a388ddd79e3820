"""Upload replay on a recorded-graph stream: below the keyframe rate Problem 2 grows one
connected region from the first keyframe, which trails the device; fresh candidates (a
horizon) or a recency rule follow it. Bad recorded graphs get one error naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from adaptslam.config import SelectionConfig
from experiments.upload_replay import load_stream, markdown, replay, stream_from_obj
from slam.selection import get_policy


def _two_rooms(n: int = 60, cut_w: int = 20) -> dict:
    """Recorded-graph JSON: keyframes every 0.5 s; ids < n/2 and ≥ n/2 each covisible with
    their 5 nearest predecessors (300 − 40 d shared points), one weak edge across the cut."""
    half = n // 2
    edges = [[i - d, i, 300 - 40 * d] for i in range(n) for d in range(1, 6)
             if i - d >= 0 and (i - d < half) == (i < half)]
    edges.append([half - 1, half, cut_w])
    return {"version": 1, "min_covis_weight": 15, "nodes": list(range(n)), "edges": edges,
            "keyframes": [{"id": i, "t_s": 100.0 + 0.5 * i, "covis": {}} for i in range(n)]}


def _run(policy: str, horizon: float | None = None, fraction: float = 0.3):
    s = stream_from_obj(_two_rooms())
    return replay(s, get_policy(policy, SelectionConfig()), fraction=fraction,
                  horizon_s=horizon, name=policy)


def test_problem2_grows_one_region_that_trails_and_a_horizon_follows() -> None:
    """fraction 0.3: AdaptSLAM uploads a connected region from the first keyframe, so its edge
    map ends near 0.3 × 29.5 s, half the keyframes > 5 s from it; with a 5 s horizon it
    follows the device, as DropOldest does; with the whole rate nothing is left behind."""
    stuck, fresh, newest = _run("adaptslam"), _run("adaptslam", 5.0), _run("drop_oldest")
    assert stuck.uploaded == fresh.uploaded == newest.uploaded == 18
    assert stuck.last_edge_kf_s < 10.0 and stuck.far_share > 0.4
    assert fresh.last_edge_kf_s > 20.0 and newest.last_edge_kf_s > 28.0
    assert fresh.mean_trail_s < stuck.mean_trail_s / 2
    full = _run("adaptslam", fraction=1.0)
    assert full.uploaded == 60 and full.far_share == 0.0


def test_the_table_names_every_run() -> None:
    md = markdown([_run("adaptslam"), _run("adaptslam", 5.0)], 0.3)
    assert "| adaptslam | – |" in md and "| adaptslam | 5.0 |" in md


@pytest.mark.parametrize(("obj", "field"), [
    ({"version": 2, "keyframes": []}, "version-1"),
    ({"version": 1, "keyframes": [], "edges": []}, "'nodes'"),
    ({"version": 1, "keyframes": [{"id": 0}], "nodes": [0]}, "keyframes[0]"),
    ({"version": 1, "keyframes": [{"id": 0, "t_s": 1.0}], "nodes": [0], "edges": [[0]]},
     "edges[0]"),
])
def test_bad_recorded_graphs_name_the_field(obj: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        stream_from_obj(obj, "g.json")


def test_unreadable_file_is_named(tmp_path: Path) -> None:
    p = tmp_path / "g.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match=r"g\.json"):
        load_stream(p)
    p.write_text(json.dumps(_two_rooms()))
    assert len(load_stream(p).ids) == 60


def test_bad_replay_settings_are_refused() -> None:
    s = stream_from_obj(_two_rooms())
    for kw in ({"fraction": 0.0}, {"fraction": 1.5}, {"fraction": 0.3, "window_s": 0.0},
               {"fraction": 0.3, "horizon_s": -1.0}):
        with pytest.raises(ValueError, match="fraction must be"):
            replay(s, get_policy("adaptslam"), **kw)


def test_cli_prints_one_table_per_fraction(tmp_path: Path, capsys: pytest.CaptureFixture
                                           ) -> None:
    from adaptslam.cli import main

    p = tmp_path / "g.json"
    p.write_text(json.dumps(_two_rooms()))
    assert main(["upload-replay", str(p), "--fraction", "0.3", "1", "--horizon-s", "0", "5",
                 "--policies", "adaptslam", "drop_oldest"]) == 0
    out = capsys.readouterr().out
    assert out.count("Upload replay:") == 2 and out.count("| adaptslam |") == 4
    assert main(["upload-replay", str(tmp_path / "missing.json")]) == 2
    assert "missing.json" in capsys.readouterr().out
