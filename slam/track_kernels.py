"""Compiled (numba) tracking kernels: projection search and pose-only Gauss–Newton.

Projection search (map points projected into a frame → keypoint matches):

The same rule as the numpy path of `Tracker.search_by_projection` (features.radius_pairs +
best_unique_matches), in one pass over a keypoint grid instead of materialising all
candidate pairs: for query q (projected point at pixel q_xy, predicted right column q_ur,
predicted pyramid level q_lv, search radius q_rad px) the candidates are keypoints k with
|kp_xy[k] − q_xy| ≤ q_rad, |kp_lv[k] − q_lv| ≤ 1 and, where k has a right column,
|kp_rx[k] − q_ur| ≤ q_rad. The best candidate is the lowest Hamming distance (ties: lowest k),
accepted if ≤ max_hamming and < ratio · second-lowest distance (when there is a second);
then each keypoint keeps the accepted query with the lowest distance (ties: lowest q).
Returns (query idx, keypoint idx) ordered by keypoint index.

Pose-only GN (`pose_gn`): the loop of pose_opt.optimize_pose (same residuals, Jacobian,
Huber weights, rounds, inlier rule and stopping), accumulating the 6x6 normal equations per
point instead of through numpy temporaries; equal to the numpy path up to float rounding.

`AVAILABLE` is False when numba cannot be imported or ADAPTSLAM_NO_NUMBA is set (callers then
use the numpy path). Functions are `numba.njit(cache=True, nogil=True)`.
"""

from __future__ import annotations

import math
import time

import numpy as np

from slam.numba_jit import AVAILABLE, njit  # noqa: F401 (AVAILABLE: callers read it here)

POPCOUNT8 = np.array([bin(i).count("1") for i in range(256)], np.int32)
_BIG = 1 << 30


@njit
def _search(kp_xy: np.ndarray, kp_lv: np.ndarray, kp_desc: np.ndarray, kp_rx: np.ndarray,
            q_xy: np.ndarray, q_ur: np.ndarray, q_lv: np.ndarray, q_rad: np.ndarray,
            q_desc: np.ndarray, max_hamming: int, ratio: float, cell: float,
            pop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = kp_xy.shape[0]
    m = q_xy.shape[0]
    xmax = 1.0
    ymax = 1.0
    for i in range(n):
        xmax = max(xmax, kp_xy[i, 0])
        ymax = max(ymax, kp_xy[i, 1])
    gw = int(xmax / cell) + 1
    gh = int(ymax / cell) + 1
    start = np.zeros(gw * gh + 1, np.int64)
    cid = np.empty(n, np.int64)
    for i in range(n):
        cx = min(max(int(kp_xy[i, 0] / cell), 0), gw - 1)
        cy = min(max(int(kp_xy[i, 1] / cell), 0), gh - 1)
        cid[i] = cy * gw + cx
        start[cid[i] + 1] += 1
    for c in range(gw * gh):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    best_k = np.full(m, -1, np.int64)
    best_d = np.full(m, _BIG, np.int64)
    for q in range(m):
        x = q_xy[q, 0]
        y = q_xy[q, 1]
        r = q_rad[q]
        if x + r < 0.0 or y + r < 0.0:
            continue
        x0 = max(int((x - r) / cell), 0)
        y0 = max(int((y - r) / cell), 0)
        x1 = min(int((x + r) / cell), gw - 1)
        y1 = min(int((y + r) / cell), gh - 1)
        lv = q_lv[q]
        b1 = _BIG
        b2 = _BIG
        bk = -1
        for cy in range(y0, y1 + 1):
            for cx in range(x0, x1 + 1):
                c = cy * gw + cx
                for t in range(start[c], start[c + 1]):
                    k = order[t]
                    kl = kp_lv[k]
                    if kl < lv - 1 or kl > lv + 1:
                        continue
                    dx = kp_xy[k, 0] - x
                    dy = kp_xy[k, 1] - y
                    if dx * dx + dy * dy > r * r:
                        continue
                    rx = kp_rx[k]
                    if rx == rx and abs(q_ur[q] - rx) > r:
                        continue
                    d = 0
                    for j in range(32):
                        d += pop[q_desc[q, j] ^ kp_desc[k, j]]
                    if d < b1 or (d == b1 and k < bk):
                        b2 = b1
                        b1 = d
                        bk = k
                    elif d < b2:
                        b2 = d
        if bk >= 0 and b1 <= max_hamming and (ratio < 0.0 or b2 == _BIG or b1 < ratio * b2):
            best_k[q] = bk
            best_d[q] = b1
    owner = np.full(n, -1, np.int64)
    for q in range(m):
        k = best_k[q]
        if k >= 0 and (owner[k] < 0 or best_d[q] < best_d[owner[k]]):
            owner[k] = q
    cnt = 0
    for k in range(n):
        if owner[k] >= 0:
            cnt += 1
    qo = np.empty(cnt, np.int64)
    ko = np.empty(cnt, np.int64)
    j = 0
    for k in range(n):
        if owner[k] >= 0:
            qo[j] = owner[k]
            ko[j] = k
            j += 1
    return qo, ko


def project_search(kp_xy: np.ndarray, kp_lv: np.ndarray, kp_desc: np.ndarray,
                   kp_rx: np.ndarray, q_xy: np.ndarray, q_ur: np.ndarray, q_lv: np.ndarray,
                   q_rad: np.ndarray, q_desc: np.ndarray, max_hamming: int,
                   ratio: float | None) -> tuple[np.ndarray, np.ndarray]:
    """See module doc. Pixel arrays float, levels int, descriptors (·,32) uint8."""
    if len(kp_xy) == 0 or len(q_xy) == 0:
        z = np.zeros(0, np.int64)
        return z, z
    cell = float(max(8.0, np.median(q_rad)))
    return _search(np.ascontiguousarray(kp_xy, np.float64), np.ascontiguousarray(kp_lv, np.int64),
                   np.ascontiguousarray(kp_desc, np.uint8),
                   np.ascontiguousarray(kp_rx, np.float64),
                   np.ascontiguousarray(q_xy, np.float64), np.ascontiguousarray(q_ur, np.float64),
                   np.ascontiguousarray(q_lv, np.int64), np.ascontiguousarray(q_rad, np.float64),
                   np.ascontiguousarray(q_desc, np.uint8), int(max_hamming),
                   -1.0 if ratio is None else float(ratio), cell, POPCOUNT8)


@njit
def _exp_left(dx: np.ndarray, T: np.ndarray) -> np.ndarray:
    """se3_exp(dx) @ T (as slam.camera.se3_exp)."""
    rho = dx[:3]
    phi = dx[3:]
    theta = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    K = np.zeros((3, 3))
    K[0, 1], K[0, 2], K[1, 0] = -phi[2], phi[1], phi[2]
    K[1, 2], K[2, 0], K[2, 1] = -phi[0], -phi[1], phi[0]
    Id = np.eye(3)
    if theta < 1e-10:
        R = Id + K
        V = Id + 0.5 * K
    else:
        Kn = K / theta
        R = Id + math.sin(theta) * Kn + (1 - math.cos(theta)) * (Kn @ Kn)
        V = Id + (1 - math.cos(theta)) / theta**2 * K + (theta - math.sin(theta)) / theta**3 \
            * (K @ K)
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = V @ rho
    return E @ T


@njit
def _residual(T: np.ndarray, P: np.ndarray, meas: np.ndarray, st: bool, fx: float, fy: float,
              cx: float, cy: float, bf: float, out: np.ndarray) -> float:
    """Residual into out (3,), returns camera z (as pose_opt.residuals)."""
    X = T[0, 0] * P[0] + T[0, 1] * P[1] + T[0, 2] * P[2] + T[0, 3]
    Y = T[1, 0] * P[0] + T[1, 1] * P[1] + T[1, 2] * P[2] + T[1, 3]
    Z = T[2, 0] * P[0] + T[2, 1] * P[1] + T[2, 2] * P[2] + T[2, 3]
    z = Z if Z > 1e-6 else 1e-6
    u = fx * X / z + cx
    out[0] = meas[0] - u
    out[1] = meas[1] - (fy * Y / z + cy)
    out[2] = meas[2] - (u - bf / z) if st else 0.0
    return Z


@njit
def _pose_gn(T0: np.ndarray, P_w: np.ndarray, meas: np.ndarray, stereo: np.ndarray,
             info: np.ndarray, th: np.ndarray, fx: float, fy: float, cx: float, cy: float,
             bf: float, rounds: int, iterations: int) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    m = P_w.shape[0]
    T = T0.copy()
    inl = np.ones(m, np.bool_)
    chi2 = np.zeros(m)
    r = np.zeros(3)
    J = np.zeros((3, 6))
    for rnd in range(rounds):
        robust = rnd < rounds - 1
        for _ in range(iterations):
            H = np.zeros((6, 6))
            g = np.zeros(6)
            for i in range(m):
                if not inl[i]:
                    continue
                _residual(T, P_w[i], meas[i], stereo[i], fx, fy, cx, cy, bf, r)
                w = info[i]
                if robust:
                    e = math.sqrt((r[0] ** 2 + r[1] ** 2 + r[2] ** 2) * w)
                    delta = math.sqrt(th[i])
                    if e > delta:
                        w = w * delta / max(e, 1e-12)
                P = P_w[i]
                x = T[0, 0] * P[0] + T[0, 1] * P[1] + T[0, 2] * P[2] + T[0, 3]
                y = T[1, 0] * P[0] + T[1, 1] * P[1] + T[1, 2] * P[2] + T[1, 3]
                z = T[2, 0] * P[0] + T[2, 1] * P[1] + T[2, 2] * P[2] + T[2, 3]
                z = max(z, 1e-6)
                iz = 1.0 / z
                fx_z, fy_z = fx * iz, fy * iz
                a = -fx * x * iz * iz
                b = -fy * y * iz * iz
                c = -(fx * x - bf) * iz * iz
                J[0, 0], J[0, 1], J[0, 2] = fx_z, 0.0, a
                J[0, 3], J[0, 4], J[0, 5] = a * y, fx_z * z - a * x, -fx_z * y
                J[1, 0], J[1, 1], J[1, 2] = 0.0, fy_z, b
                J[1, 3], J[1, 4], J[1, 5] = -fy_z * z + b * y, -b * x, fy_z * x
                nr = 3 if stereo[i] else 2
                J[2, 0], J[2, 1], J[2, 2] = fx_z, 0.0, c
                J[2, 3], J[2, 4], J[2, 5] = c * y, fx_z * z - c * x, -fx_z * y
                for k in range(nr):
                    for p in range(6):
                        wj = w * J[k, p]
                        g[p] += wj * r[k]
                        for q in range(p, 6):
                            H[p, q] += wj * J[k, q]
            for p in range(6):
                H[p, p] += 1e-9
                for q in range(p):
                    H[p, q] = H[q, p]
            try:
                dx = np.linalg.solve(H, g)
            except Exception:                    # singular system: stop (as LinAlgError)
                break
            T = _exp_left(dx, T)
            if math.sqrt((dx**2).sum()) < 1e-6:
                break
        n_in = 0
        for i in range(m):
            Z = _residual(T, P_w[i], meas[i], stereo[i], fx, fy, cx, cy, bf, r)
            chi2[i] = (r[0] ** 2 + r[1] ** 2 + r[2] ** 2) * info[i]
            inl[i] = chi2[i] <= th[i] and Z > 0.05
            n_in += inl[i]
        if n_in < 6:
            break
    return T, inl, chi2


def pose_gn(T: np.ndarray, P_w: np.ndarray, meas: np.ndarray, stereo: np.ndarray,
            info: np.ndarray, th: np.ndarray, cam: tuple[float, float, float, float, float],
            rounds: int, iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T_c_w, inliers, χ²) — see module doc; cam = (fx, fy, cx, cy, bf)."""
    fx, fy, cx, cy, bf = (float(v) for v in cam)
    return _pose_gn(np.ascontiguousarray(T, np.float64), np.ascontiguousarray(P_w, np.float64),
                    np.ascontiguousarray(meas, np.float64), np.ascontiguousarray(stereo, np.bool_),
                    np.ascontiguousarray(info, np.float64), np.ascontiguousarray(th, np.float64),
                    fx, fy, cx, cy, bf, int(rounds), int(iterations))


def warm_up() -> float:
    """Compile (or load from the on-disk cache) the kernels; returns seconds taken."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (20, 2))
    d = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    lv = np.zeros(20, np.int64)
    project_search(xy, lv, d, np.full(20, np.nan), xy, xy[:, 0], lv, np.full(20, 5.0), d,
                   100, 0.9)
    P = np.c_[xy, np.full(20, 5.0)]
    pose_gn(np.eye(4), P, np.c_[xy, xy[:, 0]], np.ones(20, bool), np.ones(20), np.ones(20),
            (400.0, 400.0, 50.0, 50.0, 40.0), 2, 2)
    return time.perf_counter() - t0
