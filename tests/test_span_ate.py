"""Common-span edge-map ATE (experiments.span_ate) against direct ATE computations."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from adaptslam.paths import PROJECT_ROOT
from evaluation.ate import PoseArrays, ate_rmse, write_tum
from experiments.span_ate import (
    SpanError,
    common_span,
    load_run,
    markdown,
    pair_rows,
    run_pairs,
    span_ate,
    summary,
    within,
)


def _gt(n: int = 400, dt: float = 0.1, t0: float = 1000.0) -> PoseArrays:
    """A smooth 3-D path, 10 Hz, identity orientation."""
    t = t0 + dt * np.arange(n)
    s = np.linspace(0.0, 4 * np.pi, n)
    p = np.stack([np.cos(s), np.sin(s), 0.1 * s], axis=1)
    return PoseArrays(t, p, np.tile([1.0, 0, 0, 0], (n, 1)))


def _drifting(gt: PoseArrays, idx: np.ndarray, rate: float, seed: int) -> PoseArrays:
    """gt's poses at idx with a position error growing linearly in time (rate m/s) + noise."""
    rng = np.random.default_rng(seed)
    sub = gt.subset(idx)
    age = (sub.t_s - gt.t_s[0])[:, None]
    err = rate * age * np.array([[1.0, -0.5, 0.3]]) + rng.normal(0, 1e-3, (len(idx), 3))
    return PoseArrays(sub.t_s.copy(), sub.p + err, sub.q_wxyz.copy())


def test_common_span_and_within() -> None:
    gt = _gt()
    a = gt.subset(np.arange(0, 200))
    b = gt.subset(np.arange(50, 400, 3))
    t0, t1 = common_span(a, b)
    assert (t0, t1) == (float(gt.t_s[50]), float(gt.t_s[199]))
    w = within(b, t0, t1)
    assert w.t_s.min() >= t0 and w.t_s.max() <= t1
    assert len(w) == len([x for x in b.t_s if t0 <= x <= t1])
    with pytest.raises(ValueError, match="empty"):
        common_span(a, a.subset(np.array([], int)))


def test_span_ate_equals_ate_of_the_subset() -> None:
    """span_ate = ate_rmse of the poses in the window, aligned on those alone (brute force)."""
    gt = _gt()
    est = _drifting(gt, np.arange(0, 400, 2), rate=0.002, seed=1)
    for t0, t1 in ((gt.t_s[0], gt.t_s[-1]), (gt.t_s[10], gt.t_s[150]),
                   (gt.t_s[200], gt.t_s[390])):
        idx = np.flatnonzero((est.t_s >= t0) & (est.t_s <= t1))
        want = ate_rmse(gt, est.subset(idx))["rmse_m"]
        got = span_ate(gt, est, t0, t1)
        assert got["n"] == idx.size
        assert got["rmse_m"] == pytest.approx(want, rel=1e-12)
    # fewer than three poses inside: no ATE
    few = span_ate(gt, est, gt.t_s[0], gt.t_s[3])
    assert np.isnan(few["rmse_m"]) and few["n"] == 2


def test_a_short_map_looks_better_until_compared_on_its_span() -> None:
    """Two maps with the same drift rate: the one covering half the run has the lower full ATE;
    on the common span the two agree within the noise."""
    gt = _gt()
    short = _drifting(gt, np.arange(0, 200), rate=0.004, seed=2)        # first half, dense
    long = _drifting(gt, np.arange(0, 400, 2), rate=0.004, seed=3)      # whole run, sparse
    from experiments.span_ate import pair_row

    r = pair_row(gt, short, long)
    assert r["a_full"] < 0.7 * r["b_full"]
    assert r["a_common"] == pytest.approx(r["b_common"], rel=0.1)
    assert r["t0"] == pytest.approx(0.0) and r["t1"] == pytest.approx(19.9)
    assert r["b_t1"] == pytest.approx(39.8)


def _run_dir(root: Path, name: str, traj: PoseArrays | None, **spec: object) -> Path:
    d = root / name
    (d / "device").mkdir(parents=True)
    base = {"sweep": "fig4", "sequence": "SYN", "mode": "stereo", "seed": 0,
            "policy": "adaptslam", "upload_policy": "adaptslam",
            "constraint": {"kind": "fraction", "trace": None, "value": 0.5}}
    base.update(spec)
    (d / "spec.yaml").write_text(yaml.safe_dump(base))
    if traj is not None:
        write_tum(d / "device" / "global_map.txt", traj)
    return d


def test_pairs_group_by_seed_and_skip_unpairable(tmp_path: Path) -> None:
    gt = _gt()
    dirs = []
    for seed in (0, 1):
        dirs.append(_run_dir(tmp_path, f"ra{seed}-abc123def456",
                             _drifting(gt, np.arange(0, 200), 0.004, seed), seed=seed))
        dirs.append(_run_dir(tmp_path, f"rb{seed}-abc123def456",
                             _drifting(gt, np.arange(0, 400, 2), 0.004, 10 + seed), seed=seed,
                             policy="orbbuf", upload_policy="orbbuf"))
    dirs.append(_run_dir(tmp_path, "rc2-abc123def456",      # no partner of seed 2
                         _drifting(gt, np.arange(0, 400, 2), 0.004, 5), seed=2))
    dirs.append(_run_dir(tmp_path, "rd3-abc123def456", None, seed=3))   # no edge map
    (tmp_path / "not-a-run").mkdir()
    dirs.append(tmp_path / "not-a-run")
    runs, skipped = run_pairs(dirs)
    assert len(runs) == 5
    assert len(skipped) == 2
    assert any("rd3-abc123def456: no global_map.txt" in m for m in skipped)
    assert any("not-a-run/spec.yaml: missing" in m for m in skipped)
    rows = pair_rows(runs, "adaptslam", "orbbuf", lambda seq: gt)
    assert [(r["seed"], r["a_run"], r["b_run"]) for r in rows] == [
        (0, "ra0-abc123def456", "rb0-abc123def456"), (1, "ra1-abc123def456", "rb1-abc123def456")]
    assert rows[0]["rev"] == "abc123def456" and rows[0]["constraint"] == "fraction=0.5"
    (s,) = summary(rows, "adaptslam", "orbbuf")
    assert s["paper"] == pytest.approx(0.27)                       # Fig. 4a's claim
    assert s["full"].value > 0.3                                   # short map "wins" ...
    assert abs(s["common"].value) < 0.15                           # ... not on its span
    assert s["full"].cells == 1 and s["full"].min_trials == 2
    # a verdict needs every sequence of the sweep, as in the report
    assert s["full_verdict"] == s["common_verdict"] == "insufficient data (0 of 5 sequences)"
    assert s["device"] is None                     # no summary.json: no device ATE
    md = markdown(rows, "adaptslam", "orbbuf")
    assert "| fig4 @abc123d | SYN | stereo | fraction=0.5 | 2 |" in md


def test_device_ate_is_read_beside_the_map(tmp_path: Path) -> None:
    d = _run_dir(tmp_path, "r1-abc", _gt().subset(np.arange(10)))
    (d / "device" / "summary.json").write_text(json.dumps({"ate": {"rmse_m": 0.0123}}))
    assert load_run(d).device_ate_m == pytest.approx(0.0123)
    (d / "device" / "summary.json").write_text("{not json")
    assert np.isnan(load_run(d).device_ate_m)


def test_load_run_names_the_bad_file(tmp_path: Path) -> None:
    d = _run_dir(tmp_path, "r1-abc", _gt().subset(np.arange(10)))
    (d / "device" / "global_map.txt").write_text("1.0 2.0 oops\n")
    with pytest.raises(SpanError, match=r"global_map\.txt"):
        load_run(d)
    d2 = _run_dir(tmp_path, "r2-abc", _gt().subset(np.arange(10)))
    (d2 / "spec.yaml").write_text("sequence: V101\n")
    with pytest.raises(SpanError, match=r"spec\.yaml: needs mode, seed"):
        load_run(d2)


def test_cli_on_real_groundtruth(tmp_path: Path) -> None:
    """`adaptslam span-ate` on maps made from V101's real ground truth; JSON and errors."""
    from evaluation.ate import as_pose_arrays
    from sequences import load_groundtruth

    gt = as_pose_arrays(load_groundtruth("V101"))
    n = len(gt)
    dirs = [str(_run_dir(tmp_path, "ra-0123456789ab", _drifting(gt, np.arange(0, n // 2, 20),
                                                                 0.001, 0), sequence="V101")),
            str(_run_dir(tmp_path, "rb-0123456789ab", _drifting(gt, np.arange(0, n, 40), 0.001,
                                                                 1), sequence="V101",
                         policy="orbbuf", upload_policy="orbbuf"))]
    cmd = [sys.executable, "-m", "adaptslam.cli", "span-ate"]
    p = subprocess.run([*cmd, *dirs, "--json"], capture_output=True, text=True,
                       cwd=PROJECT_ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
    (row,) = [json.loads(x) for x in p.stdout.splitlines()]
    assert row["sequence"] == "V101" and row["a_full"] < row["b_full"]
    assert row["t1"] == pytest.approx(row["a_t1"]) and row["t0"] == pytest.approx(0.0, abs=0.1)
    p = subprocess.run([*cmd, dirs[0], str(tmp_path / "missing")], capture_output=True,
                       text=True, cwd=PROJECT_ROOT, timeout=120)
    assert p.returncode != 0
    assert "skipped" in p.stderr and "no pair of adaptslam and orbbuf" in p.stderr
