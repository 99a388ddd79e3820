"""Sweep snapshots (experiments.snapshot): `--snapshot-at REV` finds an exported snapshot by
revision prefix and records the full revision, as `--snapshot` does, so more trials pool
with the first ones in the report (its sections are per revision)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from adaptslam.paths import PROJECT_ROOT
from experiments.snapshot import find_snapshot


def _fake(root: Path, name: str) -> None:
    (root / name / "adaptslam").mkdir(parents=True)
    (root / name / "adaptslam" / "cli.py").write_text("")


def test_find_snapshot_by_prefix_records_the_full_revision(tmp_path: Path) -> None:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()
    _fake(tmp_path, head[:12])
    _fake(tmp_path, "0123456789ab")
    (tmp_path / "fedcba987654").mkdir()              # an interrupted export: not a snapshot
    folder, rev = find_snapshot(tmp_path, head[:7])
    assert folder == tmp_path / head[:12] and rev == head
    assert find_snapshot(tmp_path, "0123456789ab")[1] == "0123456789ab"   # not a commit here
    with pytest.raises(ValueError, match=r"0 snapshots match.*have: "):
        find_snapshot(tmp_path, "fedcba9")
    with pytest.raises(ValueError, match="at least 7"):
        find_snapshot(tmp_path, "0123")


def test_sweep_rejects_both_snapshot_flags() -> None:
    p = subprocess.run([sys.executable, "-m", "adaptslam.cli", "sweep", "fig6", "--snapshot",
                        "--snapshot-at", "0123456"], cwd=PROJECT_ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode != 0 and "exclude each other" in p.stderr
