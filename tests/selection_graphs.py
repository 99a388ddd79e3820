"""Random connected pose graphs for the selection/uncertainty tests (SEL helper)."""

from __future__ import annotations

import numpy as np

from slam.uncertainty import PoseGraph


def random_graph(n: int, seed: int, extra: float = 0.35, imu: bool = True,
                 min_covis_weight: int = 1) -> PoseGraph:
    """A connected graph on ids 0..n-1: a random spanning tree (covisibility 1..200), extra
    random covisibility edges with probability `extra`, IMU chain 0-1-...-(n-1) if `imu`."""
    rng = np.random.default_rng(seed)
    g = PoseGraph(imu_weight=500.0, min_covis_weight=min_covis_weight)
    for i in range(n):
        g.add_keyframe(i, imu_to_previous=imu and i > 0)
    for i in range(1, n):
        g.set_covisibility(i, int(rng.integers(0, i)), int(rng.integers(1, 201)))
    for i in range(n):
        for j in range(i + 1, n):
            if rng.random() < extra:
                g.set_covisibility(i, j, int(rng.integers(1, 201)))
    return g


def dense_reduced(g: PoseGraph, free: list[int], anchors: list[int]) -> np.ndarray:
    """Reference L̃ built from the full Laplacian of the induced subgraph (independent code)."""
    nodes = free + anchors
    n = len(nodes)
    L = np.zeros((n, n))
    for i, a in enumerate(nodes):
        for j, b in enumerate(nodes):
            if i != j:
                w = g.weight(a, b)
                L[i, j] -= w
                L[i, i] += w
    return L[: len(free), : len(free)]
