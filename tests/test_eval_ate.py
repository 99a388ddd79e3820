"""ATE/RPE: own implementation vs evo (Python API and the evo_ape CLI) and known errors."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from eval_fixtures import euroc_groundtruth, perturbed_estimate, rot_z, transformed

from evaluation.ate import (
    PoseArrays,
    associate,
    ate_rmse,
    read_tum,
    rpe,
    umeyama,
    write_tum,
)


def _evo(traj: PoseArrays):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(positions_xyz=traj.p, orientations_quat_wxyz=traj.q_wxyz,
                            timestamps=traj.t_s)


def _evo_ape(gt: PoseArrays, est: PoseArrays, sim3: bool) -> tuple[float, int]:
    from evo.core import metrics, sync

    g, e = sync.associate_trajectories(_evo(gt), _evo(est), max_diff=0.01)
    e.align(g, correct_scale=sim3)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((g, e))
    return float(ape.get_statistic(metrics.StatisticsType.rmse)), int(ape.error.size)


@pytest.fixture(scope="module")
def gt() -> PoseArrays:
    return euroc_groundtruth("V1_01_easy")


def test_rigid_offset_after_rotation_is_zero_with_alignment(gt: PoseArrays) -> None:
    est = transformed(gt, rot_z(30.0), np.array([0.1, 0.0, 0.0]))
    r = ate_rmse(gt, est, align="se3")
    assert r["rmse_m"] < 1e-9 and r["n_matched"] == len(gt)
    raw = ate_rmse(gt, est, align="none")
    assert raw["rmse_m"] > 0.5                      # the rotation about z moves everything
    shifted = PoseArrays(gt.t_s, gt.p + np.array([0.1, 0.0, 0.0]), gt.q_wxyz)
    assert ate_rmse(gt, shifted, align="none")["rmse_m"] == pytest.approx(0.1, abs=1e-12)


def test_sim3_recovers_scale(gt: PoseArrays) -> None:
    est = transformed(gt, rot_z(-75.0), np.array([3.0, 1.0, -1.0]), scale=2.5)
    r = ate_rmse(gt, est, align="sim3")
    assert r["rmse_m"] < 1e-9
    assert r["scale"] == pytest.approx(1 / 2.5, rel=1e-12)
    assert ate_rmse(gt, est, align="se3")["rmse_m"] > 0.5


def test_known_noise_sigma(gt: PoseArrays) -> None:
    sigma = 0.05
    est = perturbed_estimate(gt, sigma, seed=3, dt_jitter_s=0.0)
    r = ate_rmse(gt, est)
    # RMS of an isotropic 3-D Gaussian is sigma*sqrt(3); 2895 samples -> within ~3 %
    assert r["rmse_m"] == pytest.approx(sigma * np.sqrt(3), rel=0.04)


@pytest.mark.parametrize(("sigma", "keep", "sim3"), [(0.02, 1, False), (0.1, 3, False),
                                                    (0.05, 2, True)])
def test_matches_evo_python_api(gt: PoseArrays, sigma: float, keep: int, sim3: bool) -> None:
    est = perturbed_estimate(gt, sigma, seed=11, dt_jitter_s=0.008, keep_every=keep)
    mine = ate_rmse(gt, est, align="sim3" if sim3 else "se3")
    ref, n = _evo_ape(gt, est, sim3)
    assert mine["n_matched"] == n
    assert abs(mine["rmse_m"] - ref) < 1e-9


def test_association_matches_evo(gt: PoseArrays) -> None:
    from evo.core.sync import matching_time_indices

    rng = np.random.default_rng(5)
    t_est = np.sort(rng.uniform(gt.t_s[0] - 1, gt.t_s[-1] + 1, 700))
    for max_dt in (0.005, 0.01, 0.03):
        ig, ie = associate(gt.t_s, t_est, max_dt)
        ev_e, ev_g = matching_time_indices(t_est, gt.t_s, max_dt)   # short first
        assert ie.tolist() == ev_e and ig.tolist() == ev_g


def test_umeyama_needs_three_points() -> None:
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)), with_scale=False)


def test_no_overlap_is_clear_error(gt: PoseArrays) -> None:
    est = PoseArrays(gt.t_s + 1e4, gt.p, gt.q_wxyz)
    with pytest.raises(ValueError, match="no matching timestamps"):
        ate_rmse(gt, est)


def test_evo_ape_cli_agrees_to_1e6(gt: PoseArrays, tmp_path: Path) -> None:
    est = perturbed_estimate(gt, 0.03, seed=7, keep_every=2)
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", est)
    mine = ate_rmse(tmp_path / "gt.txt", tmp_path / "est.txt")
    evo_ape = Path(sys.executable).with_name("evo_ape")
    subprocess.run([str(evo_ape), "tum", "gt.txt", "est.txt", "-a", "--no_warnings",
                    "--save_results", "res.zip"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=60)
    with zipfile.ZipFile(tmp_path / "res.zip") as z:
        stats = json.loads(z.read("stats.json"))
    for key in ("rmse", "mean", "median", "max", "min", "std"):
        assert abs(mine[f"{key}_m"] - stats[key]) < 1e-6, key


@pytest.mark.parametrize(("delta", "unit"), [(1, "frames"), (10, "frames"), (1.0, "m")])
def test_rpe_matches_evo(gt: PoseArrays, delta: float, unit: str) -> None:
    from evo.core import metrics, sync
    from evo.core.units import Unit

    est = perturbed_estimate(gt, 0.01, seed=2, dt_jitter_s=0.0)
    mine = rpe(gt, est, delta=delta, unit=unit)            # type: ignore[arg-type]
    g, e = sync.associate_trajectories(_evo(gt), _evo(est), max_diff=0.01)
    m = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta,
                    delta_unit=Unit.frames if unit == "frames" else Unit.meters,
                    all_pairs=False)
    m.process_data((g, e))
    assert mine["n_pairs"] == m.error.size
    assert abs(mine["rmse_m"] - m.get_statistic(metrics.StatisticsType.rmse)) < 1e-9


def test_tum_round_trip_and_bad_line(gt: PoseArrays, tmp_path: Path) -> None:
    write_tum(tmp_path / "t.txt", gt.subset(np.arange(10)))
    back = read_tum(tmp_path / "t.txt")
    assert np.allclose(back.p, gt.p[:10]) and np.allclose(back.t_s, gt.t_s[:10])
    (tmp_path / "bad.txt").write_text("1 2 3 4 5 6 7 1\n1 2 3\n")
    with pytest.raises(ValueError, match=r"bad.txt:2"):
        read_tum(tmp_path / "bad.txt")


def test_rot_to_quat_matches_scipy_and_round_trips() -> None:
    from scipy.spatial.transform import Rotation

    from evaluation.ate import quat_to_rot, rot_to_quat

    R = Rotation.random(500, random_state=3).as_matrix()
    R = np.concatenate([R, np.eye(3)[None], np.diag([1.0, -1, -1])[None],
                        np.diag([-1.0, 1, -1])[None], np.diag([-1.0, -1, 1])[None]])
    q = rot_to_quat(R)
    assert np.abs(quat_to_rot(q) - R).max() < 1e-12
    ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    ref[ref[:, 0] < 0] *= -1
    assert np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1)).max() < 1e-12
