"""Selection benchmark plumbing (quick, tiny), generator, recorded-graph loader, presets."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from adaptslam.config import SelectionConfig, load_config
from slam.selection.graphgen import RunModel, graph_from_json_obj, grow_graph
from slam.selection.presets import as_cli_overrides, authors_code, preset_overrides


def test_generator_grows_a_connected_inertial_run_with_revisits() -> None:
    g = grow_graph(RunModel(n_keyframes=120, laps=2.0, seed=3))
    assert len(g) == 120 and g.ids() == list(range(120))
    assert all(g.has_imu_edge(i, i + 1) for i in range(119))
    assert g.component([0], g.ids()) == set(range(120))
    loops = [(a, b) for a, b, _ in g.edges() if b - a > 40]    # revisits one lap later
    assert loops
    assert grow_graph(RunModel(n_keyframes=120, laps=2.0, seed=3), upto=50).ids() == list(
        range(50))


def test_recorded_graph_json(tmp_path: Path) -> None:
    obj = {"keyframes": [3, 5, 9], "covisibility": [[3, 5, 40], [5, 9, 20], [3, 9, 2]],
           "imu": [[3, 5]], "min_covis_weight": 15}
    g = graph_from_json_obj(obj)
    assert g.weight(3, 5) == 540.0 and g.weight(5, 9) == 20.0 and g.weight(3, 9) == 0.0
    g2 = graph_from_json_obj([[0, 1, 30], [1, 2, 25]])
    assert g2.ids() == [0, 1, 2]
    with pytest.raises(ValueError, match=r"rec.json: covisibility\[0\]"):
        graph_from_json_obj({"covisibility": [[0, 1]]}, "rec.json")
    with pytest.raises(ValueError, match=r"rec\.json"):
        graph_from_json_obj({"keyframes": [0, 1], "covisibility": [[0, 7, 3]]}, "rec.json")


def test_recorded_graph_from_adaptslam_run(tmp_path: Path) -> None:
    """The `adaptslam run --record-graph` format (keyframe stream + final nodes/edges)."""
    from device.run import graph_json
    from slam.uncertainty import PoseGraph

    src = PoseGraph(imu_weight=500.0, min_covis_weight=15)
    for i in (0, 1, 2, 4):
        src.add_keyframe(i, imu_to_previous=i > 0)
    src.set_covisibility(0, 2, 30)
    src.set_covisibility(1, 4, 10)          # below min_covis_weight: no edge
    log = [{"id": i, "t_s": 0.1 * i, "event": "ok", "imu_to_previous": i > 0,
            "covis": {}} for i in (0, 1, 2, 3, 4)]          # 3 was culled later
    obj = json.loads(json.dumps(graph_json(src, log, "stereo-inertial", 500.0, 15)))
    g = graph_from_json_obj(obj, "run.json")
    assert g.ids() == [0, 1, 2, 4]
    assert g.weight(0, 1) == 500.0 and g.weight(0, 2) == 30.0 and g.weight(2, 4) == 500.0
    assert g.weight(1, 4) == 0.0
    with pytest.raises(ValueError, match="nodes"):
        graph_from_json_obj({"keyframes": [{"id": 0}]}, "run.json")


def test_authors_code_preset_applies_to_the_config() -> None:
    ov = authors_code()
    assert ov["reuse"] == "off" and ov["imu_weight"] == 50.0 and ov["l_f_stereo"] == 9
    cfg = load_config(None, as_cli_overrides("authors-code"))
    assert cfg.selection.l_thr == 1_000_000 and cfg.selection.reuse == "off"
    SelectionConfig(**preset_overrides("authors-code"))
    with pytest.raises(ValueError, match="unknown selection preset"):
        preset_overrides("nope")


def test_bench_quick_on_a_recorded_graph(tmp_path: Path, capsys) -> None:
    """The benchmark runs end to end on a small recorded graph and reports its keys."""
    from slam.selection import bench

    g = grow_graph(RunModel(n_keyframes=90, laps=1.5, seed=1))
    obj = {"keyframes": g.ids(), "imu": [[i, i + 1] for i in range(89)],
           "covisibility": [[a, b, g.covisibility(a, b)] for a, b, _ in g.edges()
                            if g.covisibility(a, b)], "min_covis_weight": 15}
    f = tmp_path / "graph.json"
    f.write_text(json.dumps(obj))
    res = bench.run(SimpleNamespace(json=False, quick=True, graph=str(f), tiny=True))
    for key in ("reuse_speedup", "reuse_max_abs_err", "adaptslam_over_bruteforce_unc_gap",
                "ms_per_selection"):
        assert key in res
    assert res["reuse_max_abs_err"] <= 1e-9
    assert "adaptslam" in res["ms_per_selection"]
    assert "selection benchmark" in capsys.readouterr().out
