"""The device's map: keyframes, map points and their observations, covisibility.

KeyFrame poses are T_w_c (world ← rectified left camera, 4x4, metres). Map points live in
growable numpy arrays (positions in world metres, one representative ORB descriptor, viewing
distance range for scale prediction, tracking counters); observations are per point a dict
kf_id → keypoint index. All mutation goes through `Map` methods under `Map.lock` (an RLock)
so tracking and the local-mapping thread can share it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slam.camera import pose_delta, se3_interpolate, se3_inv, se3_normalize


@dataclass
class KeyFrame:
    """A keyframe: features of the rectified left image + stereo depth + map-point links."""

    id: int
    t_ns: int
    T_w_c: np.ndarray                 # 4x4 world ← rectified left camera
    keypoints: np.ndarray             # (n,2) float32 px
    descriptors: np.ndarray           # (n,32) uint8
    depth: np.ndarray                 # (n,) float32 m, nan = no stereo
    point_ids: np.ndarray             # (n,) int64, -1 = no map point
    levels: np.ndarray                # (n,) int8 pyramid level
    right_x: np.ndarray               # (n,) float32 px in the rectified right image, nan = none
    # stereo-inertial state (None in stereo mode)
    velocity_w: np.ndarray | None = None      # (3,) m/s, body velocity in world
    bias: np.ndarray | None = None            # (6,) acc (m/s²) then gyro (rad/s)
    preint: Any = None                        # gtsam.PreintegratedCombinedMeasurements prev→this
    prev_kf_id: int | None = None             # keyframe the preintegration starts at
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


class Map:
    """Keyframes + map points (see module doc). Point ids are dense ints, never reused."""

    def __init__(self, scale_factor: float = 1.2, n_levels: int = 8, capacity: int = 4096) -> None:
        self.lock = threading.RLock()
        self.keyframes: dict[int, KeyFrame] = {}
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self._n = 0
        self._pos = np.zeros((capacity, 3))
        self._desc = np.zeros((capacity, 32), np.uint8)
        self._valid = np.zeros(capacity, bool)
        self._first_kf = np.zeros(capacity, np.int64)
        self._max_dist = np.zeros(capacity, np.float32)
        self._visible = np.zeros(capacity, np.int32)
        self._found = np.zeros(capacity, np.int32)
        self._obs: list[dict[int, int]] = []
        self.version = 0
        self.world_version = 0        # bumped when the map is re-expressed in a new world

    # ---------------------------------------------------------------- points
    @property
    def n_points(self) -> int:
        return int(self._valid[: self._n].sum())

    def _grow(self, extra: int) -> None:
        need = self._n + extra
        cap = len(self._valid)
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("_pos", "_desc", "_valid", "_first_kf", "_max_dist", "_visible", "_found"):
            old = getattr(self, name)
            arr = np.zeros((new, *old.shape[1:]), old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)

    def create_points(self, kf: KeyFrame, kp_idx: np.ndarray, P_w: np.ndarray) -> np.ndarray:
        """New points at P_w (m,3) observed by kf at keypoints kp_idx; links kf.point_ids."""
        with self.lock:
            m = len(kp_idx)
            self._grow(m)
            ids = np.arange(self._n, self._n + m, dtype=np.int64)
            self._n += m
            self._pos[ids] = P_w
            self._desc[ids] = kf.descriptors[kp_idx]
            self._valid[ids] = True
            self._first_kf[ids] = kf.id
            cam_center = kf.T_w_c[:3, 3]
            dist = np.linalg.norm(P_w - cam_center, axis=1)
            lvl = kf.levels[kp_idx].astype(np.float64)
            self._max_dist[ids] = dist * self.scale_factor**lvl
            self._visible[ids] = 1
            self._found[ids] = 1
            for _pid, i in zip(ids.tolist(), kp_idx.tolist(), strict=True):
                self._obs.append({kf.id: i})
            kf.point_ids[kp_idx] = ids
            self.version += 1
            return ids

    def points(self, ids: np.ndarray) -> np.ndarray:
        """(m,3) world positions of point ids."""
        return self._pos[np.asarray(ids, np.int64)].copy()

    def descriptors(self, ids: np.ndarray) -> np.ndarray:
        return self._desc[np.asarray(ids, np.int64)]

    def max_distance(self, ids: np.ndarray) -> np.ndarray:
        return self._max_dist[np.asarray(ids, np.int64)]

    def is_valid(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, np.int64)
        ok = (ids >= 0) & (ids < self._n)
        out = np.zeros(len(ids), bool)
        out[ok] = self._valid[ids[ok]]
        return out

    def set_points(self, ids: np.ndarray, P_w: np.ndarray) -> None:
        with self.lock:
            self._pos[np.asarray(ids, np.int64)] = P_w
            self.version += 1

    def observations(self, pid: int) -> dict[int, int]:
        return self._obs[pid]

    def n_observations(self, ids: np.ndarray) -> np.ndarray:
        return np.array([len(self._obs[i]) for i in np.asarray(ids).tolist()], np.int32)

    def first_keyframe(self, ids: np.ndarray) -> np.ndarray:
        return self._first_kf[np.asarray(ids, np.int64)]

    def count_visible_found(self, visible: np.ndarray, found: np.ndarray) -> None:
        """Tracking counters (ORB-SLAM's mnVisible/mnFound) for culling."""
        np.add.at(self._visible, np.asarray(visible, np.int64), 1)
        np.add.at(self._found, np.asarray(found, np.int64), 1)

    def found_ratio(self, ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, np.int64)
        return self._found[ids] / np.maximum(self._visible[ids], 1)

    def add_observation(self, pid: int, kf: KeyFrame, kp_idx: int) -> None:
        with self.lock:
            if not self._valid[pid]:
                return
            self._obs[pid][kf.id] = kp_idx
            kf.point_ids[kp_idx] = pid

    def replace_point(self, old: int, new: int) -> list[int]:
        """Merge point `old` into `new` (ORB-SLAM's MapPoint::Replace): every keyframe seeing
        old now sees new at the same keypoint, unless it already sees new (then old's
        keypoint is unlinked); tracking counters are added; old is invalidated. Returns the
        ids of the keyframes that observed old."""
        with self.lock:
            if old == new or not self._valid[old] or not self._valid[new]:
                return []
            obs_old, obs_new = self._obs[old], self._obs[new]
            for kf_id, i in obs_old.items():
                kf = self.keyframes.get(kf_id)
                if kf_id in obs_new:
                    if kf is not None and kf.point_ids[i] == old:
                        kf.point_ids[i] = -1
                    continue
                obs_new[kf_id] = i
                if kf is not None:
                    kf.point_ids[i] = new
            self._visible[new] += self._visible[old]
            self._found[new] += self._found[old]
            self._valid[old] = False
            self._obs[old] = {}
            self.version += 1
            return list(obs_old)

    def remove_observation(self, pid: int, kf_id: int) -> None:
        """Unlink one observation (e.g. a BA outlier); the point dies with < 1 observation."""
        with self.lock:
            obs = self._obs[pid]
            i = obs.pop(kf_id, None)
            kf = self.keyframes.get(kf_id)
            if i is not None and kf is not None and kf.point_ids[i] == pid:
                kf.point_ids[i] = -1
            if not obs:
                self._valid[pid] = False

    def remove_points(self, ids: np.ndarray) -> None:
        """Cull points: invalidate and unlink from every keyframe observing them."""
        with self.lock:
            for pid in np.asarray(ids, np.int64).tolist():
                if not self._valid[pid]:
                    continue
                self._valid[pid] = False
                for kf_id, i in self._obs[pid].items():
                    kf = self.keyframes.get(kf_id)
                    if kf is not None and kf.point_ids[i] == pid:
                        kf.point_ids[i] = -1
                self._obs[pid] = {}
            self.version += 1

    # ------------------------------------------------------------- keyframes
    def add_keyframe(self, kf: KeyFrame) -> None:
        """Insert kf and register its observations of existing points (kf.point_ids ≥ 0)."""
        with self.lock:
            if kf.id in self.keyframes:
                raise ValueError(f"Map.add_keyframe: keyframe id {kf.id} already in the map")
            self.keyframes[kf.id] = kf
            idx = np.flatnonzero(kf.point_ids >= 0)
            pids = kf.point_ids[idx]
            valid = self.is_valid(pids)
            kf.point_ids[idx[~valid]] = -1
            for pid, i in zip(pids[valid].tolist(), idx[valid].tolist(), strict=True):
                self._obs[pid][kf.id] = i
            self.version += 1

    def keyframe_ids(self) -> list[int]:
        return list(self.keyframes)

    def set_pose(self, kf_id: int, T_w_c: np.ndarray) -> None:
        with self.lock:
            self.keyframes[kf_id].T_w_c = np.array(T_w_c, dtype=np.float64)
            self.version += 1

    def transform_world(self, T_new_old: np.ndarray) -> None:
        """Re-express the whole map in a new world frame (poses and points)."""
        with self.lock:
            for kf in self.keyframes.values():
                kf.T_w_c = se3_normalize(T_new_old @ kf.T_w_c)
                if kf.velocity_w is not None:
                    kf.velocity_w = T_new_old[:3, :3] @ kf.velocity_w
            n = self._n
            self._pos[:n] = self._pos[:n] @ T_new_old[:3, :3].T + T_new_old[:3, 3]
            self.version += 1
            self.world_version += 1

    def apply_corrections(self, poses: dict[int, np.ndarray], world_m: float = 0.02,
                          world_rad: float = 0.01, on_edge: set[int] | None = None) -> int:
        """Merge optimised keyframe poses (T_w_c, e.g. the edge's map after a loop closure)
        consistently, as ORB-SLAM's loop correction does: each listed keyframe takes its new
        pose; keyframes newer than the newest listed one (not optimised there yet) move with
        that one's correction C = T_new · T_old⁻¹; every map point moves with the correction
        of the keyframe that created it (if that keyframe moved). A correction above world_m
        / world_rad bumps `world_version`, so a local BA built on the old map is discarded.

        `on_edge` (the keyframes the edge holds; a downlink lists only those that moved): the
        others, kept only on the device, take the correction of their edge neighbours in id
        order — interpolated on SE(3) between the previous and the next edge keyframe (an
        unlisted edge keyframe contributes the identity), the newest edge keyframe's beyond it,
        the oldest's before it — so a partial upload leaves no device keyframe behind in the
        old frame while its neighbours jump (Fig. 5 at 80 Mbit/s: 2 of 3 keyframes are
        device-only). Without `on_edge` only the listed and newer keyframes move.
        Returns how many keyframes moved."""
        with self.lock:
            corr: dict[int, np.ndarray] = {}
            for k, T in poses.items():
                kf = self.keyframes.get(int(k))
                if kf is not None:
                    # re-projected onto SE(3): C·T with a slightly non-rigid C, then C from
                    # that T, doubled the error per merge (6.8e-6 after 3 merges on V102 VI;
                    # the edge refuses poses off by > 1e-3)
                    corr[int(k)] = se3_normalize(
                        np.asarray(T, np.float64) @ se3_inv(kf.T_w_c))
            if not corr:
                return 0
            if on_edge is None:
                newest = max(corr)
                for k in self.keyframes:
                    if k > newest and k not in corr:
                        corr[k] = corr[newest]
            else:
                corr = self._propagate(corr, on_edge)
            big = False
            for k, C in corr.items():
                kf = self.keyframes[k]
                T_new = np.asarray(poses[k], np.float64) if k in poses else C @ kf.T_w_c
                kf.T_w_c = se3_normalize(T_new)
                if kf.velocity_w is not None:
                    kf.velocity_w = C[:3, :3] @ kf.velocity_w
                d_m, d_rad = pose_delta(np.eye(4), C)
                big = big or d_m > world_m or d_rad > world_rad
            n = self._n
            ref = self._first_kf[:n]
            ids = np.array(sorted(corr), dtype=np.int64)
            Cs = np.stack([corr[int(k)] for k in ids])
            j = np.clip(np.searchsorted(ids, ref), 0, len(ids) - 1)
            m = self._valid[:n] & (ids[j] == ref)       # points created by a moved keyframe
            if m.any():
                P, Cm = self._pos[:n][m], Cs[j[m]]
                self._pos[:n][m] = np.einsum("nij,nj->ni", Cm[:, :3, :3], P) + Cm[:, :3, 3]
            self.version += 1
            if big:
                self.world_version += 1
            return len(corr)

    def _propagate(self, corr: dict[int, np.ndarray], on_edge: set[int]
                   ) -> dict[int, np.ndarray]:
        """Corrections of every keyframe from those of the edge keyframes (see
        apply_corrections); unlisted edge keyframes keep their pose (identity, left out)."""
        edge = sorted({int(k) for k in on_edge if int(k) in self.keyframes} | set(corr))
        eye = np.eye(4)
        C_of = {k: corr.get(k, eye) for k in edge}
        out = dict(corr)
        ids = np.array(edge)
        for k in self.keyframes:
            if k in C_of:
                continue
            i = int(np.searchsorted(ids, k))
            if i == 0:
                C = C_of[edge[0]]
            elif i == len(edge):
                C = C_of[edge[-1]]
            else:
                a, b = edge[i - 1], edge[i]
                C = se3_interpolate(C_of[a], C_of[b], (k - a) / (b - a))
            if not np.array_equal(C, eye):
                out[k] = C
        return out

    def covisibility(self, kf_id: int) -> dict[int, int]:
        """Other keyframe id → number of map points shared with kf_id."""
        with self.lock:
            kf = self.keyframes[kf_id]
            counts: dict[int, int] = {}
            pids = kf.point_ids[kf.point_ids >= 0]
            for pid in pids.tolist():
                for other in self._obs[pid]:
                    if other != kf_id:
                        counts[other] = counts.get(other, 0) + 1
            return counts

    def local_point_ids(self, kf_ids: list[int]) -> np.ndarray:
        """Unique valid map point ids observed by any of kf_ids."""
        with self.lock:
            arrs = [self.keyframes[k].point_ids for k in kf_ids if k in self.keyframes]
        if not arrs:
            return np.zeros(0, np.int64)
        ids = np.unique(np.concatenate(arrs))
        ids = ids[ids >= 0]
        return ids[self.is_valid(ids)]

    def recent_point_ids(self, since_kf_id: int) -> np.ndarray:
        """Valid points first observed by a keyframe with id ≥ since_kf_id."""
        ids = np.flatnonzero(self._valid[: self._n] & (self._first_kf[: self._n] >= since_kf_id))
        return ids.astype(np.int64)
