"""The device's command line in both run-trace.sh paths realises the run: POLICY is both the
local-map and the upload policy (`--policy` alone sets only run.policy, so every compose run
once uploaded with AdaptSLAM whatever POLICY said), SEED is the trial's seed, and a sweep's
extra overrides (DEVICE_SETS) reach the device. The compose command is parsed by the device's
own argument parser and config loader."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
from pathlib import Path

import yaml

from adaptslam.config import config_from_dict
from device import cli as device_cli

ROOT = Path(__file__).resolve().parents[1]


def _device_argv(env: dict[str, str]) -> list[str]:
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text(encoding="utf-8"))
    cmd = doc["services"]["device"]["command"]

    def sub(a: str) -> str:       # ${VAR:-default} as compose substitutes it
        return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m[1], m[2]), str(a))

    return [sub(a) for a in cmd]


def _device_config(argv: list[str]):
    assert argv[:2] == ["adaptslam", "run"], argv[:2]
    parser = argparse.ArgumentParser()
    device_cli.register(parser.add_subparsers())
    args = parser.parse_args(argv[1:])
    return config_from_dict({}, device_cli._overrides(args))


def test_compose_device_runs_the_run_policy_seed_and_sets(tmp_path: Path) -> None:
    argv = _device_argv({"ADAPTSLAM_POLICY": "random", "ADAPTSLAM_SEED": "3",
                         "ADAPTSLAM_RUN_ID": "r1"})
    i = argv.index("--set-file")
    assert argv[i + 1] == "/results/r1/device-sets.txt"      # stack.py writes it there
    sets = tmp_path / "device-sets.txt"
    sets.write_text("# comment\n\nupload.candidate_horizon_s=10\n")
    argv[i + 1] = str(sets)
    cfg = _device_config(argv)
    assert cfg.run.policy == "random" and cfg.upload.policy == "random"
    assert cfg.run.seed == 3 and cfg.selection.seed == 3      # the trial's seed, not always 0
    assert cfg.upload.candidate_horizon_s == 10.0


def test_a_bad_set_file_names_file_and_line(tmp_path: Path) -> None:
    import pytest

    f = tmp_path / "s.txt"
    f.write_text("upload.policy=random\nnot an override\n")
    with pytest.raises(ValueError, match=r"s\.txt:2: expected KEY=VALUE"):
        device_cli.read_set_file(f)
    with pytest.raises(ValueError, match="cannot read"):
        device_cli.read_set_file(tmp_path / "missing.txt")


def _recorded_run_argv(tmp_path: Path, extra_env: dict[str, str]) -> list[str]:
    """run-trace.sh's NO_DOCKER path with recording binaries: the `adaptslam run` it issues
    (the real run is the smoke test's job)."""
    log = tmp_path / "argv.log"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in ("adaptslam", "python"):
        exe = bin_dir / name
        exe.write_text(f'#!/bin/sh\nfor a in "$@"; do printf "%s\\037" "$a"; done >> "{log}"\n'
                       f'echo >> "{log}"\n')
        exe.chmod(0o755)
    env = dict(os.environ, NO_DOCKER="1", ADAPTSLAM_BIN=str(bin_dir),
               ADAPTSLAM_RESULTS=str(tmp_path / "results"), RUN_ID="t", **extra_env)
    p = subprocess.run(["scripts/run-trace.sh", "foot1", "V102", "orbbuf", "stereo"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    calls = [ln.split("\037")[:-1] for ln in log.read_text().splitlines()]
    return next(["adaptslam", *c] for c in calls if c[:1] == ["run"])


def test_in_process_path_runs_the_run_policy_seed_and_sets(tmp_path: Path) -> None:
    argv = _recorded_run_argv(tmp_path, {
        "SEED": "2", "DEVICE_SETS": "upload.candidate_horizon_s=10\n\nselection.H=3"})
    cfg = _device_config(argv)
    assert cfg.run.policy == "orbbuf" and cfg.upload.policy == "orbbuf"
    assert cfg.run.seed == 2 and cfg.selection.seed == 2
    assert cfg.upload.candidate_horizon_s == 10.0 and cfg.selection.H == 3


def test_bad_seed_or_sets_are_refused_before_running(tmp_path: Path) -> None:
    for env, what in (({"SEED": "x1"}, "SEED must be"),
                      ({"DEVICE_SETS": "no-equals-sign"}, "DEVICE_SETS: expected KEY=VALUE")):
        p = subprocess.run(["scripts/run-trace.sh", "foot1", "V102", "orbbuf", "stereo"],
                           cwd=ROOT, env=dict(os.environ, NO_DOCKER="1", **env),
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and what in p.stderr, p.stderr


def test_stack_refuses_a_bad_device_set_before_creating_the_run(tmp_path: Path) -> None:
    import sys

    p = subprocess.run([sys.executable, "scripts/stack.py", "--run-id", "x", "--trace", "foot1",
                        "--sequence", "V102", "--policy", "adaptslam", "--mode", "stereo",
                        "--shared", str(tmp_path), "--cache", str(tmp_path), "--results",
                        str(tmp_path / "res"), "--device-set", "oops"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--device-set expects KEY=VALUE" in p.stderr, p.stderr
    assert not (tmp_path / "res").exists()
