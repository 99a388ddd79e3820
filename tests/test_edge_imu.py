"""IMU factors in the edge's global map (edge.vi_graph) on the real V1_01 IMU stream.

Keyframes every 0.25 s on a moving stretch of V1_01 (ground-truth camera poses, no features),
IMU deltas preintegrated from the real 200 Hz stream by slam.imu and sent through the wire
like the device does (device.uploader.keyframe_message + CameraInfo.imu). The covisibility
gap: no covisibility across keyframe GAP, and the device's poses from GAP on carry a rigid error
(a tracker re-initialised in a shifted frame), so only the IMU knows the true motion across.
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from adaptslam.paths import shared_root
from device.upload_message import CameraInfo, imu_calib, keyframe_message
from edge.global_map import DeviceMap, MapParams
from edge.service import EdgeParams, EdgeService
from edge.store import EdgeStore
from edge.vi_graph import VIPoseGraph, preintegration_of
from slam.camera import quat_wxyz_to_rotation
from slam.global_pose_graph import GlobalPoseGraph
from slam.imu import ImuNoiseParams, make_params, preintegrate
from traces import Trace
from wire import keys
from wire.codec import arr, pack, unpack
from wire.inproc import InProcLink
from wire.schemas import ImuCalib, KeyframeUpload, WireError, decode, encode

NOISE = ImuNoiseParams(1.6968e-4, 2.0e-3, 1.9393e-5, 3.0e-3)   # EuRoC sensor.yaml
T_B_C = np.array([[0.0163, -0.9998, 0.0111, -0.0216],           # ≈ euroc T_B_C0rect
                  [0.9997, 0.0165, 0.0175, -0.0647],
                  [-0.0177, 0.0108, 0.9998, 0.0098], [0, 0, 0, 1.0]])
T_B_C[:3, :3] = np.linalg.svd(T_B_C[:3, :3])[0] @ np.linalg.svd(T_B_C[:3, :3])[2]
GAP, N, STEP = 10, 21, 5          # keyframe GAP: no covisibility to earlier keyframes
ERR = np.eye(4)                    # the device's pose error from GAP on: 5° yaw, 0.39 m
ERR[:2, :2] = [[np.cos(0.0873), -np.sin(0.0873)], [np.sin(0.0873), np.cos(0.0873)]]
ERR[:3, 3] = [0.3, -0.2, 0.1]
CAM = CameraInfo(458.65, 457.30, 367.22, 248.38, 0.110, 752, 480)
CAL = imu_calib(T_B_C, NOISE)


@pytest.fixture(scope="module")
def v101() -> SimpleNamespace:
    root = shared_root()
    imu = np.loadtxt(root / "datasets/imu/euroc/V101_imu.txt", delimiter=",", comments="#")
    gt = np.loadtxt(root / "datasets/groundtruth/euroc/V1_01_easy.csv", delimiter=",",
                    comments="#")
    return SimpleNamespace(t=imu[:, 0].astype(np.int64), gyro=imu[:, 1:4], acc=imu[:, 4:7],
                           gt=gt)


def _kfs(d: SimpleNamespace, start: int = 900, corrupt: bool = True) -> list[SimpleNamespace]:
    """Device keyframes (slam.map.KeyFrame-like) with their own preintegration to the
    previous keyframe, bias = ground truth at the start (the device's estimate)."""
    gt, rows = d.gt, [start + STEP * j for j in range(N)]
    b = gt[rows[0], 11:17]
    bias = np.r_[b[3:6], b[0:3]]                  # csv: gyro then acc → ours: acc then gyro
    out = []
    for j, i in enumerate(rows):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_wxyz_to_rotation(gt[i, 4:8]), gt[i, 1:4]
        T_c = T @ T_B_C
        pim = preintegrate(make_params(NOISE), d.t, d.gyro, d.acc, int(gt[rows[j - 1], 0]),
                           int(gt[i, 0]), bias) if j else None
        covis = {k: 100 - 20 * (j - k - 1) for k in range(max(0, j - 3), j)
                 if not k < GAP <= j}
        out.append(SimpleNamespace(
            id=j, t_ns=int(gt[i, 0]), T_w_c=ERR @ T_c if corrupt and j >= GAP else T_c,
            T_gt=T_c, keypoints=np.zeros((0, 2), np.float32),
            descriptors=np.zeros((0, 32), np.uint8), depth=np.zeros(0, np.float32),
            preint=pim, prev_kf_id=j - 1 if j else None, extra={"covis": covis}))
    return out


def _msgs(kfs: list[SimpleNamespace], cam: CameraInfo, imu: bool = True) -> list[bytes]:
    return [encode(keyframe_message(k, k.extra["covis"], cam, "dev0", True if imu else None))
            for k in kfs]


def _service(store: EdgeStore | None = None) -> tuple[EdgeService, InProcLink]:
    tr = Trace(np.array([1000.0]), np.array([1e9]), loop=True)
    link = InProcLink(tr, tr, delay_s=0.0, max_queue_bytes=1 << 31)
    svc = EdgeService(link.edge, store, EdgeParams(map=MapParams(detect_loops=False)),
                      clock=lambda: link.now)
    return svc, link


def _feed(svc: EdgeService, msgs: list[bytes]) -> DeviceMap:
    for b in msgs:
        svc.handle(keys.kf_up("dev0"), b)
    m = svc.maps["dev0"]
    m.optimise(5)
    return m


def _rel_err(kfs: list[SimpleNamespace], P: dict[int, np.ndarray], a: int, b: int
             ) -> tuple[float, float]:
    """(m, deg) error of the relative pose a→b against ground truth."""
    D = np.linalg.inv(np.linalg.inv(kfs[a].T_gt) @ kfs[b].T_gt) @ np.linalg.inv(P[a]) @ P[b]
    return (float(np.linalg.norm(D[:3, 3])),
            float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(D[:3, :3]))))))


def _pose_components(g: VIPoseGraph) -> int:
    """Connected components of the pose variables through the iSAM2 factors (priors aside)."""
    parent: dict[int, int] = {}

    def find(x: int) -> int:
        while parent.setdefault(x, x) != x:
            x = parent[x]
        return x

    fg = g.isam().getFactorsUnsafe()
    for i in range(fg.size()):
        f = fg.at(i)
        if f is None or len(f.keys()) < 2:
            continue
        ks = list(f.keys())
        for k in ks[1:]:
            parent[find(k)] = find(ks[0])
    return len({find(k) for k in g.ids()})


def test_imu_calib_is_v2_and_stereo_stays_v1() -> None:
    kf = SimpleNamespace(id=3, t_ns=10**18, T_w_c=np.eye(4), keypoints=np.zeros((0, 2)),
                         descriptors=np.zeros((0, 32), np.uint8), depth=np.zeros(0))
    plain = encode(keyframe_message(kf, {}, CAM, "dev0", None))
    cam_imu = replace(CAM, imu=CAL)
    vi = encode(keyframe_message(kf, {}, cam_imu, "dev0", None))
    assert unpack(plain)["v"] == 1 and unpack(vi)["v"] == 2
    got = decode(vi)
    assert isinstance(got, KeyframeUpload) and got.imu_cal is not None
    assert got.imu_cal.matches(CAL) and decode(plain).imu_cal is None
    assert len(vi) - len(plain) < 220                       # 21 float64 + framing
    o = unpack(vi)
    o["v"] = 1                                              # v1 has no imu_cal field
    with pytest.raises(WireError, match="unknown fields"):
        decode(pack(o))
    for bad, what in [(np.r_[np.ravel(2 * np.eye(4)), 0, 0, -9.81, 1e-5, 1e-3], "T_b_c"),
                      (np.r_[np.ravel(np.eye(4)), 0, 0, -0.1, 1e-5, 1e-3], "gravity"),
                      (np.r_[np.ravel(np.eye(4)), 0, 0, -9.81, 0.0, 1e-3], "random walks"),
                      (np.r_[np.ravel(np.eye(4)), 0, 0, -9.81, 1e-5], "imu_cal")]:
        o = unpack(vi)
        o["imu_cal"] = arr(bad, "<f8")
        with pytest.raises(WireError, match=what):
            decode(pack(o))


def test_preintegration_of_reproduces_the_uploaded_delta(v101) -> None:
    k = _kfs(v101, corrupt=False)[4]
    d = decode(_msgs([k], replace(CAM, imu=CAL))[0]).imu
    pim = preintegration_of(d, CAL.gravity_w)
    assert abs(pim.deltaTij() - d.dt_s) < 1e-12
    np.testing.assert_allclose(pim.deltaRij().matrix(), d.dR, atol=1e-12)
    np.testing.assert_allclose(pim.deltaVij(), d.dv, atol=1e-12)
    np.testing.assert_allclose(pim.deltaPij(), d.dp, atol=1e-12)
    # first-order bias correction (synthetic Jacobians) vs re-preintegrating the real samples
    nb = np.r_[d.bias_a + 0.05, d.bias_g + 0.005]
    real = preintegrate(make_params(NOISE), v101.t, v101.gyro, v101.acc,
                        k.t_ns - round(d.dt_s * 1e9), k.t_ns, nb)
    s0 = gtsam.NavState(gtsam.Pose3(), np.array([0.4, -0.3, 0.2]))
    b = gtsam.imuBias.ConstantBias(nb[:3], nb[3:])
    got, want = pim.predict(s0, b), real.predict(s0, b)
    assert np.linalg.norm(got.position() - want.position()) < 2e-4
    assert np.linalg.norm(got.velocity() - want.velocity()) < 2e-3


def test_imu_factors_bridge_a_covisibility_gap(v101) -> None:
    kfs = _kfs(v101)
    cam_imu = replace(CAM, imu=CAL)
    svc, _ = _service()
    m = _feed(svc, _msgs(kfs, cam_imu))
    g = m.graph
    assert isinstance(g, VIPoseGraph)
    c = svc.snapshot()
    assert c["imu_factors"] == N - 1 and c["imu_rejected"] == 0 and c["handler_errors"] == 0
    # the gap is bridged by the IMU alone: one component, no pose factor across it
    assert _pose_components(g) == 1
    fg = g.isam().getFactorsUnsafe()
    assert not any(fg.at(i) is not None and sorted(fg.at(i).keys()) == [GAP - 1, GAP]
                   for i in range(fg.size()))
    # each IMU factor's noise is the device's own preintegration covariance (GTSAM order)
    imu_f = [fg.at(i) for i in range(fg.size()) if isinstance(fg.at(i), gtsam.ImuFactor)]
    assert len(imu_f) == N - 1
    for f in imu_f:
        want = np.asarray(kfs[f.keys()[2]].preint.preintMeasCov())[:9, :9]
        np.testing.assert_allclose(f.noiseModel().covariance(), want, rtol=1e-6,
                                   atol=1e-9 * np.abs(want).max())
    e_m, e_deg = _rel_err(kfs, g.poses(), GAP - 1, GAP)
    # bound: over 0.25 s the IMU alone, started from the ground-truth state, ends 1.7 mm
    # (median; max 3.9 mm) / 0.035° from the ground truth on V1_01; the edge also estimates the
    # velocity (~1.5 cm/s off → ~4 mm): ≲ 1 cm expected (measured 0.14–0.38 cm, 0.02–0.05° at
    # four places), 2 cm / 0.3° leaves 2× margin and is 20× below the injected 0.39 m / 5°
    assert e_m < 0.02 and e_deg < 0.3, (e_m, e_deg)
    worst = max(_rel_err(kfs, g.poses(), j - 1, j)[0] for j in range(1, N))
    assert worst < 0.02
    # without the IMU the edge can only copy the device's (wrong) relative pose
    svc0, _ = _service()
    g0 = _feed(svc0, _msgs(kfs, CAM, imu=False)).graph
    e0_m, e0_deg = _rel_err(kfs, g0.poses(), GAP - 1, GAP)
    assert e0_m > 0.3 and e0_deg > 4.0, (e0_m, e0_deg)


def test_stereo_uploads_behave_as_before(v101) -> None:
    kfs = _kfs(v101)
    svc, _ = _service()
    with_blocks = _feed(svc, _msgs(kfs, CAM, imu=True))     # IMU blocks but no calibration
    assert isinstance(with_blocks.graph, GlobalPoseGraph)
    assert svc.snapshot()["imu_ignored"] == N - 1 and svc.snapshot()["imu_factors"] == 0
    ref = GlobalPoseGraph()
    for k in kfs:
        ref.add_keyframe(k.id, k.T_w_c, k.extra["covis"])
    ref.update(5)
    got, want = with_blocks.graph.poses(), ref.poses()
    for k in want:
        np.testing.assert_allclose(got[k], want[k], atol=1e-9)


def test_malformed_imu_block_is_rejected_and_counted(v101) -> None:
    kfs = _kfs(v101, corrupt=False)[:6]
    cam_imu = replace(CAM, imu=CAL)
    good = _msgs(kfs, cam_imu)
    svc, link = _service()
    acks: list[bytes] = []
    link.device.subscribe(keys.ack("dev0"), lambda k, d: acks.append(d))
    for b in good[:3]:
        svc.handle(keys.kf_up("dev0"), b)

    def with_imu(b: bytes, f) -> bytes:
        o = unpack(b)
        blk = np.frombuffer(o["imu"]["b"], "<f8").copy()
        f(blk)
        o["imu"] = arr(blk, "<f8")
        return pack(o)

    def cov(blk: np.ndarray, c: np.ndarray) -> None:
        blk[23:] = c.ravel()

    wire_bad = [lambda x: x.__setitem__(12, np.nan),                       # NaN in Δv
                lambda x: cov(x, -np.eye(9)),                              # Σ not ≻ 0
                lambda x: x.__setitem__(slice(2, 11), np.diag([1, 1, -1.0]).ravel()),  # det −1
                lambda x: x.__setitem__(0, 3.0),                           # refers to itself
                lambda x: x.__setitem__(1, -0.25)]                         # Δt < 0
    for f in wire_bad:
        svc.handle(keys.kf_up("dev0"), with_imu(good[3], f))
    o = unpack(good[3])
    o["imu"] = arr(np.zeros(50), "<f8")                                   # wrong length
    svc.handle(keys.kf_up("dev0"), pack(o))
    c = svc.snapshot()
    assert c["rejected_decode"] == len(wire_bad) + 1 and c["stored"] == 3
    # decodable but inconsistent with the map: the keyframe is kept, its IMU factor refused
    svc.handle(keys.kf_up("dev0"), with_imu(good[3], lambda x: x.__setitem__(1, 0.9)))  # Δt

    def from_kf1(x: np.ndarray) -> None:      # 1→4 (Δt 0.75 s) overlaps the factor 1→2
        x[0], x[1] = 1.0, 0.75

    svc.handle(keys.kf_up("dev0"), with_imu(good[4], from_kf1))
    svc.handle(keys.kf_up("dev0"), good[5])
    link.advance(1.0)
    c = svc.snapshot()
    assert c["stored"] == 6 and c["imu_rejected"] == 2 and c["imu_factors"] == 3
    assert c["handler_errors"] == 0 and len(acks) == 6
    m = svc.maps["dev0"]
    assert isinstance(m.graph, VIPoseGraph) and dict(m.graph.imu_rejected) == {"dt": 1,
                                                                               "overlap": 1}
    m.optimise(3)
    assert _pose_components(m.graph) == 1
    assert max(_rel_err(kfs, m.graph.poses(), j - 1, j)[0] for j in range(1, 6)) < 0.02


def test_vi_map_reloads_from_the_store(v101, tmp_path) -> None:
    kfs = _kfs(v101)
    cam_imu = replace(CAM, imu=CAL)
    msgs = _msgs(kfs, cam_imu)
    # out of order: the keyframe before the gap arrives last (the delta across it waits)
    order = msgs[:GAP - 1] + msgs[GAP:] + [msgs[GAP - 1]]
    store = EdgeStore(tmp_path / "edge.sqlite")
    svc, _ = _service(store)
    a = _feed(svc, order)
    assert isinstance(a.graph, VIPoseGraph) and len(a.graph.imu_edges) == N - 1
    assert a.graph.n_pending_imu() == 0 and a.graph.n_removed == 1   # 10's stand-in link
    assert _pose_components(a.graph) == 1
    svc2, _ = _service(EdgeStore(tmp_path / "edge.sqlite"))
    svc2.handle(keys.map_ack("dev0"), encode_mack())
    b = svc2.maps["dev0"]
    b.optimise(5)
    assert isinstance(b.graph, VIPoseGraph) and len(b.graph.imu_edges) == N - 1
    assert b.graph.n_removed == 1          # replayed in one batch: dropped before iSAM2
    pa, pb = a.graph.poses(), b.graph.poses()
    assert max(np.linalg.norm(pa[k][:3, 3] - pb[k][:3, 3]) for k in pa) < 1e-3
    assert _rel_err(kfs, pb, GAP - 1, GAP)[0] < 0.02


def encode_mack() -> bytes:
    from wire.schemas import MapAck

    return encode(MapAck("dev0", 0, 0.0))


def test_calibration_type_is_exported() -> None:
    assert ImuCalib.unpack(CAL.pack(), "x").matches(CAL)


def test_device_uploads_a_subset_and_the_edge_chains_composed_deltas(v101) -> None:
    """Uploader → in-process link → edge, the policy skipping keyframes: each upload's delta is
    re-based on the previous *uploaded* keyframe (wire.imu.compose), and the edge turns it into
    a factor."""
    from experiments.inproc_edge import InProcEdgeLink

    class SkipSome:
        """Uploads the candidates with id % 3 != 1, then (later) one skipped earlier id."""

        def select_upload(self, graph, cands, on_edge, sizes, budget):
            late = [c for c in cands if c == 4 and max(cands) > 12]
            return [c for c in cands if c % 3 != 1] + late

    kfs = _kfs(v101, corrupt=False)
    tr = Trace(np.array([1000.0]), np.array([1e8]), loop=True)
    link = InProcEdgeLink(replace(CAM, imu=CAL), up=tr, down=tr, inertial=True, window_s=0.5,
                          edge_params=EdgeParams(map=MapParams(detect_loops=False)))
    link.uploader.policy = SkipSome()
    t = 0.0
    for k in kfs:
        link.on_keyframe(k)
        t += 0.25
        link.tick(t)
    link.drain(t + 5.0)
    up = sorted(link.uploader.acked)
    assert 4 in up and 7 not in up and len(up) == len(kfs) - len(range(1, len(kfs), 3)) + 1
    m = link.edge.maps["dev0"]
    g = m.graph
    assert isinstance(g, VIPoseGraph)
    c = link.edge.snapshot()
    assert c["imu_factors"] + c["imu_rejected"] == len(up) - 1 and c["handler_errors"] == 0
    # 4 sent late: 3→4 lies inside 3→5, which is split into 3→4 and 4→5 (wire.imu.split)
    assert dict(g.imu_rejected) == {} and g.n_split == 1 and c["imu_factors"] == len(up) - 1
    assert (3, 4) in g.imu_edges and (4, 5) in g.imu_edges and (3, 5) not in g.imu_edges
    assert (6, 8) in g.imu_edges                         # across a keyframe never uploaded
    fg = g.isam().getFactorsUnsafe()
    imu_keys = sorted(tuple(fg.at(i).keys())[::2][:2] for i in range(fg.size())
                      if isinstance(fg.at(i), gtsam.ImuFactor))
    assert (3, 5) not in imu_keys and (3, 4) in imu_keys and (4, 5) in imu_keys
    m.optimise(3)
    P = g.poses()
    for i, k in g.imu_edges:
        e_m, e_deg = _rel_err(kfs, P, i, k)
        assert e_m < 0.02 and e_deg < 0.3, (i, k, e_m, e_deg)


def test_huge_imu_covariance_across_the_gap_does_not_break_the_map(v101) -> None:
    """An IMU delta with a 1e8× covariance is the only link across the covisibility gap. With
    GTSAM's default Cholesky every later update was "indeterminate" (and, before
    slam.robust_isam, the map died: "key already exists"); the graphs use QR: no failure."""
    kfs = _kfs(v101)
    msgs = []
    for k in kfs:
        m = keyframe_message(k, k.extra["covis"], replace(CAM, imu=CAL), "dev0", True)
        if k.id == GAP:
            m = replace(m, imu=replace(m.imu, cov=m.imu.cov * 1e8))
        msgs.append(encode(m))
    svc, _ = _service()
    g = _feed(svc, msgs).graph
    st = svc.snapshot()["devices"]["dev0"]
    assert st["solver_failures"] == 0 and st["fallbacks"] == 0
    assert svc.snapshot()["imu_factors"] == N - 1
    worst = max(_rel_err(kfs, g.poses(), j - 1, j)[0] for j in range(1, N))
    assert worst < 0.02, worst        # measured 6.0 mm (the gap itself 4.7 mm, 0.41°)


def test_refused_vi_batch_drops_its_imu_factor_and_the_map_goes_on(v101) -> None:
    """A batch GTSAM refuses (a real failure, injected: a pose only a GPSFactor touches) is
    replaced by its pose factors; its IMU factor is counted as rejected ("solve"), the velocity
    and bias it introduced are forgotten, and the next delta starts a new chain."""
    kfs = _kfs(v101, corrupt=False)
    msgs = _msgs(kfs, replace(CAM, imu=CAL))
    svc, _ = _service()
    bad = 12
    for j, b in enumerate(msgs):
        if j == bad:
            g = svc.maps["dev0"].graph
            g._init.insert(10**6, gtsam.Pose3())
            g._add(gtsam.GPSFactor(10**6, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1)))
        svc.handle(keys.kf_up("dev0"), b)
    m = svc.maps["dev0"]
    m.optimise(3)
    g = m.graph
    c = svc.snapshot()
    st = c["devices"]["dev0"]
    assert st["fallbacks"] == 1 and st["batches_refused"] == 1 and c["handler_errors"] == 0
    assert dict(g.imu_rejected) == {"solve": 1} and c["imu_rejected"] == 1
    assert (bad - 1, bad) not in g.imu_edges and (bad, bad + 1) in g.imu_edges
    assert c["imu_factors"] == N - 2 and len(g) == N
    P = g.poses()
    for j in range(1, N):
        e_m, e_deg = _rel_err(kfs, P, j - 1, j)
        assert e_m < 0.02 and e_deg < 0.3, (j, e_m, e_deg)
