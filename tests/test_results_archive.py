"""Results archive (evaluation.archive): sweep runs carried across machines as JSON lines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from evaluation.archive import (
    ArchiveError,
    export_runs,
    export_sweep,
    import_runs,
    read_archive,
    record,
    sweep_files,
)
from evaluation.store import ResultsStore


def _store(path: Path, n: int, rev: str = "a" * 12) -> ResultsStore:
    st = ResultsStore(path)
    for i in range(n):
        rid = f"r{i:016x}-{rev}"
        st.add_run({"run_id": rid, "sequence": "V102", "policy": "adaptslam", "mode": "stereo",
                    "trace": "foot1", "seed": i, "sweep": "fig6", "spec": {"seed": i},
                    "code_rev": rev, "config": {"selection": {"l_loc": 10}},
                    "versions": {"numpy": "1"}, "git_rev": rev, "run_dir": f"/x/{rid}"})
        st.add_metrics(rid, {"ate_rmse": (0.05 + i / 100, "m"), "bytes_up": (None, "B")})
    return st


def test_export_then_import_on_a_new_machine_round_trips(tmp_path: Path) -> None:
    a = _store(tmp_path / "a.sqlite", 3)
    arch = tmp_path / "docs" / "fig6.jsonl"
    c = export_runs(a, arch, [r["run_id"] for r in a.runs()])
    assert (c.added, c.unchanged) == (3, 0)
    b = ResultsStore(tmp_path / "b.sqlite")
    c = import_runs(b, arch)
    assert c.added == 3 and not c.conflicts
    for r in a.runs():
        assert record(b, r["run_id"]) == record(a, r["run_id"])
    assert b.metrics(a.runs()[1]["run_id"])["ate_rmse"] == (0.05 + 1 / 100, "m")
    assert import_runs(b, arch).unchanged == 3         # idempotent


def test_export_merges_and_never_drops_lines(tmp_path: Path) -> None:
    """A later session's export keeps the earlier sessions' lines (other revisions)."""
    arch = tmp_path / "fig6.jsonl"
    old = _store(tmp_path / "old.sqlite", 2, rev="b" * 12)
    export_runs(old, arch, [r["run_id"] for r in old.runs()])
    new = _store(tmp_path / "new.sqlite", 2)
    ids = [r["run_id"] for r in new.runs()]
    assert export_runs(new, arch, ids).added == 2
    assert len(read_archive(arch)) == 4
    new.add_metrics(ids[0], {"ate_rmse": (0.5, "m")})
    c = export_runs(new, arch, ids)
    assert (c.replaced, c.unchanged) == (1, 1) and len(read_archive(arch)) == 4


def test_import_keeps_the_stores_run_on_conflict(tmp_path: Path) -> None:
    a = _store(tmp_path / "a.sqlite", 1)
    rid = a.runs()[0]["run_id"]
    arch = tmp_path / "f.jsonl"
    export_runs(a, arch, [rid])
    a.add_metrics(rid, {"ate_rmse": (9.0, "m")})
    assert import_runs(a, arch).conflicts == 1
    assert a.metrics(rid)["ate_rmse"] == (9.0, "m")


@pytest.mark.parametrize("bad, msg", [
    ("{not json", "not JSON"),
    (json.dumps({"archive_version": 2, "run": {}, "metrics": {}}), "archive_version 2"),
    (json.dumps({"archive_version": 1, "run": {"run_id": "x"}, "metrics": {}}), "run lacks"),
])
def test_a_malformed_line_names_file_and_line_and_imports_nothing(tmp_path: Path, bad: str,
                                                                  msg: str) -> None:
    a = _store(tmp_path / "a.sqlite", 2)
    arch = tmp_path / "f.jsonl"
    export_runs(a, arch, [r["run_id"] for r in a.runs()])
    arch.write_text(arch.read_text() + bad + "\n")
    b = ResultsStore(tmp_path / "b.sqlite")
    with pytest.raises(ArchiveError, match=rf"f\.jsonl:3: .*{msg}"):
        import_runs(b, arch)
    assert b.runs() == []


def test_bad_metric_value_is_rejected(tmp_path: Path) -> None:
    a = _store(tmp_path / "a.sqlite", 1)
    rec = record(a, a.runs()[0]["run_id"])
    rec["metrics"]["ate_rmse"] = ["0.1", "m"]
    p = tmp_path / "f.jsonl"
    p.write_text(json.dumps(rec) + "\n")
    with pytest.raises(ArchiveError, match=r"f\.jsonl:1: metric 'ate_rmse'"):
        read_archive(p)


def test_cli_export_writes_one_file_per_sweep_and_import_reads_them(tmp_path: Path) -> None:
    import subprocess
    import sys

    from adaptslam.paths import PROJECT_ROOT

    _store(tmp_path / "a.sqlite", 2).close()

    def cli(*a: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "adaptslam.cli", "results", *a],
                              cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60)

    p = cli("export", "--db", str(tmp_path / "a.sqlite"), "--out", str(tmp_path / "arch"))
    assert p.returncode == 0, p.stderr
    assert "2 runs added" in p.stdout
    assert (tmp_path / "arch" / f"fig6@{'a' * 12}.jsonl").is_file()
    p = cli("import", "--db", str(tmp_path / "b.sqlite"), "--out", str(tmp_path / "arch"))
    assert p.returncode == 0 and "2 runs added" in p.stdout, p.stderr
    (tmp_path / "bad.jsonl").write_text("{oops\n")
    p = cli("import", str(tmp_path / "bad.jsonl"), "--db", str(tmp_path / "b.sqlite"))
    assert p.returncode == 2 and "bad.jsonl:1: not JSON" in p.stderr


def test_export_sweep_splits_a_legacy_file_per_revision_and_loses_no_line(
        tmp_path: Path) -> None:
    """A legacy <sweep>.jsonl of two revisions plus new runs of a third: every line ends in
    its revision's file, the legacy file goes, and a second export changes nothing."""
    folder = tmp_path / "arch"
    old = _store(tmp_path / "old.sqlite", 2, rev="b" * 12)
    older = _store(tmp_path / "older.sqlite", 3, rev="c" * 12)
    export_runs(old, folder / "fig6.jsonl", [r["run_id"] for r in old.runs()])
    export_runs(older, folder / "fig6.jsonl", [r["run_id"] for r in older.runs()])
    new = _store(tmp_path / "new.sqlite", 2)
    ids = [r["run_id"] for r in new.runs()]
    c, files = export_sweep(new, folder, "fig6", ids)
    assert c.added == 2
    assert [f.name for f in files] == [f"fig6@{x * 12}.jsonl" for x in "abc"]
    assert not (folder / "fig6.jsonl").exists()
    assert [len(read_archive(f)) for f in files] == [2, 2, 3]
    assert {r["run"]["git_rev"] for r in read_archive(files[2])} == {"c" * 12}
    c, again = export_sweep(new, folder, "fig6", ids)
    assert (c.added, c.unchanged, again) == (0, 2, files)
    b = ResultsStore(tmp_path / "b.sqlite")
    assert sum(import_runs(b, f).added for f in sweep_files(folder, "fig6")) == 7


def test_export_sweep_refuses_a_malformed_legacy_file_and_keeps_it(tmp_path: Path) -> None:
    folder = tmp_path / "arch"
    folder.mkdir()
    (folder / "fig6.jsonl").write_text("{oops\n")
    new = _store(tmp_path / "new.sqlite", 1)
    with pytest.raises(ArchiveError, match=r"fig6\.jsonl:1: not JSON"):
        export_sweep(new, folder, "fig6", [r["run_id"] for r in new.runs()])
    assert (folder / "fig6.jsonl").read_text() == "{oops\n"
    assert list(folder.glob("fig6@*")) == []
