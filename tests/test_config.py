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
