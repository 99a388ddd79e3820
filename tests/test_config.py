"""Configuration: paper defaults, YAML + overrides, clear errors naming the field."""

from pathlib import Path

import pytest

from adaptslam.config import Config, ConfigError, config_from_dict, load_config
from adaptslam.paths import shared_root


def test_defaults_are_the_papers_parameters() -> None:
    cfg = Config()
    assert (cfg.selection.H, cfg.selection.l_thr, cfg.selection.imu_weight) == (5, 30, 500.0)
    assert cfg.local_map_sizes("stereo") == (10, 9)
    assert cfg.local_map_sizes("stereo-inertial") == (25, 10)


def test_yaml_and_overrides(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("selection:\n  H: 3\nlink:\n  share: 0.5\n")
    cfg = load_config(p, ["selection.l_thr=10", "run.mode=stereo-inertial"])
    assert (cfg.selection.H, cfg.selection.l_thr, cfg.link.share) == (3, 10, 0.5)
    assert cfg.run.mode == "stereo-inertial"


@pytest.mark.parametrize(
    ("values", "field"),
    [
        ({"selection": {"H": 0}}, "selection.H"),
        ({"selection": {"H": "five"}}, "selection.H"),
        ({"selection": {"nope": 1}}, "selection.nope"),
        ({"link": {"share": 2.0}}, "link.share"),
        ({"run": {"mode": "mono"}}, "run.mode"),
        ({"run": {"policy": "best"}}, "run.policy"),
        ({"edge_map": {"loop_min_spread": -0.1}}, "edge_map.loop_min_spread"),
        ({"edge_map": {"loop_guided": "yes"}}, "edge_map.loop_guided"),
        ({"edge_map": {"loop_top": 3}}, "edge_map.loop_top"),
    ],
)
def test_bad_values_name_the_field(values: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config_from_dict(values)


def test_bad_yaml_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("selection: [unclosed\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        load_config(p)


def test_shared_root_env_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ADAPTSLAM_SHARED", str(tmp_path))
    assert shared_root() == tmp_path.resolve()
    monkeypatch.setenv("ADAPTSLAM_SHARED", str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="missing"):
        shared_root()


def test_edge_map_fields_are_map_params() -> None:
    """Every edge_map field names a MapParams field of the same type; unset means its default."""
    import dataclasses
    import typing

    from adaptslam.config import EdgeMapConfig
    from edge.global_map import MapParams

    defaults = MapParams()
    hints = typing.get_type_hints(MapParams)
    for f in dataclasses.fields(EdgeMapConfig):
        assert f.name in hints, f.name
        assert typing.get_type_hints(EdgeMapConfig)[f.name] == hints[f.name] | None, f.name
        assert getattr(EdgeMapConfig(), f.name) is None
        assert hasattr(defaults, f.name)
    assert Config().edge_map.overrides() == {}
    cfg = load_config(None, ["edge_map.loop_max_depth_bias_px=0.15", "edge_map.loop_guided=false"])
    assert cfg.edge_map.overrides() == {"loop_max_depth_bias_px": 0.15, "loop_guided": False}
    assert cfg.to_dict()["edge_map"]["loop_max_depth_bias_px"] == 0.15
