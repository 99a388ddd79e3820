"""Sweep snapshots (experiments.snapshot): `--snapshot-at REV` finds an exported snapshot by
revision prefix and records the full revision, as `--snapshot` does, so more trials pool
with the first ones in the report (its sections are per revision)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from adaptslam.paths import PROJECT_ROOT
from experiments.snapshot import CODE_REV_ENV, find_snapshot, snapshot_at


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


def test_snapshot_at_exports_a_known_commit_on_a_new_machine(tmp_path: Path) -> None:
    """A later session (a new machine, no exported snapshots) continues a sweep at the
    revision of its first trials: the commit is exported from git."""
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()
    folder, rev = snapshot_at(tmp_path, head[:9])
    assert rev == head and folder == tmp_path / head[:12]
    assert (folder / "adaptslam" / "cli.py").is_file()
    with pytest.raises(ValueError, match="git knows no commit"):
        snapshot_at(tmp_path, "fedcba9876")


def test_two_sweeps_exporting_one_revision_at_once_both_get_it(tmp_path: Path) -> None:
    """Two sweeps started together on a new machine export the same commit side by side; the
    loser of the rename uses the winner's folder instead of failing."""
    from concurrent.futures import ThreadPoolExecutor

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, check=True).stdout.strip()
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda _: snapshot_at(tmp_path, head[:9]), range(4)))
    assert all(g == (tmp_path / head[:12], head) for g in got)
    assert [p.name for p in tmp_path.iterdir()] == [head[:12]]     # no temp folder left


def test_a_snapshot_sweep_resumes_only_its_own_revision(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Run ids carry the snapshot's revision: a store holding trials of revision A (e.g.
    imported from docs/results) neither counts them nor lets revision B overwrite them."""
    from evaluation.store import ResultsStore
    from experiments import runner
    from experiments.sweeps import get_sweep

    specs = get_sweep("fig3").expand(trials=1)[:3]
    monkeypatch.setenv(CODE_REV_ENV, "a" * 40)
    ids_a = [runner.run_id(s) for s in specs]
    assert ids_a[0] == f"{specs[0].key}-{'a' * 12}"
    with ResultsStore(tmp_path / "r.sqlite") as st:
        st.add_run({**runner.store_meta(specs[0]), "status": "complete"})
        todo, skip = runner.plan(specs, st)
        assert [s.key for s in skip] == [specs[0].key] and len(todo) == 2
        monkeypatch.setenv(CODE_REV_ENV, "b" * 40)
        todo, skip = runner.plan(specs, st)
        assert not skip and len(todo) == 3
        assert runner.run_id(specs[0]) != ids_a[0]
