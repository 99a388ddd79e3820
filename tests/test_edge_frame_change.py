"""The edge's device-derived between-factors survive a change of the device's world frame.

After the device merges the edge's map (slam.map.Map.apply_corrections) its world frame moves:
later uploads are in a different frame than earlier ones. The edge must build a→c from the
poses of one upload (c's reference poses, schema v3), not from a's stored pose and c's.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from device.upload_message import CameraInfo, imu_calib
from edge.service import EdgeParams, load_device_map
from edge.vi_graph import VIPoseGraph
from experiments.inproc_edge import InProcEdgeLink
from slam.global_pose_graph import GlobalPoseGraph
from traces import Trace
from wire.schemas import KeyframeUpload, decode, encode

CAM = CameraInfo(458.6, 457.3, 367.2, 248.4, 0.11, 752, 480)


def _T(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def _kf(kid: int, T: np.ndarray, covis: dict[int, int]) -> SimpleNamespace:
    rng = np.random.default_rng(kid)
    n = 50
    return SimpleNamespace(
        id=kid, t_ns=10**18 + kid * 250_000_000, T_w_c=T,
        keypoints=np.column_stack([rng.uniform(0, 750, n), rng.uniform(0, 478, n)]),
        descriptors=rng.integers(0, 256, (n, 32), dtype=np.uint8),
        depth=rng.uniform(1, 5, n).astype(np.float32), preint=None, prev_kf_id=None,
        extra={"covis": covis})


def _rel_err(A: np.ndarray, B: np.ndarray) -> float:
    D = np.linalg.inv(A) @ B
    ang = np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))
    return float(max(np.linalg.norm(D[:3, 3]), ang))


@pytest.mark.parametrize("inertial", [False, True])
def test_relative_pose_survives_a_device_world_change(inertial: bool, tmp_path: Path) -> None:
    cam = CAM
    if inertial:
        T_b_c = _T(0.1, (0.02, -0.06, 0.01))
        cam = replace(CAM, imu=imu_calib(T_b_c, SimpleNamespace(gyro_walk=2e-5,
                                                                acc_walk=3e-3)))
    trace = Trace(np.array([1000.0]), np.array([1e9]), loop=True)
    params = EdgeParams()
    params.map.detect_loops = False
    link = InProcEdgeLink(cam, up=trace, delay_s=0.0, window_s=0.1, policy_name="random",
                          edge_params=params, inertial=inertial, store_path=tmp_path / "st")
    Ta, Tb, Tc = _T(0.0, (0, 0, 0)), _T(0.05, (0.3, 0.0, 0.0)), _T(0.1, (0.6, 0.1, 0.0))
    a, b = _kf(0, Ta, {}), _kf(1, Tb, {0: 80})
    link.on_keyframe(a)
    link.on_keyframe(b)
    t = 0.0
    for _ in range(5):
        t += 0.1
        link.tick(t)
    assert link.uploader.acked == {0, 1}
    # the device merges a correction: its whole world moves (as apply_corrections does)
    W = _T(0.2, (0.5, -0.3, 0.1))
    a.T_w_c, b.T_w_c = W @ Ta, W @ Tb
    c = _kf(2, W @ Tc, {0: 120, 1: 60})            # c covisible with a (and b)
    link.on_keyframe(c)
    for _ in range(5):
        t += 0.1
        link.tick(t)
    m = link.edge.global_map("dev0")
    assert m is not None and set(m.kfs) == {0, 1, 2}
    assert isinstance(m.graph, VIPoseGraph if inertial else GlobalPoseGraph)
    assert m.graph.n_stale_links == 0
    ids, _, P = m.keyframe_poses()
    est = dict(zip(ids.tolist(), P, strict=True))
    want = np.linalg.inv(a.T_w_c) @ c.T_w_c        # the device's own a → c
    got = np.linalg.inv(est[0]) @ est[2]
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert _rel_err(np.linalg.inv(est[1]) @ est[2], np.linalg.inv(b.T_w_c) @ c.T_w_c) < 1e-6

    # an edge restart replays the stored (v3) messages into the same map
    assert link.store is not None
    _, _, R = load_device_map(link.store, "dev0", params).keyframe_poses()
    np.testing.assert_allclose(np.linalg.inv(R[0]) @ R[2], want, atol=1e-6)

    # the old behaviour: the same uploads without reference poses (stored poses of a, b)
    msgs = [decode(encode(m.kfs[k])) for k in (0, 1, 2)]
    old = (VIPoseGraph(cam.imu) if inertial else GlobalPoseGraph())
    for msg in msgs:
        assert isinstance(msg, KeyframeUpload)
        cv = {int(x): int(w) for x, w in msg.covis.tolist()}
        old.add_keyframe(msg.kf_id, msg.T_w_c, cv)
    old.update()
    po = old.poses()
    assert _rel_err(np.linalg.inv(po[0]) @ po[2], want) > 0.1   # off by the world change
