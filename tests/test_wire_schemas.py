"""Round trips of every wire schema and strict validation failures."""

from __future__ import annotations

import contextlib
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wire import keys
from wire.codec import pack, unpack
from wire.schemas import (
    SCHEMA_VERSION,
    ImuDelta,
    KeyframeUpload,
    KfAck,
    MapAck,
    MapDownlink,
    Telemetry,
    WireError,
    WireVersionError,
    decode,
    decode_telemetry,
    encode,
    encode_telemetry,
    encoded_size,
)


def _pose(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def make_kf(n: int = 1000, seed: int = 0, imu: bool = True, kf_id: int = 7) -> KeyframeUpload:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 20.0, n).astype(np.float32)
    depth[::7] = np.nan
    delta = None
    if imu:
        A = rng.normal(size=(9, 9))
        delta = ImuDelta(kf_id - 1, 0.25, _pose(rng)[:3, :3], rng.normal(size=3),
                         rng.normal(size=3), rng.normal(size=3) * 1e-3,
                         rng.normal(size=3) * 1e-2, A @ A.T)
    return KeyframeUpload(
        device_id="dev0", kf_id=kf_id, t_ns=1_403_715_273_262_142_976, T_w_c=_pose(rng),
        keypoints=np.column_stack([rng.uniform(0, 751, n), rng.uniform(0, 479, n)]).astype(
            np.float32),
        descriptors=rng.integers(0, 256, (n, 32), dtype=np.uint8), depth=depth,
        covis=np.array([[1, 120], [3, 40]], np.int64), fx=458.6, fy=457.3, cx=367.2, cy=248.4,
        baseline_m=0.110, width=752, height=480, imu=delta)


def test_keyframe_round_trip_and_size() -> None:
    kf = make_kf()
    b = encode(kf)
    assert encoded_size(kf) == len(b)
    assert len(b) <= 40 * 1024, len(b)     # target: ≤ 40 KB at 1000 features
    got = decode(b)
    assert isinstance(got, KeyframeUpload)
    assert got.kf_id == kf.kf_id and got.t_ns == kf.t_ns and got.device_id == "dev0"
    np.testing.assert_array_equal(got.T_w_c, kf.T_w_c)
    np.testing.assert_array_equal(got.descriptors, kf.descriptors)
    assert np.max(np.abs(got.keypoints - kf.keypoints)) <= 1 / 32 + 1e-6
    both = np.isfinite(kf.depth)
    assert np.array_equal(np.isfinite(got.depth), both)
    assert np.max(np.abs(got.depth[both] / kf.depth[both] - 1)) < 5e-4
    np.testing.assert_array_equal(got.covis, kf.covis)
    assert got.imu is not None and kf.imu is not None
    assert got.imu.prev_kf_id == kf.imu.prev_kf_id
    np.testing.assert_array_equal(got.imu.cov, kf.imu.cov)
    idx, X = got.points_cam()
    assert X.shape == (idx.size, 3) and np.allclose(X[:, 2], got.depth[idx])


def test_keyframe_size_is_independent_of_imu_reference() -> None:
    a, b = make_kf(kf_id=100), make_kf(kf_id=100)
    assert b.imu is not None
    b.imu.prev_kf_id = 3
    assert encoded_size(a) == encoded_size(b)


def test_small_messages_round_trip() -> None:
    ack = KfAck("dev0", np.array([1, 2, 5]), 3, 10)
    got = decode(encode(ack))
    assert isinstance(got, KfAck) and list(got.kf_ids) == [1, 2, 5] and got.map_version == 3
    mack = MapAck("dev-1", 4, 12.5)
    assert decode(encode(mack)) == mack
    rng = np.random.default_rng(1)
    T = np.stack([_pose(rng) for _ in range(3)])
    m = MapDownlink("dev0", 5, 2, np.array([4, 8, 9]), T, n_loops=1)
    got = decode(encode(m))
    assert isinstance(got, MapDownlink) and got.version == 5 and got.base_version == 2
    np.testing.assert_array_equal(got.T_w_c, T)
    t = Telemetry("edge", "dev0", "counter", 1.5, 1.7e9, {"name": "rejected", "value": 3})
    assert decode_telemetry(encode_telemetry(t)) == t


def _obj(msg) -> dict:
    return unpack(encode(msg))


@pytest.mark.parametrize("mutate, what", [
    (lambda o: o.update(v=SCHEMA_VERSION + 1), "version"),
    (lambda o: o.update(kf_id="7"), "kf_id"),
    (lambda o: o.update(kf_id=-1), "kf_id"),
    (lambda o: o.pop("desc"), "desc"),
    (lambda o: o["desc"].update(s=[999, 32]), "desc"),
    (lambda o: o["desc"].update(d="<u2"), "desc"),
    (lambda o: o["kp"].update(s=[10**9, 2]), "kp"),
    (lambda o: o["T_w_c"].update(b=np.full(16, np.nan).tobytes()), "T_w_c"),
    (lambda o: o["T_w_c"].update(b=(2 * np.eye(4)).tobytes()), "T_w_c"),
    (lambda o: o.update(cam=[1.0, 2.0]), "cam"),
    (lambda o: o.update(wh=[10, 10]), "kp"),
    (lambda o: o.update(device_id="a/b"), "device_id"),
    (lambda o: o.update(device_id="x" * 100), "device_id"),
    (lambda o: o.update(extra=1), "unknown fields"),
    (lambda o: o["depth"].update(b=np.full(1000, -1, np.float16).tobytes()), "depth"),
    (lambda o: o.update(t="nope"), "unknown message type"),
])
def test_keyframe_validation_failures(mutate, what) -> None:
    o = _obj(make_kf())
    mutate(o)
    with pytest.raises(WireError, match=what):
        decode(pack(o))


def test_reference_poses_are_v3_and_validated() -> None:
    rng = np.random.default_rng(3)
    refs = np.stack([_pose(rng), _pose(rng)])
    plain = make_kf(50)
    kf = dataclasses.replace(plain, ref_ids=np.array([1, 3]), ref_T=refs)
    assert _obj(plain)["v"] == 1 and _obj(kf)["v"] == 3
    got = decode(encode(kf))
    assert isinstance(got, KeyframeUpload) and got.ref_ids is not None
    assert list(got.ref_ids) == [1, 3]
    np.testing.assert_array_equal(got.ref_T, refs)
    assert set(got.ref_poses()) == {1, 3} and decode(encode(plain)).ref_poses() == {}
    for mutate, what in [
            (lambda o: o.update(v=2), "unknown fields"),      # v1/v2 have no reference poses
            (lambda o: o.pop("ref_T"), "go together"),
            (lambda o: o.update(ref_ids=o["ref_ids"] | {"b": np.array([1, 7]).tobytes()}),
             "keyframe itself"),
            (lambda o: o.update(ref_ids=o["ref_ids"] | {"b": np.array([1, 1]).tobytes()}),
             "repeated"),
            (lambda o: o["ref_T"].update(s=[3, 3, 4]), "ref_T"),
            (lambda o: o["ref_T"].update(b=(2 * refs[:, :3]).tobytes()), "ref_T"),
    ]:
        o = _obj(kf)
        mutate(o)
        with pytest.raises(WireError, match=what):
            decode(pack(o))


def test_unknown_version_is_its_own_error() -> None:
    o = _obj(MapAck("dev0", 1, 0.0))
    o["v"] = 99
    with pytest.raises(WireVersionError):
        decode(pack(o))


def test_other_validation_failures() -> None:
    o = _obj(MapDownlink("dev0", 2, 3 - 2, np.array([1]), np.eye(4)[None]))
    o["base_version"] = 5
    with pytest.raises(WireError, match="base_version"):
        decode(pack(o))
    o = _obj(Telemetry("device", "dev0", "pose", 0.0, 1.0, {"frame": 1}))
    with pytest.raises(WireError, match="needs keys"):
        decode(pack(o))
    o["kind"] = "weird"
    with pytest.raises(WireError, match="kind"):
        decode(pack(o))
    with pytest.raises(WireError, match="expected 'mack'"):
        decode(encode(KfAck("dev0", np.array([1]), 0, 1)), MapAck)


def test_truncated_and_garbage_are_rejected() -> None:
    b = encode(make_kf(200))
    for cut in (0, 1, 10, len(b) // 2, len(b) - 1):
        with pytest.raises(WireError):
            decode(b[:cut])
    with pytest.raises(WireError, match="top level"):
        decode(msgpack.packb([1, 2, 3]))
    # a bin header claiming 4 GB
    with pytest.raises(WireError):
        decode(b"\x81\xa1b\xc6\xff\xff\xff\xff")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_random_bytes_only_raise_wire_error(data: bytes) -> None:
    with contextlib.suppress(WireError):
        decode(data)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 4000), st.integers(0, 255))
def test_bitflips_only_raise_wire_error(pos: int, val: int) -> None:
    b = bytearray(encode(make_kf(100, imu=True)))
    b[pos % len(b)] = val
    with contextlib.suppress(WireError):
        decode(bytes(b))


def test_keys() -> None:
    assert keys.kf_up("dev0") == "slam/dev0/kf/up"
    assert keys.map_down("dev0") == "slam/dev0/map/down"
    assert keys.ack("dev0") == "slam/dev0/ack"
    assert keys.telemetry("edge", "dev0", "latency") == "telemetry/edge/dev0/latency"
    assert keys.device_of("slam/dev7/kf/up") == "dev7"
    for bad in ("", "a/b", "a*", "x" * 65):
        with pytest.raises(ValueError):
            keys.kf_up(bad)
