"""Report on a fixture run (real ground truth + perturbation + synthetic telemetry), the
multi-run comparison report, and the `adaptslam report` CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from eval_fixtures import euroc_groundtruth, write_euroc_like_run

from adaptslam.cli import main
from evaluation.ate import ate_rmse, read_tum
from evaluation.metrics import write_jsonl
from evaluation.report import write_run_report, write_runs_report
from evaluation.store import ResultsStore
from evaluation.synthetic import synthetic_telemetry


@pytest.fixture(scope="module")
def gt():
    return euroc_groundtruth("V1_01_easy")


def test_run_report_from_run_dir(gt, tmp_path: Path) -> None:
    run = tmp_path / "dev-out"
    write_euroc_like_run(run, gt, sigma_m=0.02, seed=4)
    write_jsonl(run / "telemetry.jsonl", synthetic_telemetry(gt, duration_s=20.0, seed=4))
    db = tmp_path / "r.sqlite"
    res = write_run_report(run, db=db, gt=gt, rrd=False,
                           extra_meta={"sweep": "fig6", "seed": 4.0})
    expect = ate_rmse(gt, read_tum(run / "trajectory.txt"))
    assert res["metrics"]["ate_rmse"] == (pytest.approx(expect["rmse_m"], abs=1e-12), "m")
    for key in ("trajectory", "ate_over_time", "latency", "link", "report"):
        assert Path(res["files"][key]).stat().st_size > 1000, key
    md = (run / "report.md").read_text()
    assert "| ate_rmse |" in md and "| tracking |" in md and "trajectory.png" in md
    assert res["metrics"]["kf_uploaded_fraction"][0] > 0
    with ResultsStore(db) as st:
        row = st.get_run(res["run_id"])
        assert (row["sequence"], row["policy"], row["seed"]) == ("V101", "adaptslam", 4)
        assert row["extra"]["sweep"] == "fig6"
        assert st.metrics(res["run_id"])["ate_rmse"][0] == pytest.approx(expect["rmse_m"])
    assert json.loads((run / "metrics.json").read_text())["ate_rmse"]["unit"] == "m"


def test_ground_truth_found_from_sequence_name(gt, tmp_path: Path) -> None:
    run = tmp_path / "dev-out"
    write_euroc_like_run(run, gt, sigma_m=0.01, seed=1)
    res = write_run_report(run, rrd=False)            # gt from summary.json "V101"
    assert res["metrics"]["ate_rmse"][0] == pytest.approx(0.01 * 3 ** 0.5, rel=0.1)
    assert res["status"] == "complete"
    assert res["notes"] == ["latency from summary.json (no telemetry)"]
    assert res["metrics"]["latency.local_map_total.mean"] == (153.0, "ms")
    assert "| local_map_total | 40 | 153 |" in (run / "report.md").read_text()


def test_runs_report_table_and_plots(gt, tmp_path: Path, capsys) -> None:
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for i, (policy, lat) in enumerate([("adaptslam", 160.0), ("random", 130.0),
                                            ("orbslam3", 550.0)] * 2):
            rid = st.add_run({"sequence": "V102", "policy": policy, "mode": "stereo",
                              "trace": "foot1", "seed": i, "git_rev": "x"})
            st.add_metrics(rid, {"ate_rmse": (0.05 + 0.01 * i, "m"),
                                 "latency.local_map_total.mean": (lat + i, "ms"),
                                 "latency.local_map_total.std": (20.0, "ms")})
    res = write_runs_report(db, tmp_path / "rep")
    assert res["runs"] == 6
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Table I" in md and "| orbslam3 | 553.5±20.0 |" in md
    assert (tmp_path / "rep" / "ate_by_policy.png").stat().st_size > 1000
    assert (tmp_path / "rep" / "latency_by_policy.png").stat().st_size > 1000
    assert "adaptslam" in capsys.readouterr().out


def test_cli_report(gt, tmp_path: Path, capsys) -> None:
    run = tmp_path / "dev-out"
    write_euroc_like_run(run, gt, sigma_m=0.02, seed=2)
    db = tmp_path / "r.sqlite"
    assert main(["report", "--run-dir", str(run), "--db", str(db), "--no-rrd",
                 "--run-id", "r1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["run_id"] == "r1"
    assert main(["report", "--db", str(db), "--runs", "r1", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "report.md").is_file()
    assert main(["report", "--db", str(db), "--runs", "nope"]) == 2
    assert main(["report", "--run-dir", str(tmp_path / "missing")]) == 2
    (run / "summary.json").write_text("{bad")
    assert main(["report", "--run-dir", str(run), "--db", str(db), "--no-rrd"]) == 2
    assert "summary.json:1" in capsys.readouterr().err
