"""Sequences readers on the real shared data: euroc-micro round trip, calibration, rectification,
ground truth and bad input (one clear error naming file/line)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from adaptslam.paths import DataNotFoundError, shared_root
from sequences import Trajectory, load_sequence, read_asl, read_groundtruth_csv
from sequences.calibration import read_kalibr_calibration, read_orb_settings, read_orbslam3_imu
from sequences.trajectory import quat_to_rotmat, rotmat_to_quat

MICRO_T0, MICRO_T1 = 1403715273262142976, 1403715277962142976


@pytest.fixture(scope="module")
def micro():
    return load_sequence("euroc-micro")


def test_micro_round_trip(micro) -> None:
    assert len(micro) == 95 and micro.kind == "euroc"
    assert micro.cam_t_ns[0] == MICRO_T0 and micro.cam_t_ns[-1] == MICRO_T1
    assert np.all(np.diff(micro.cam_t_ns) > 0)
    for i in (0, 47, 94):  # pairs aligned by timestamp: both files named by the same stamp
        assert micro.left_path(i).stem == micro.right_path(i).stem == str(micro.cam_t_ns[i])
        left, right = micro.load_stereo(i)
        assert left.shape == right.shape == (480, 752) and left.dtype == np.uint8
    assert micro.imu_gyro.shape == (len(micro.imu_t_ns), 3)
    assert 9.0 < np.median(np.linalg.norm(micro.imu_acc, axis=1)) < 10.6   # gravity, m/s^2
    gt = micro.groundtruth
    assert gt is not None and gt.covers(micro.cam_t_ns).all()
    p, q = gt.interpolate(micro.cam_t_ns[:1])
    np.testing.assert_allclose(p[0], [0.878895, 2.1834, 0.948427])
    np.testing.assert_allclose(np.abs(q[0]), np.abs([0.069433, -0.824237, -0.106942, -0.551702]),
                               atol=1e-5)


def test_calibration_values_match_the_yaml_files(micro) -> None:
    c = micro.calib
    np.testing.assert_allclose([c.K0[0, 0], c.K0[1, 1], c.K0[0, 2], c.K0[1, 2]],
                               [458.654, 457.296, 367.215, 248.375])
    np.testing.assert_allclose(c.D1, [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05])
    assert c.distortion_model == "radtan" and (c.width, c.height) == (752, 480)
    np.testing.assert_allclose(c.T_B_C0[1, 3], -0.064676986768)
    kal = read_kalibr_calibration(shared_root(), "euroc")
    np.testing.assert_allclose(kal.T_B_C1, c.T_B_C1, atol=1e-12)
    # Stereo extrinsics agree with ORB-SLAM3's Stereo.T_c1_c2 (= T_C0_C1): baseline 0.110074 m.
    assert c.baseline_m == pytest.approx(0.110074, abs=2e-4)
    assert (c.orb.n_features, c.orb.n_levels, c.orb.ini_th_fast) == (1200, 8, 20)
    assert c.imu.gyro_noise == pytest.approx(1.6968e-4) and c.imu.rate_hz == 200
    d = shared_root() / "datasets" / "calibration"
    assert read_orbslam3_imu(d / "euroc" / "orbslam3_stereo_inertial.yaml").acc_walk == 3e-3
    assert read_orb_settings(d / "tum-vi" / "orbslam3_stereo_inertial.yaml").n_features == 1000


def test_tumvi_kalibr_calibration_matches_orbslam3_extrinsics() -> None:
    c = read_kalibr_calibration(shared_root(), "tum-vi")
    assert c.distortion_model == "equidistant" and (c.width, c.height) == (512, 512)
    # ORB-SLAM3's IMU.T_b_c1 (body <- cam0) equals the inverse of Kalibr's T_cam_imu
    np.testing.assert_allclose(c.T_B_C0[:3, 3], [0.045574835649698026, -0.071161801837997044,
                                                 -0.044681254117144367], atol=1e-9)
    assert c.baseline_m == pytest.approx(0.101063, abs=1e-3)
    r = c.rectify()
    assert r.fx == pytest.approx(c.K0[0, 0]) and r.baseline_m == pytest.approx(c.baseline_m)


def _orb_matches(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    orb = cv2.ORB_create(1500)
    ka, da = orb.detectAndCompute(a, None)
    kb, db = orb.detectAndCompute(b, None)
    m = [x for x in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
         if x.distance < 40]
    pa = np.float32([ka[x.queryIdx].pt for x in m])
    pb = np.float32([kb[x.trainIdx].pt for x in m])
    _, inl = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0, 0.999)
    keep = inl.ravel().astype(bool)
    return pa[keep], pb[keep]


def test_rectification_makes_epipolar_lines_horizontal(micro) -> None:
    left, right = micro.load_stereo(40)
    rect = micro.calib.rectify()
    rl, rr = rect.remap(left, right)
    pa, pb = _orb_matches(rl, rr)
    dy = np.abs(pa[:, 1] - pb[:, 1])
    assert len(dy) >= 100
    assert np.median(dy) < 0.6 and np.mean(dy < 1.5) > 0.9
    disp = pa[:, 0] - pb[:, 0]
    assert np.mean(disp > -0.5) > 0.95   # left-camera disparity is positive
    raw_a, raw_b = _orb_matches(left, right)   # without rectification the rows differ
    assert np.median(np.abs(raw_a[:, 1] - raw_b[:, 1])) > 3 * np.median(dy)


def test_trajectory_interpolation_and_tum(tmp_path: Path) -> None:
    R = quat_to_rotmat(np.array([0.3, 0.5, -0.2, 0.7]))
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-12)
    q1 = rotmat_to_quat(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))   # 90 deg about z
    tr = Trajectory(np.array([0, 10], np.int64), np.array([[0, 0, 0], [1, 2, 3.0]]),
                    np.array([[1.0, 0, 0, 0], q1]))
    p, q = tr.interpolate(np.array([5, 20]))
    np.testing.assert_allclose(p[0], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(q[0], [np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)], atol=1e-12)
    assert np.isnan(p[1]).all()
    tr.to_tum(tmp_path / "t.txt")
    first = (tmp_path / "t.txt").read_text().splitlines()[0].split()
    assert len(first) == 8 and float(first[-1]) == 1.0   # qw last


def test_tumvi_groundtruth_8_columns() -> None:
    gt = read_groundtruth_csv(
        shared_root() / "datasets/groundtruth/tum-vi/dataset-room1_512_16.csv")
    assert len(gt) > 10000 and gt.t_ns[0] == 1520530308189679351
    np.testing.assert_allclose(gt.p[0], [0.8417820384, -0.2193354118, 1.2499749141])


# ---------------------------------------------------------------- bad input
def _mini_copy(tmp_path: Path, n: int = 4) -> Path:
    """A small real ASL folder: the first n micro frames, IMU, sensor yaml, gt."""
    src = shared_root() / "datasets" / "euroc-micro" / "mav0"
    dst = tmp_path / "mini" / "mav0"
    for cam in ("cam0", "cam1"):
        (dst / cam / "data").mkdir(parents=True)
        shutil.copy(src / cam / "sensor.yaml", dst / cam / "sensor.yaml")
        lines = (src / cam / "data.csv").read_text().splitlines()
        (dst / cam / "data.csv").write_text("\n".join(lines[: n + 1]) + "\n")
        for line in lines[1 : n + 1]:
            name = line.split(",")[1]
            shutil.copy(src / cam / "data" / name, dst / cam / "data" / name)
    (dst / "imu0").mkdir()
    shutil.copy(src / "imu0" / "sensor.yaml", dst / "imu0" / "sensor.yaml")
    imu = (src / "imu0" / "data.csv").read_text().splitlines()[:200]
    (dst / "imu0" / "data.csv").write_text("\n".join(imu) + "\n")
    gt = (shared_root() / "datasets/groundtruth/euroc/V1_01_easy.csv").read_text().splitlines()
    (dst / "state_groundtruth_estimate0").mkdir()
    (dst / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(gt[:20]) + "\n")
    return dst.parent


def test_mini_copy_reads(tmp_path: Path) -> None:
    seq = read_asl(_mini_copy(tmp_path))
    assert len(seq) == 4 and seq.groundtruth is not None


def test_missing_cam1(tmp_path: Path) -> None:
    root = _mini_copy(tmp_path)
    shutil.rmtree(root / "mav0" / "cam1")
    with pytest.raises(DataNotFoundError, match=r"mav0/cam1: missing camera folder"):
        read_asl(root)


def test_undecodable_and_wrong_size_images(tmp_path: Path) -> None:
    root = _mini_copy(tmp_path)
    seq = read_asl(root)
    seq.left_path(1).write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ValueError, match=rf"{seq.left_path(1)}: cannot decode image"):
        seq.load_stereo(1)
    truncated = seq.left_path(3).read_bytes()
    seq.left_path(3).write_bytes(truncated[: len(truncated) // 2])   # half-written file
    with pytest.raises(ValueError, match=rf"{seq.left_path(3)}: cannot decode image"):
        seq.load_stereo(3)
    cv2.imwrite(str(seq.right_path(2)), np.zeros((240, 376), np.uint8))
    with pytest.raises(ValueError, match=r"image is 376x240, calibration says 752x480"):
        seq.load_stereo(2)


def test_groundtruth_not_overlapping_images(tmp_path: Path) -> None:
    root = _mini_copy(tmp_path)
    gt = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = gt.read_text().splitlines()
    shifted = [lines[0]] + [f"{int(x.split(',')[0]) + 10**12},{x.split(',', 1)[1]}"
                            for x in lines[1:]]
    gt.write_text("\n".join(shifted) + "\n")
    with pytest.raises(ValueError, match=rf"{gt}: ground truth spans .* no overlap"):
        read_asl(root)


@pytest.mark.parametrize(
    ("rel", "edit", "pattern"),
    [
        ("imu0/data.csv", lambda s: s[: s.rindex(",")] + "\n", r"imu0/data.csv:200: expected 7"),
        ("imu0/data.csv", lambda s: s.replace(",9.", ",x9.", 1), r"imu0/data.csv:2: non-numeric"),
        ("cam0/data.csv", lambda s: s.rstrip("\n").rsplit(",", 1)[0] + "\n",
         r"cam0/data.csv:5: expected 2 fields"),
        ("state_groundtruth_estimate0/data.csv", lambda s: s.rstrip("\n")[:-40] + "\n",
         r"state_groundtruth_estimate0/data.csv:20: expected 17 fields"),
    ],
)
def test_truncated_or_bad_csv_line(tmp_path: Path, rel: str, edit, pattern: str) -> None:
    root = _mini_copy(tmp_path)
    f = root / "mav0" / rel
    f.write_text(edit(f.read_text()))
    with pytest.raises(ValueError, match=pattern):
        read_asl(root)


def test_unknown_name_says_how_to_get_it() -> None:
    with pytest.raises(DataNotFoundError, match="neither a catalogue name"):
        load_sequence("no-such-sequence")


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    from adaptslam.cli import main

    root = _mini_copy(tmp_path)
    assert main(["sequences", "info", str(root), "--json"]) == 0
    shutil.rmtree(root / "mav0" / "cam1")
    capsys.readouterr()
    assert main(["sequences", "info", str(root)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("adaptslam sequences: error:") and "cam1" in err
