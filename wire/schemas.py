"""All message schemas of the testbed (DESIGN §6), versioned msgpack maps.

Every message is a msgpack map {"v": <schema version>, "t": <type tag>, ...fields}. Arrays are
raw little-endian bytes + dtype + shape (wire.codec). `decode(b)` dispatches on the tag and
validates every field strictly (types, sizes, ranges, max lengths), raising `WireError`
(a ValueError) naming the field; an unknown version raises `WireVersionError` (a WireError).

Frames and units: T_w_c is world ← rectified left camera, metres. Keypoints are rectified-left
pixels. Depth is metres along the camera z axis (NaN where no stereo depth); with the pinhole
intrinsics in the message the edge back-projects X_c = depth · K⁻¹ [u, v, 1]ᵀ, so map points
travel as (keypoint, depth) rather than ids + positions (4 bytes vs 20 per feature).

Compact encodings (the 40 KB target at 1000 features):
    keypoints   uint16 fixed point, 1/16 px (max 4095.9 px, error ≤ 1/32 px)
    descriptors uint8 (n, 32)  — ORB, incompressible
    depth       float16 (n,)   — relative error ≤ 0.05 %
    point_ids   optional int64 (n,) (omitted by default; -1 = none)
    covis       int64 (m, 2)   — [other keyframe id, shared map points]
    imu         optional fixed-width float64 block (ImuDelta.pack), so the size of a keyframe
                message does not depend on which keyframe the delta refers to.
IMU choice: preintegrated deltas (ΔR, Δv, Δp, Δt, biases, 9×9 covariance of [δφ, δv, δp])
from the previous *uploaded* keyframe `imu.prev_kf_id` to this one (wire.imu composes the
per-keyframe deltas when intermediate keyframes were not uploaded).
    imu_cal     optional (v2) fixed-width float64 block (ImuCalib.pack): camera–IMU extrinsic
                T_b_c, gravity in the device's world frame, bias random walks — what the
                edge needs to turn `imu` into an IMU factor on body poses; sent with every
                keyframe of a stereo-inertial device (a message is self-contained, as the
                edge stores and replays raw messages).
    ref_ids, ref_T  optional (v3) int64 (m,) + float64 (m,3,4): the device's poses T_w_r (top
                3×4 rows) of keyframes r — those the edge links this keyframe to: its
                strongest uploaded covisible keyframes and the nearest earlier uploaded one —
                read at the same instant as T_w_c, in the same world frame. The edge's
                device-derived between-factors use T_r_c = T_w_r⁻¹ T_w_c from one message, which
                stays right when the device's world frame moves between uploads (it merges
                the edge's map like a loop correction); a pose stored from r's own, earlier
                message may be in an older frame.

Versions: this code reads every version in SUPPORTED_VERSIONS; SCHEMA_VERSION is the newest.
v2 = v1 + the optional `imu_cal` field of keyframe uploads (a v1 message carrying it is
rejected); v3 = v2 + the optional `ref_ids`/`ref_T` pair (a v1/v2 message carrying them is
rejected); all other layouts are identical. A writer uses the lowest version that expresses the
message — v3 for a keyframe carrying reference poses, else v2 for one carrying `imu_cal`, else
v1 — so older readers keep reading what they can express and stored v1/v2 messages still decode
(the edge then falls back to the poses stored from earlier messages).

`encoded_size(msg)` is the exact byte count that goes on the wire (the `d` of Problem 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wire.codec import (
    WireError,
    WireVersionError,
    arr,
    check_pose,
    get_arr,
    get_bool,
    get_float,
    get_int,
    get_str,
    pack,
    unpack,
)
from wire.keys import check_device_id

__all__ = [
    "KF_PX_SCALE", "MAX_COVIS", "MAX_FEATURES", "MAX_MAP_KEYFRAMES", "MAX_REFS", "SCHEMA_VERSION",
    "SUPPORTED_VERSIONS", "TELEMETRY_KINDS", "ImuCalib", "ImuDelta", "KeyframeUpload", "KfAck",
    "MapAck", "MapDownlink", "Telemetry", "WireError", "WireVersionError", "decode",
    "decode_telemetry", "encode", "encode_telemetry", "encoded_size",
]

SCHEMA_VERSION = 3
SUPPORTED_VERSIONS = (1, 2, 3)
_V1 = 1                      # layouts unchanged since v1 are written as v1
_V_IMU_CAL = 2               # keyframe uploads with `imu_cal`
_V_REFS = 3                  # keyframe uploads with `ref_ids` / `ref_T`
MAX_REFS = 64
MAX_FEATURES = 8000
MAX_COVIS = 2000
MAX_MAP_KEYFRAMES = 100_000
MAX_ID = (1 << 53) - 1
KF_PX_SCALE = 16.0          # keypoint fixed point: 1/16 pixel
MAX_DEPTH_M = 1000.0
IMU_BLOCK = 1 + 1 + 9 + 3 + 3 + 3 + 3 + 81   # prev id, dt, dR, dv, dp, bg, ba, cov(9x9)
IMU_CAL_BLOCK = 16 + 3 + 2                     # T_b_c (4x4), gravity_w, gyro/acc walks

TELEMETRY_KINDS: dict[str, tuple[str, ...]] = {
    "pose": ("frame", "t_s", "T_w_b", "tracked"),
    "keyframe": ("kf_id", "t_s", "role", "T_w_b"),
    "latency": ("stage", "ms"),
    "bytes": ("direction", "bytes", "window_s"),
    "budget": ("D_bytes", "window_s"),
    "capacity": ("direction", "bps"),
    "counter": ("name", "value"),
    "fault": ("what",),
    "run": ("event",),
    "kf_event": ("kf_id", "event"),   # event: created|received|in_map|on_device (EVAL)
}
TELEMETRY_ROLES = ("device", "edge", "netem")


def _header(obj: dict[str, Any], tag: str) -> int:
    v = obj.get("v")
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"{tag}.v: missing or not an integer schema version")
    if v not in SUPPORTED_VERSIONS:
        raise WireVersionError(f"{tag}.v: unknown schema version {v} (this reads "
                               f"{list(SUPPORTED_VERSIONS)})")
    return v


def _dev(obj: dict[str, Any], where: str) -> str:
    s = get_str(obj, "device_id", where, 64)
    try:
        return check_device_id(s)
    except ValueError as e:
        raise WireError(f"{where}.device_id: {e}") from None


@dataclass
class ImuDelta:
    """Preintegrated IMU from keyframe `prev_kf_id` to this keyframe (body frame, SI units).

    dR (3×3) rotation b_prev ← b_this increment, dv (m/s) and dp (m) as in Forster et al.,
    dt_s duration, bias_g (rad/s) / bias_a (m/s²) the linearisation biases, cov 9×9 over
    [δφ, δv, δp]."""

    prev_kf_id: int
    dt_s: float
    dR: np.ndarray  # noqa: N815
    dv: np.ndarray
    dp: np.ndarray
    bias_g: np.ndarray
    bias_a: np.ndarray
    cov: np.ndarray

    def pack(self) -> np.ndarray:
        """Fixed-width float64 block of IMU_BLOCK values (ids are exact below 2**53)."""
        return np.concatenate([
            [float(self.prev_kf_id), self.dt_s], np.ravel(self.dR), self.dv, self.dp,
            self.bias_g, self.bias_a, np.ravel(self.cov)]).astype(np.float64)

    @classmethod
    def unpack(cls, b: np.ndarray, w: str) -> ImuDelta:
        """Inverse of pack, with validation."""
        if not np.all(np.isfinite(b)):
            raise WireError(f"{w}: non-finite value")
        pid = b[0]
        if pid != math.floor(pid) or not 0 <= pid <= MAX_ID:
            raise WireError(f"{w}.prev_kf_id: {pid} is not a valid keyframe id")
        if not 0 < b[1] <= 3600:
            raise WireError(f"{w}.dt_s: {b[1]} outside (0, 3600]")
        dR = b[2:11].reshape(3, 3)
        if np.max(np.abs(dR)) > 1.001 or not np.allclose(dR @ dR.T, np.eye(3), atol=1e-3) \
                or np.linalg.det(dR) <= 0:
            raise WireError(f"{w}.dR: not a rotation")
        cov = b[23:].reshape(9, 9)
        if np.max(np.abs(b[11:])) > 1e12 or not np.allclose(
                cov, cov.T, atol=1e-9 + 1e-6 * np.max(np.abs(cov))):
            raise WireError(f"{w}: values beyond 1e12 or covariance not symmetric")
        try:   # an IMU factor's noise model needs Σ ≻ 0
            np.linalg.cholesky(0.5 * (cov + cov.T))
        except np.linalg.LinAlgError:
            raise WireError(f"{w}.cov: not positive definite") from None
        return cls(int(pid), float(b[1]), dR.copy(), b[11:14].copy(), b[14:17].copy(),
                   b[17:20].copy(), b[20:23].copy(), cov.copy())


@dataclass
class ImuCalib:
    """What turns an ImuDelta into an IMU factor (v2): T_b_c (4×4) body/IMU ← rectified left
    camera (the pose of the camera in the IMU frame), gravity_w (m/s², world frame of the
    uploaded poses, e.g. (0, 0, −9.81) for a z-up gravity-aligned world), gyro_walk
    (rad/s²/√Hz) and acc_walk (m/s³/√Hz) the continuous-time bias random walks."""

    T_b_c: np.ndarray
    gravity_w: np.ndarray
    gyro_walk: float
    acc_walk: float

    def pack(self) -> np.ndarray:
        """Fixed-width float64 block of IMU_CAL_BLOCK values."""
        return np.concatenate([np.ravel(self.T_b_c), self.gravity_w,
                               [self.gyro_walk, self.acc_walk]]).astype(np.float64)

    @classmethod
    def unpack(cls, b: np.ndarray, w: str) -> ImuCalib:
        """Inverse of pack, with validation (rigid extrinsic, |g| in [1, 100] m/s², walks in
        (0, 10])."""
        if not np.all(np.isfinite(b)):
            raise WireError(f"{w}: non-finite value")
        T = check_pose(b[:16].reshape(4, 4).copy(), f"{w}.T_b_c")
        g = b[16:19].copy()
        if not 1.0 <= float(np.linalg.norm(g)) <= 100.0:
            raise WireError(f"{w}.gravity_w: |g| = {np.linalg.norm(g):.3g} outside [1, 100]")
        if not (0 < b[19] <= 10 and 0 < b[20] <= 10):
            raise WireError(f"{w}: random walks must be in (0, 10]")
        return cls(T, g, float(b[19]), float(b[20]))

    def matches(self, other: ImuCalib, tol: float = 1e-9) -> bool:
        """Same calibration (within tol)."""
        return bool(np.allclose(self.pack(), other.pack(), atol=tol, rtol=0))


def _refs(o: dict[str, Any], w: str, kf_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated (ref_ids (m,), ref_T (m,4,4)) of a v3 keyframe upload."""
    ids = get_arr(o, "ref_ids", w, "<i8", ((0, MAX_REFS),))
    rows = get_arr(o, "ref_T", w, "<f8", (ids.size, 3, 4))
    if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
        raise WireError(f"{w}.ref_ids: out of range")
    if np.unique(ids).size != ids.size or kf_id in ids.tolist():
        raise WireError(f"{w}.ref_ids: repeated id or the keyframe itself")
    T = np.zeros((ids.size, 4, 4))
    T[:, :3, :], T[:, 3, 3] = rows, 1.0
    for i in range(ids.size):
        check_pose(T[i], f"{w}.ref_T[{i}]")
    return ids, T


@dataclass
class KeyframeUpload:
    """One keyframe, device → edge. Arrays in memory: keypoints float32 (n,2), descriptors
    uint8 (n,32), depth float32 (n,), covis int64 (m,2); intrinsics of the rectified left
    camera (pixels) and the stereo baseline (m); ref_ids (m,) / ref_T (m,4,4): the device's
    poses of other keyframes at the instant T_w_c was read (None: not sent; see module doc)."""

    device_id: str
    kf_id: int
    t_ns: int
    T_w_c: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    depth: np.ndarray
    covis: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int
    imu: ImuDelta | None = None
    point_ids: np.ndarray | None = None
    imu_cal: ImuCalib | None = None
    ref_ids: np.ndarray | None = None
    ref_T: np.ndarray | None = None  # noqa: N815
    TAG = "kf"

    def version(self) -> int:
        """The lowest schema version that expresses this message."""
        if self.ref_ids is not None:
            return _V_REFS
        return _V_IMU_CAL if self.imu_cal is not None else _V1

    def ref_poses(self) -> dict[int, np.ndarray]:
        """{keyframe id: the device's T_w_r in this message's world frame} ({} if none)."""
        if self.ref_ids is None or self.ref_T is None:
            return {}
        return {int(k): T for k, T in zip(self.ref_ids.tolist(), self.ref_T, strict=True)}

    def to_obj(self) -> dict[str, Any]:
        """Wire map (see module docstring for the compact encodings)."""
        kp = np.clip(np.rint(np.asarray(self.keypoints, np.float64) * KF_PX_SCALE), 0, 65535)
        if (self.ref_ids is None) != (self.ref_T is None):
            raise ValueError("ref_ids and ref_T go together")
        o: dict[str, Any] = {
            "v": self.version(), "t": self.TAG,
            "device_id": self.device_id,
            "kf_id": int(self.kf_id), "t_ns": int(self.t_ns),
            "T_w_c": arr(self.T_w_c, "<f8"), "kp": arr(kp, "<u2"),
            "desc": arr(self.descriptors, "|u1"), "depth": arr(self.depth, "<f2"),
            "covis": arr(np.asarray(self.covis, np.int64).reshape(-1, 2), "<i8"),
            "cam": [float(self.fx), float(self.fy), float(self.cx), float(self.cy),
                    float(self.baseline_m)],
            "wh": [int(self.width), int(self.height)],
        }
        if self.imu is not None:
            o["imu"] = arr(self.imu.pack(), "<f8")
        if self.point_ids is not None:
            o["pids"] = arr(self.point_ids, "<i8")
        if self.imu_cal is not None:
            o["imu_cal"] = arr(self.imu_cal.pack(), "<f8")
        if self.ref_ids is not None and self.ref_T is not None:
            ids = np.asarray(self.ref_ids, np.int64).reshape(-1)
            T = np.asarray(self.ref_T, np.float64).reshape(ids.size, 4, 4)
            o["ref_ids"] = arr(ids, "<i8")
            o["ref_T"] = arr(T[:, :3, :], "<f8")
        return o

    @classmethod
    def from_obj(cls, o: dict[str, Any]) -> KeyframeUpload:
        """Validate a wire map into a KeyframeUpload."""
        w = cls.TAG
        T = check_pose(get_arr(o, "T_w_c", w, "<f8", (4, 4)), f"{w}.T_w_c")
        kp = get_arr(o, "kp", w, "<u2", ((0, MAX_FEATURES), 2))
        n = kp.shape[0]
        desc = get_arr(o, "desc", w, "|u1", (n, 32))
        depth = get_arr(o, "depth", w, "<f2", (n,)).astype(np.float32)
        ok = np.isnan(depth) | ((depth > 0) & (depth <= MAX_DEPTH_M))
        if not np.all(ok):
            raise WireError(f"{w}.depth: values must be NaN or in (0, {MAX_DEPTH_M}] m")
        covis = get_arr(o, "covis", w, "<i8", ((0, MAX_COVIS), 2))
        if covis.size and (covis.min() < 0 or covis[:, 0].max() > MAX_ID):
            raise WireError(f"{w}.covis: ids and weights must be ≥ 0")
        cam, wh = o.get("cam"), o.get("wh")
        if not (isinstance(cam, list) and len(cam) == 5 and all(
                isinstance(x, float) and math.isfinite(x) for x in cam)):
            raise WireError(f"{w}.cam: expected [fx, fy, cx, cy, baseline_m] floats")
        if not (cam[0] > 0 and cam[1] > 0 and cam[2] >= 0 and cam[3] >= 0 and cam[4] > 0):
            raise WireError(f"{w}.cam: fx, fy, baseline must be > 0, cx, cy ≥ 0")
        if not (isinstance(wh, list) and len(wh) == 2 and all(
                isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 4095 for x in wh)):
            raise WireError(f"{w}.wh: expected [width, height] integers in [1, 4095]")
        kpf = kp.astype(np.float32) / np.float32(KF_PX_SCALE)
        if n and (kpf[:, 0].max() > wh[0] or kpf[:, 1].max() > wh[1]):
            raise WireError(f"{w}.kp: keypoint outside the {wh[0]}x{wh[1]} image")
        imu = None
        if "imu" in o:
            imu = ImuDelta.unpack(get_arr(o, "imu", w, "<f8", (IMU_BLOCK,)), f"{w}.imu")
        pids = get_arr(o, "pids", w, "<i8", (n,)) if "pids" in o else None
        kf_id = get_int(o, "kf_id", w, 0, MAX_ID)
        if imu is not None and imu.prev_kf_id == kf_id:
            raise WireError(f"{w}.imu.prev_kf_id: the delta refers to the keyframe itself")
        known = {"v", "t", "device_id", "kf_id", "t_ns", "T_w_c", "kp", "desc", "depth",
                 "covis", "cam", "wh", "imu", "pids"}
        imu_cal = None
        version = _header(o, w)
        if version >= 2:
            known.add("imu_cal")
            if "imu_cal" in o:
                imu_cal = ImuCalib.unpack(get_arr(o, "imu_cal", w, "<f8", (IMU_CAL_BLOCK,)),
                                          f"{w}.imu_cal")
        ref_ids = ref_T = None
        if version >= _V_REFS:
            known |= {"ref_ids", "ref_T"}
            if ("ref_ids" in o) != ("ref_T" in o):
                raise WireError(f"{w}.ref_ids: ref_ids and ref_T go together")
            if "ref_ids" in o:
                ref_ids, ref_T = _refs(o, w, kf_id)
        extra = set(o) - known
        if extra:
            raise WireError(f"{w}: unknown fields {sorted(extra)} (schema v{version})")
        return cls(
            device_id=_dev(o, w), kf_id=kf_id,
            t_ns=get_int(o, "t_ns", w, 0, (1 << 63) - 1), T_w_c=T, keypoints=kpf,
            descriptors=desc, depth=depth, covis=covis, fx=cam[0], fy=cam[1], cx=cam[2],
            cy=cam[3], baseline_m=cam[4], width=wh[0], height=wh[1], imu=imu, point_ids=pids,
            imu_cal=imu_cal, ref_ids=ref_ids, ref_T=ref_T)

    def points_cam(self) -> tuple[np.ndarray, np.ndarray]:
        """(indices with depth, (m,3) points in the camera frame, metres)."""
        idx = np.flatnonzero(np.isfinite(self.depth))
        z = self.depth[idx].astype(np.float64)
        u, v = self.keypoints[idx, 0], self.keypoints[idx, 1]
        X = np.stack([(u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z], axis=1)
        return idx, X


@dataclass
class KfAck:
    """Edge → device: keyframe ids now stored (including re-acks of duplicates)."""

    device_id: str
    kf_ids: np.ndarray
    map_version: int
    n_stored: int
    TAG = "ack"

    def to_obj(self) -> dict[str, Any]:
        """Wire map."""
        return {"v": _V1, "t": self.TAG, "device_id": self.device_id,
                "ids": arr(np.asarray(self.kf_ids, np.int64), "<i8"),
                "map_version": int(self.map_version), "n_stored": int(self.n_stored)}

    @classmethod
    def from_obj(cls, o: dict[str, Any]) -> KfAck:
        """Validate."""
        w = cls.TAG
        ids = get_arr(o, "ids", w, "<i8", ((0, MAX_MAP_KEYFRAMES),))
        if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
            raise WireError(f"{w}.ids: out of range")
        return cls(_dev(o, w), ids, get_int(o, "map_version", w, 0, MAX_ID),
                   get_int(o, "n_stored", w, 0, MAX_ID))


@dataclass
class MapAck:
    """Device → edge heartbeat: the map version the device has merged (0 = none yet)."""

    device_id: str
    map_version: int
    seq_time_s: float
    TAG = "mack"

    def to_obj(self) -> dict[str, Any]:
        """Wire map."""
        return {"v": _V1, "t": self.TAG, "device_id": self.device_id,
                "map_version": int(self.map_version), "seq_time_s": float(self.seq_time_s)}

    @classmethod
    def from_obj(cls, o: dict[str, Any]) -> MapAck:
        """Validate."""
        w = cls.TAG
        return cls(_dev(o, w), get_int(o, "map_version", w, 0, MAX_ID),
                   get_float(o, "seq_time_s", w, -1e9, 1e9))


@dataclass
class MapDownlink:
    """Edge → device: optimised poses T_w_c (m,4,4) of the keyframes `kf_ids` changed since
    `base_version`, bringing the device to `version`. `full` = every keyframe is included."""

    device_id: str
    version: int
    base_version: int
    kf_ids: np.ndarray
    T_w_c: np.ndarray
    n_loops: int = 0
    full: bool = False
    TAG = "map"

    def to_obj(self) -> dict[str, Any]:
        """Wire map."""
        return {"v": _V1, "t": self.TAG, "device_id": self.device_id,
                "version": int(self.version), "base_version": int(self.base_version),
                "ids": arr(np.asarray(self.kf_ids, np.int64), "<i8"),
                "T_w_c": arr(np.asarray(self.T_w_c, np.float64).reshape(-1, 4, 4), "<f8"),
                "n_loops": int(self.n_loops), "full": bool(self.full)}

    @classmethod
    def from_obj(cls, o: dict[str, Any]) -> MapDownlink:
        """Validate."""
        w = cls.TAG
        ids = get_arr(o, "ids", w, "<i8", ((0, MAX_MAP_KEYFRAMES),))
        if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
            raise WireError(f"{w}.ids: out of range")
        T = get_arr(o, "T_w_c", w, "<f8", (ids.size, 4, 4))
        for i in range(T.shape[0]):
            check_pose(T[i], f"{w}.T_w_c[{i}]")
        version = get_int(o, "version", w, 1, MAX_ID)
        base = get_int(o, "base_version", w, 0, MAX_ID)
        if base >= version:
            raise WireError(f"{w}.base_version: {base} must be < version {version}")
        return cls(_dev(o, w), version, base, ids, T, get_int(o, "n_loops", w, 0, MAX_ID),
                   get_bool(o, "full", w))


@dataclass
class Telemetry:
    """One telemetry record (INTERFACES.md). seq_time_s: sequence time; wall_time_s: Unix."""

    role: str
    device_id: str
    kind: str
    seq_time_s: float
    wall_time_s: float
    payload: dict[str, Any] = field(default_factory=dict)
    TAG = "tel"

    def to_obj(self) -> dict[str, Any]:
        """Wire map."""
        return {"v": _V1, "t": self.TAG, "role": self.role,
                "device_id": self.device_id, "kind": self.kind,
                "seq_time_s": float(self.seq_time_s), "wall_time_s": float(self.wall_time_s),
                "payload": self.payload}

    @classmethod
    def from_obj(cls, o: dict[str, Any]) -> Telemetry:
        """Validate: known role and kind, payload a map holding the kind's keys."""
        w = cls.TAG
        role = get_str(o, "role", w, 16)
        if role not in TELEMETRY_ROLES:
            raise WireError(f"{w}.role: {role!r} not one of {TELEMETRY_ROLES}")
        kind = get_str(o, "kind", w, 32)
        if kind not in TELEMETRY_KINDS:
            raise WireError(f"{w}.kind: {kind!r} not one of {sorted(TELEMETRY_KINDS)}")
        payload = o.get("payload")
        if not isinstance(payload, dict):
            raise WireError(f"{w}.payload: expected a map")
        missing = [k for k in TELEMETRY_KINDS[kind] if k not in payload]
        if missing:
            raise WireError(f"{w}.payload: kind {kind!r} needs keys {missing}")
        return cls(role, _dev(o, w), kind, get_float(o, "seq_time_s", w, -1e12, 1e12),
                   get_float(o, "wall_time_s", w, 0.0, 1e11), payload)



Message = KeyframeUpload | KfAck | MapAck | MapDownlink | Telemetry
_BY_TAG: dict[str, Any] = {c.TAG: c for c in (KeyframeUpload, KfAck, MapAck, MapDownlink,
                                               Telemetry)}


def encode(msg: Message) -> bytes:
    """Message → bytes (msgpack)."""
    return pack(msg.to_obj())


def encoded_size(msg: Message) -> int:
    """Exact number of bytes `encode(msg)` puts on the wire (the d of Problem 2)."""
    return len(encode(msg))


def decode(data: bytes, expect: type | None = None) -> Message:
    """Bytes → validated message (of class `expect` if given); WireError otherwise."""
    o = unpack(data)
    tag = o.get("t")
    cls = _BY_TAG.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise WireError(f"message.t: unknown message type {tag!r}")
    _header(o, tag)
    if expect is not None and cls is not expect:
        raise WireError(f"message.t: got {tag!r}, expected {expect.TAG!r}")
    try:
        return cls.from_obj(o)
    except WireError:
        raise
    except (TypeError, ValueError, KeyError, IndexError, OverflowError) as e:
        raise WireError(f"{tag}: malformed ({type(e).__name__}: {e})") from None


def encode_telemetry(t: Telemetry) -> bytes:
    """Telemetry → bytes."""
    return encode(t)


def decode_telemetry(b: bytes) -> Telemetry:
    """Bytes → Telemetry (WireError if malformed)."""
    msg = decode(b, Telemetry)
    assert isinstance(msg, Telemetry)
    return msg
