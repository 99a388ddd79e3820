"""Local-map window statistics (experiments.window_stats) against hand-counted records."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from adaptslam.paths import PROJECT_ROOT
from experiments.window_stats import (
    WindowFileError,
    markdown,
    read_windows,
    run_window_stats,
    window_stats,
)


def _rec(k: int, local: list[int], fixed: list[int], pts: int, obs: int,
         rejected: str = "", skipped: str = "") -> dict:
    return {"kf_id": k, "local": [k, *local], "fixed": fixed, "skipped": skipped, "error": "",
            "ba": {"n_points": pts, "n_observations": obs, "skipped": "", "rejected": rejected,
                   "iterations": 3, "initial_error": 2.0, "final_error": 1.0}}


RECS = [
    {"kf_id": 0, "local": [0], "fixed": [], "skipped": "", "error": "",
     "ba": {"n_points": 0, "n_observations": 0, "skipped": "one keyframe", "rejected": ""}},
    _rec(5, [4, 3], [1], 100, 300),
    _rec(6, [2, 1], [], 50, 100, rejected="stale"),
    _rec(7, [6], [], 10, 20, skipped="queued"),          # selection + BA not run
]


def test_stats_count_the_bas_that_ran() -> None:
    s = window_stats(RECS)
    assert (s["bas"], s["not_applied"]) == (2, 1)
    assert s["local_mean"] == 2 and s["fixed_mean"] == 0.5 and s["no_fixed_share"] == 0.5
    assert s["points_mean"] == 75 and s["obs_per_point"] == pytest.approx(400 / 150)
    assert s["prev_in_local"] == 0.5                    # 4 in 5's window, 5 not in 6's
    assert s["local_age_median"] == pytest.approx((1.5 + 4.5) / 2)


def test_no_ba_gives_nan_not_an_error() -> None:
    s = window_stats(RECS[:1])
    assert s["bas"] == 0 and math.isnan(s["points_mean"])


def _run(tmp: Path, recs: list[dict], policy: str, ate: float) -> Path:
    (tmp / "device").mkdir(parents=True)
    (tmp / "device" / "local_mapping.jsonl").write_text("".join(json.dumps(r) + "\n"
                                                                for r in recs))
    (tmp / "device" / "summary.json").write_text(json.dumps(
        {"policy": policy, "lost": 2, "ate": {"rmse_m": ate}}))
    (tmp / "spec.yaml").write_text(f"policy: {policy}\nseed: 3\nsweep: fig3\nl_loc: 10\n")
    return tmp


def test_run_folder_table_and_per_policy_means(tmp_path: Path) -> None:
    a = _run(tmp_path / "a", RECS, "adaptslam", 0.04)
    b = _run(tmp_path / "b", RECS[1:2], "adaptslam", 0.02)
    rows = [run_window_stats(a), run_window_stats(b)]
    assert rows[0]["seed"] == 3 and rows[0]["ate_rmse_m"] == 0.04
    per_run = markdown(rows)
    assert per_run.count("\n") == 3 and "| a | adaptslam | 3 | 0.0400 | 2 |" in per_run
    grouped = markdown(rows, by_policy=True)
    assert "fig3 adaptslam l_loc=10 (N = 2)" in grouped and "0.0300" in grouped


def test_bad_window_files_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(WindowFileError, match=r"no local_mapping\.jsonl"):
        run_window_stats(tmp_path)
    p = tmp_path / "local_mapping.jsonl"
    p.write_text(json.dumps(RECS[1]) + "\n{oops\n")
    with pytest.raises(WindowFileError, match=r"local_mapping\.jsonl:2: not JSON"):
        read_windows(p)
    p.write_text(json.dumps({"kf_id": "x"}) + "\n")
    with pytest.raises(WindowFileError, match=r":1: needs kf_id"):
        read_windows(p)
    cli = subprocess.run([sys.executable, "-m", "adaptslam.cli", "window-stats", str(tmp_path)],
                         cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2 and "needs kf_id" in cli.stderr
    good = _run(tmp_path / "good", RECS, "random", 0.03)
    cli = subprocess.run([sys.executable, "-m", "adaptslam.cli", "window-stats", str(good),
                          str(tmp_path / "empty")], cwd=PROJECT_ROOT, capture_output=True,
                         text=True, timeout=60)
    assert cli.returncode == 0 and "| good | random | 3 |" in cli.stdout
    assert "skipped" in cli.stderr and "empty" in cli.stderr
