"""adaptslam.paths.atomic_write_*: concurrent writers of one file in one process."""

from __future__ import annotations

import threading
from pathlib import Path

from adaptslam.paths import atomic_write_text


def test_threads_writing_the_same_file_never_fail(tmp_path: Path) -> None:
    # sweep jobs are threads of one process: a pid-named temp file was shared by them, and
    # one job's rename failed (FileNotFoundError) when another had renamed it first
    target, errors = tmp_path / "const-80mbps.csv", []

    def write(i: int) -> None:
        try:
            for _ in range(100):
                atomic_write_text(target, f"t_s,mbps\n0,{i}\n")
        except OSError as e:
            errors.append(e)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert [p.name for p in tmp_path.iterdir()] == ["const-80mbps.csv"]   # no temp left
    assert target.read_text().startswith("t_s,mbps\n0,")
