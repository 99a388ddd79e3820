"""Loop audit against ground truth (experiments.loop_audit): revisits found on a trajectory
that flies a circle twice; a loop across the circle counts false."""

from __future__ import annotations

import numpy as np

from evaluation.ate import PoseArrays, rot_to_quat
from experiments.loop_audit import AuditParams, audit_loops


def _two_laps(period_s: float = 20.0, dt: float = 0.05) -> PoseArrays:
    t = np.arange(0.0, 2 * period_s, dt)
    a = 2 * np.pi * t / period_s
    p = np.stack([2 * np.cos(a), 2 * np.sin(a), np.ones_like(a)], axis=1)
    R = np.zeros((t.size, 3, 3))
    R[:, 0, 0], R[:, 0, 1] = np.cos(a + np.pi / 2), -np.sin(a + np.pi / 2)
    R[:, 1, 0], R[:, 1, 1] = np.sin(a + np.pi / 2), np.cos(a + np.pi / 2)
    R[:, 2, 2] = 1.0
    return PoseArrays(t, p, rot_to_quat(R))


def test_revisits_are_the_second_lap_and_loops_are_judged_by_ground_truth() -> None:
    gt = _two_laps()
    kf_t = np.round(np.arange(0.0, 40.0, 1.0), 3)
    loops = [[2.0, 22.0],      # same place, one lap later: true
             [5.0, 35.0]]      # half a circle apart (4 m, 180°): false
    r = audit_loops(gt, kf_t, loops, AuditParams(gap_s=10.0, radius_m=0.5, angle_deg=20.0))
    assert r["keyframes"] == 40
    # every keyframe of the second lap (t = 20..39) has its twin exactly 20 s earlier
    assert r["revisit_queries"] == 20
    assert r["revisit_pairs"] == 20
    assert (r["true_loops"], r["false_loops"]) == (1, 1)
    assert r["queries_closed"] == 2         # 22 is a revisit query; so is 35 (a false loop)
    assert r["recall"] == 2 / 20 and r["precision"] == 0.5


def test_sparse_uploads_without_a_revisit_have_no_opportunity() -> None:
    gt = _two_laps()
    r = audit_loops(gt, [0.0, 1.0, 2.0, 25.0, 26.0], [], AuditParams(radius_m=0.5))
    assert r["revisit_queries"] == 0 and r["recall"] is None and r["precision"] is None


def test_coverage_of_uploads_that_stop_half_way() -> None:
    """Edge keyframes every 0.5 s over the first half of a 100 s trajectory: the second half's
    frames (beyond 5 s of the last one) are far; gaps are 0.5 s."""
    from experiments.loop_audit import upload_coverage

    frames = np.arange(0.0, 100.0, 0.05)
    c = upload_coverage(frames, np.arange(0.0, 50.0, 0.5))
    assert c["last_kf_s"] == 49.5 and c["gap_max_s"] == 0.5
    assert abs(c["far_frames"] - (100.0 - 54.5) / 100.0) < 0.01


def _write_tum(path, gt: PoseArrays, keep: np.ndarray) -> None:
    rows = [f"{t:.6f} {p[0]} {p[1]} {p[2]} {q[1]} {q[2]} {q[3]} {q[0]}"
            for t, p, q in zip(gt.t_s[keep], gt.p[keep], gt.q_wxyz[keep], strict=True)]
    path.write_text("\n".join(rows) + "\n")


def test_run_row_reads_a_run_folder_and_the_table_shows_what_uploaded(tmp_path) -> None:
    """A device output folder (summary.json, global_map.txt, trajectory.txt): the row carries
    the upload policy, the ATEs and the edge's share; the table has one line per run."""
    import json

    from experiments.loop_audit import markdown_table, run_row

    gt = _two_laps()
    d = tmp_path / "r123" / "device"
    d.mkdir(parents=True)
    _write_tum(d / "trajectory.txt", gt, np.arange(gt.t_s.size))
    _write_tum(d / "global_map.txt", gt, np.arange(0, gt.t_s.size // 2, 20))   # first lap
    (d / "summary.json").write_text(json.dumps({
        "policy": "orbbuf", "upload_policy": "random", "link": {"up_trace": "foot3"},
        "frames": 800, "dropped": 7, "keyframes": 80, "ate": {"rmse_m": 0.123},
        "edge_link": {"uploaded": 20, "resent": 2},
        "global_map": {"loop_t_s": [[1.0, 21.0]], "ate": {"rmse_m": 0.045}}}))
    r = run_row(d, gt)
    assert (r["run"], r["policy"], r["upload_policy"], r["trace"]) == (
        "r123", "orbbuf", "random", "foot3")
    assert (r["device_ate_m"], r["edge_map_ate_m"], r["acked"], r["made_keyframes"]) == (
        0.123, 0.045, 20, 80)
    assert r["coverage"]["last_kf_s"] < 20.0 and abs(r["coverage"]["far_frames"] - 0.4) < 0.01
    # a compose run's summary (older code) names no link: its stack record gives the trace
    s = json.loads((d / "summary.json").read_text())
    del s["link"]
    (d / "summary.json").write_text(json.dumps(s))
    (d.parent / "stack.json").write_text(json.dumps({"trace": "foot5"}))
    assert run_row(d, gt)["trace"] == "foot5"
    table = markdown_table([r, r]).splitlines()
    assert len(table) == 4 and table[0].count("|") == table[1].count("|") == table[2].count("|")
    assert "| r123 | foot3 | orbbuf (random) | 0.123 | 0.045 | 7 | 80 | 20 (25 %) | 2 |" \
        in table[2]


def test_stored_audit_travels_in_the_archive_and_reports_without_the_folder(tmp_path) -> None:
    """`results export` stores each edge run's audit with the run: after export → import on a
    'new machine' (run folder gone), the paper report's edge-map table still has the run."""
    import json
    import shutil

    from evaluation.archive import export_runs, import_runs
    from evaluation.store import ResultsStore
    from experiments.loop_audit import AUDIT_KEY, store_run_audits
    from experiments.paper_report import _audit_section, load_rows

    gt = _two_laps()
    d = tmp_path / "runs" / "k1" / "device"
    d.mkdir(parents=True)
    _write_tum(d / "trajectory.txt", gt, np.arange(gt.t_s.size))
    _write_tum(d / "global_map.txt", gt, np.arange(0, gt.t_s.size, 20))
    (d / "summary.json").write_text(json.dumps({
        "policy": "adaptslam", "upload_policy": "adaptslam", "keyframes": 40,
        "ate": {"rmse_m": 0.05}, "edge_link": {"uploaded": 40, "resent": 0},
        "global_map": {"loop_t_s": [[2.0, 22.0]], "ate": {"rmse_m": 0.02}}}))
    spec = {"sequence": "SYN", "policy": "adaptslam", "seed": 0, "edge": "zenoh",
            "constraint": {"kind": "bandwidth", "value": 40.0}, "upload_policy": "adaptslam"}
    old = ResultsStore(tmp_path / "old.sqlite")
    old.add_run({"run_id": "k1", "sequence": "SYN", "policy": "adaptslam", "seed": 0,
                 "status": "complete", "spec": spec, "sweep": "fig5", "source_dir": str(d)})
    old.add_metrics("k1", {"ate_rmse": (0.05, "m")})
    assert store_run_audits(old, groundtruth=lambda seq: gt) == (1, 0)
    assert store_run_audits(old, groundtruth=lambda seq: gt) == (0, 0)    # stored once
    assert old.metrics("k1") == {"ate_rmse": (0.05, "m")}                # metrics kept
    assert old.get_run("k1")["extra"][AUDIT_KEY]["row"]["true_loops"] == 1
    export_runs(old, tmp_path / "fig5.jsonl", ["k1"])
    shutil.rmtree(tmp_path / "runs")                                      # another machine
    new = ResultsStore(tmp_path / "new.sqlite")
    import_runs(new, tmp_path / "fig5.jsonl")
    table = "\n".join(_audit_section(load_rows(new)))
    assert "`k1` seed 0" in table and "| 0.050 | 0.020 |" in table and "1 runs" in table
    # a run whose folder is gone and that has no stored audit is counted, not silently dropped
    new.add_run({"run_id": "k2", "sequence": "SYN", "policy": "adaptslam", "seed": 1,
                 "status": "complete", "spec": {**spec, "seed": 1}, "sweep": "fig5",
                 "source_dir": str(d)})
    assert "1 without a stored audit or run folder here" in "\n".join(
        _audit_section(load_rows(new)))


def test_loops_with_recorded_poses_are_judged_by_pose() -> None:
    """A loop between far views is harmless when its relative pose is right; a loop between
    near views is wrong when its pose is off by 0.5 m (pose-based, not place-based)."""
    from evaluation.ate import quat_to_rot

    gt = _two_laps()

    def T_gt(ta: float, tb: float, shift_m: float = 0.0) -> list[float]:
        ia, ib = round(ta / 0.05), round(tb / 0.05)
        Ra, Rb = quat_to_rot(gt.q_wxyz[[ia, ib]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Ra.T @ Rb, Ra.T @ (gt.p[ib] - gt.p[ia])
        T[1, 3] += shift_m
        return T.ravel().tolist()

    kf_t = np.round(np.arange(0.0, 40.0, 1.0), 3)
    loops = [[2.0, 22.0], [5.0, 35.0], [3.0, 23.0]]
    poses = [T_gt(2.0, 22.0), T_gt(5.0, 35.0), T_gt(3.0, 23.0, shift_m=0.5)]
    r = audit_loops(gt, kf_t, loops, AuditParams(), poses)
    assert (r["true_loops"], r["false_loops"]) == (2, 1)       # by place
    assert r["wrong_loops"] == 1                               # by pose: only the shifted one
    assert abs(r["worst_loop_err_m"] - 0.5) < 1e-6 and r["worst_loop_err_deg"] < 1e-3
    assert audit_loops(gt, kf_t, loops, AuditParams())["wrong_loops"] is None
    assert audit_loops(gt, kf_t, loops, AuditParams(), poses[:2])["wrong_loops"] is None
