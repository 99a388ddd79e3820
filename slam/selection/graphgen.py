"""Pose graphs grown like a real run, for the selection benchmark (no I/O).

Generator model (`RunModel`): a camera flies `laps` times around a room on a wobbly ellipse
(semi-axes `radius_m` and 0.8·`radius_m`, height 1 m ± 0.3 m), one keyframe every
`n_keyframes / laps`-th of a lap, each lap with its own radial offset (± `lap_jitter_m`) so
revisits are near but not identical. The camera looks along the direction of travel with
heading jitter. Keyframe i sees `points_per_kf` map points; the expected number of points
shared by keyframes i and j is

    points_per_kf · exp(−‖p_i − p_j‖ / decay_m) · max(0, cos(ψ_i − ψ_j))²

(decays with distance and with viewing-direction difference; consecutive keyframes share
most, and keyframes of earlier laps that pass the same place share many → loops/revisits),
drawn from a Poisson law. Pairs under `min_covis_weight` shared points give no edge (as
ORB-SLAM3's covisibility threshold). With `inertial`, consecutive keyframes get an IMU edge.
Keyframes are inserted one at a time with their covisibility to all earlier keyframes, the way
a running system grows its graph.

`graph_from_json_obj` loads a recorded graph: {"keyframes": [ids in temporal order],
"covisibility": [[a, b, shared_points], ...], "imu": [[a, b], ...], optional "imu_weight",
"min_covis_weight"}; or the plain edge list [[a, b, weight], ...] (weights as covisibility);
or the file written by `adaptslam run --record-graph` (version 1: "keyframes" is the
insertion stream [{"id", "t_s", "event", "imu_to_previous", "covis"}, ...], "nodes" the ids
of the final graph, "edges" [[a, b, total weight], ...] of the final graph): the final graph
is loaded, keyframes in stream order, each total weight (IMU + covisibility) as one edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from slam.uncertainty import PoseGraph


@dataclass
class RunModel:
    """Parameters of the synthetic run (metres, degrees)."""

    n_keyframes: int = 300
    laps: float = 3.0
    radius_m: float = 2.5
    lap_jitter_m: float = 0.3
    heading_jitter_deg: float = 15.0
    points_per_kf: int = 300
    decay_m: float = 0.4
    min_covis_weight: int = 15
    inertial: bool = True
    imu_weight: float = 500.0
    seed: int = 0


def trajectory(m: RunModel) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe positions (N, 3) metres and headings (N,) radians."""
    rng = np.random.default_rng(m.seed)
    n = m.n_keyframes
    theta = 2.0 * np.pi * m.laps * np.arange(n) / n
    lap = np.floor(theta / (2.0 * np.pi)).astype(int)
    offs = rng.uniform(-m.lap_jitter_m, m.lap_jitter_m, size=lap.max() + 1)[lap]
    r = m.radius_m + offs + 0.2 * np.sin(3.0 * theta)
    p = np.column_stack([r * np.cos(theta), 0.8 * r * np.sin(theta),
                         1.0 + 0.3 * np.sin(2.0 * theta)])
    p += rng.normal(scale=0.03, size=p.shape)
    heading = theta + np.pi / 2 + np.deg2rad(m.heading_jitter_deg) * rng.standard_normal(n)
    return p, heading


def grow_graph(m: RunModel, upto: int | None = None) -> PoseGraph:
    """The pose graph after inserting keyframes 0..upto-1 (all when None)."""
    rng = np.random.default_rng(m.seed + 1)
    p, psi = trajectory(m)
    n = m.n_keyframes if upto is None else min(upto, m.n_keyframes)
    g = PoseGraph(imu_weight=m.imu_weight, min_covis_weight=m.min_covis_weight)
    for i in range(n):
        g.add_keyframe(i, imu_to_previous=m.inertial and i > 0)
        if i == 0:
            continue
        dist = np.linalg.norm(p[:i] - p[i], axis=1)
        view = np.maximum(0.0, np.cos(psi[:i] - psi[i])) ** 2
        shared = rng.poisson(m.points_per_kf * np.exp(-dist / m.decay_m) * view)
        for j in np.flatnonzero(shared >= 1).tolist():
            g.set_covisibility(i, j, int(shared[j]))
    return g


def graph_from_json_obj(obj: Any, source: str = "graph") -> PoseGraph:
    """PoseGraph from a recorded-graph JSON object (module docstring); ValueError names
    `source` and the offending entry."""
    if isinstance(obj, list):
        obj = {"covisibility": obj}
    if not isinstance(obj, dict):
        raise ValueError(f"{source}: expected an object or an edge list")
    kfs = obj.get("keyframes")
    if isinstance(kfs, list) and kfs and isinstance(kfs[0], dict):
        obj = _recorded_v1(obj, source)
    covis = obj.get("covisibility", obj.get("edges", []))
    imu = obj.get("imu", [])
    try:
        g = PoseGraph(imu_weight=float(obj.get("imu_weight", 500.0)),
                      min_covis_weight=int(obj.get("min_covis_weight", 1)))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: {e}") from None
    ids = obj.get("keyframes")
    if ids is None:
        ids = sorted({int(e[0]) for e in covis} | {int(e[1]) for e in covis}
                     | {int(e[0]) for e in imu} | {int(e[1]) for e in imu})
    for i, kf in enumerate(ids):
        if isinstance(kf, bool) or not isinstance(kf, int):
            raise ValueError(f"{source}: keyframes[{i}] must be an int, got {kf!r}")
        g.add_keyframe(kf)
    for name, rows, width in (("covisibility", covis, 3), ("imu", imu, 2)):
        for i, e in enumerate(rows):
            if not isinstance(e, list | tuple) or len(e) < width:
                raise ValueError(f"{source}: {name}[{i}] must be a list of {width} numbers")
            try:
                if name == "imu":
                    g.add_imu_edge(int(e[0]), int(e[1]))
                else:
                    g.set_covisibility(int(e[0]), int(e[1]), round(float(e[2])))
            except ValueError as err:
                raise ValueError(f"{source}: {name}[{i}]: {err}") from None
    return g


def _recorded_v1(obj: dict[str, Any], source: str) -> dict[str, Any]:
    """`adaptslam run --record-graph` (version 1) → the plain form above (final graph)."""
    nodes = obj.get("nodes")
    if not isinstance(nodes, list):
        raise ValueError(f"{source}: recorded graph without a 'nodes' list")
    keep = set(nodes)
    order = [int(k["id"]) for k in obj["keyframes"] if isinstance(k, dict) and "id" in k]
    ids = [i for i in dict.fromkeys(order) if i in keep]
    ids += sorted(keep - set(ids))
    return {"keyframes": ids, "covisibility": obj.get("edges", []), "imu": [],
            "imu_weight": obj.get("imu_weight", 500.0), "min_covis_weight": 1}
