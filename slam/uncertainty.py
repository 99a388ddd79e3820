"""Weighted keyframe pose graph and the pose uncertainty of a sub-map (paper §V–§VI).

Nodes are keyframe ids (ints); insertion order is temporal order. Two edge categories:
covisibility (weight = number of shared map points, kept only when ≥ `min_covis_weight`, as in
ORB-SLAM3's covisibility graph) and IMU (weight `imu_weight`, default 500, between consecutive
keyframes). The weight between two keyframes is the sum over categories (multigraph, §III-A).
All updates are incremental: the graph is a dict-of-dicts adjacency, never rebuilt.

Uncertainty (Lemmas 1–2, Definition 3). With information matrices I_e = w_e·I (I a constant
6×6), the information matrix of a sub-map is L̃ ⊗ I, where L̃ is the *reduced weighted
Laplacian*: rows/columns of the free keyframes S, built from the graph induced on S ∪ F (F the
anchored keyframes, whose rows are removed; edges from S to F still add to the diagonal).
Hence −log det(L̃ ⊗ I) = −6·log det(L̃) − |S|·log det(I). The second term does not depend on
which keyframes are chosen for a fixed |S| and I = identity in the paper's setting, so
`uncertainty()` returns the *scalar* form −log det(L̃) and `pose_uncertainty()` the 6× form
−6·log det(L̃) (= −log det(L̃ ⊗ I₆)). Both rank selections identically.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

KRONECKER_DIM = 6  # pose dimension: L̃ ⊗ I₆


class DisconnectedError(ValueError):
    """A free keyframe has no path to any anchor: the reduced Laplacian is singular."""

    def __init__(self, node: int, message: str | None = None) -> None:
        self.node = node
        super().__init__(message or f"keyframe {node} is not connected to any anchor "
                                    "(reduced Laplacian singular; Unc = +inf)")


class PoseGraph:
    """Incremental weighted pose graph of keyframes (undirected, weights summed per pair).

    `imu_weight`: weight of one IMU edge; `min_covis_weight`: covisibility pairs with fewer
    shared map points than this contribute no edge.
    """

    def __init__(self, imu_weight: float = 500.0, min_covis_weight: int = 1) -> None:
        if not imu_weight > 0 or not math.isfinite(imu_weight):
            raise ValueError(f"imu_weight must be a finite number > 0, got {imu_weight!r}")
        if min_covis_weight < 1:
            raise ValueError(f"min_covis_weight must be ≥ 1, got {min_covis_weight!r}")
        self.imu_weight = float(imu_weight)
        self.min_covis_weight = int(min_covis_weight)
        self._order: dict[int, int] = {}            # id -> insertion counter (temporal order)
        self._next_order = 0
        self._last: int | None = None               # most recently added keyframe still present
        self._adj: dict[int, dict[int, float]] = {}  # total edge weight, symmetric
        self._covis: dict[int, dict[int, int]] = {}  # raw shared-point counts, symmetric
        self._imu: dict[int, set[int]] = {}          # IMU neighbours, symmetric

    # ---- construction -------------------------------------------------------------------
    def add_keyframe(self, kf_id: int, imu_to_previous: bool = False) -> None:
        """Add keyframe `kf_id` (newest). With `imu_to_previous`, add an IMU edge to the
        previously added keyframe that is still in the graph."""
        kf_id = self._as_id(kf_id)
        if kf_id in self._adj:
            raise ValueError(f"keyframe {kf_id} already in the pose graph")
        prev = self._last
        self._order[kf_id] = self._next_order
        self._next_order += 1
        self._adj[kf_id] = {}
        self._covis[kf_id] = {}
        self._imu[kf_id] = set()
        self._last = kf_id
        if imu_to_previous and prev is not None:
            self.add_imu_edge(prev, kf_id)

    def add_imu_edge(self, a: int, b: int) -> None:
        """IMU edge between `a` and `b` (idempotent: at most one IMU edge per pair)."""
        self._check_pair(a, b)
        if b in self._imu[a]:
            return
        self._imu[a].add(b)
        self._imu[b].add(a)
        self._refresh(a, b)

    def set_covisibility(self, a: int, b: int, shared_points: int) -> None:
        """Set the covisibility of pair (a, b) to `shared_points` shared map points."""
        self._check_pair(a, b)
        if isinstance(shared_points, bool) or not isinstance(shared_points, int | np.integer):
            raise ValueError(f"shared_points for ({a}, {b}) must be an int, got {shared_points!r}")
        if shared_points < 0:
            raise ValueError(f"shared_points for ({a}, {b}) must be ≥ 0, got {shared_points}")
        if shared_points == 0:
            self._covis[a].pop(b, None)
            self._covis[b].pop(a, None)
        else:
            self._covis[a][b] = int(shared_points)
            self._covis[b][a] = int(shared_points)
        self._refresh(a, b)

    def add_covisibility(self, a: int, b: int, delta: int = 1) -> None:
        """Add `delta` shared map points to pair (a, b) (e.g. one new map point seen by both)."""
        self._check_pair(a, b)
        self.set_covisibility(a, b, self._covis[a].get(b, 0) + int(delta))

    def remove_keyframe(self, kf_id: int, reconnect_imu: bool = True) -> None:
        """Remove `kf_id` and its edges. With `reconnect_imu`, if it had IMU edges to an older
        and a newer keyframe, those two get an IMU edge (preintegration is merged, as ORB-SLAM3
        does when culling a keyframe in inertial mode)."""
        kf_id = self._require(kf_id)
        imu_nb = sorted(self._imu[kf_id], key=self._order.__getitem__)
        for nb in list(self._adj[kf_id]):
            self._adj[nb].pop(kf_id, None)
            self._covis[nb].pop(kf_id, None)
            self._imu[nb].discard(kf_id)
        del self._adj[kf_id], self._covis[kf_id], self._imu[kf_id], self._order[kf_id]
        if self._last == kf_id:
            self._last = max(self._order, key=self._order.__getitem__) if self._order else None
        if reconnect_imu and len(imu_nb) == 2:
            older, newer = imu_nb
            if self._order[older] < self._order[newer]:
                self.add_imu_edge(older, newer)

    # ---- queries --------------------------------------------------------------------------
    def weight(self, a: int, b: int) -> float:
        """Total edge weight between a and b (IMU + covisibility); 0.0 when no edge."""
        self._require(a)
        self._require(b)
        return self._adj[a].get(b, 0.0)

    def neighbors(self, kf_id: int) -> dict[int, float]:
        """{neighbour id: total weight} (a copy)."""
        return dict(self._adj[self._require(kf_id)])

    def covisibility(self, a: int, b: int) -> int:
        """Raw shared map points recorded for (a, b), even below min_covis_weight."""
        self._require(a)
        self._require(b)
        return self._covis[a].get(b, 0)

    def covisibility_row(self, a: int) -> dict[int, int]:
        """{b: raw shared map points} of every pair (a, b) recorded (a copy)."""
        return dict(self._covis[self._require(a)])

    def set_covisibility_row(self, a: int, counts: dict[int, int]) -> None:
        """Make a's covisibility pairs exactly `counts` (pairs to keyframes not in the graph
        are ignored; recorded pairs missing from counts are set to 0)."""
        a = self._require(a)
        for b in set(self._covis[a]) | set(counts):
            if b != a and b in self._order:
                w = int(counts.get(b, 0))
                if w != self._covis[a].get(b, 0):
                    self.set_covisibility(a, b, w)

    def has_imu_edge(self, a: int, b: int) -> bool:
        return b in self._imu[self._require(a)]

    def ids(self) -> list[int]:
        """Keyframe ids in temporal (insertion) order."""
        return sorted(self._order, key=self._order.__getitem__)

    def order(self, kf_id: int) -> int:
        """Insertion counter of `kf_id` (larger = newer)."""
        return self._order[self._require(kf_id)]

    def edges(self) -> list[tuple[int, int, float]]:
        """All edges (a, b, total weight) with order(a) < order(b)."""
        out = []
        for a, nbs in self._adj.items():
            for b, w in nbs.items():
                if self._order[a] < self._order[b]:
                    out.append((a, b, w))
        return out

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._adj

    def __len__(self) -> int:
        return len(self._adj)

    def check_ids(self, ids: Iterable[int], what: str = "keyframe ids") -> list[int]:
        """Return `ids` as a list; ValueError naming the first id not in the graph."""
        out = list(ids)
        for i in out:
            if i not in self._adj:
                raise ValueError(f"{what}: keyframe {i!r} is not in the pose graph")
        return out

    # ---- matrices -------------------------------------------------------------------------
    def weight_matrix(self, nodes: Sequence[int]) -> np.ndarray:
        """Dense symmetric (n, n) float64 matrix of total weights among `nodes` (0 diagonal)."""
        index = {kf: i for i, kf in enumerate(nodes)}
        W = np.zeros((len(index), len(index)))
        for kf, i in index.items():
            for nb, w in self._adj[kf].items():
                j = index.get(nb)
                if j is not None:
                    W[i, j] = w
        return W

    def weight_block(self, rows: Sequence[int], cols: Sequence[int]) -> np.ndarray:
        """Dense (len(rows), len(cols)) float64 matrix of total weights rows × cols."""
        col = {kf: j for j, kf in enumerate(cols)}
        out = np.zeros((len(rows), len(col)))
        for i, kf in enumerate(rows):
            for nb, w in self._adj[kf].items():
                j = col.get(nb)
                if j is not None:
                    out[i, j] = w
        return out

    def weight_to_set(self, nodes: Sequence[int], targets: Iterable[int]) -> np.ndarray:
        """(n,) total weight from each of `nodes` to the set `targets`."""
        tset = set(targets)
        return np.array([sum(w for nb, w in self._adj[kf].items() if nb in tset)
                         for kf in nodes], dtype=np.float64)

    def reduced_laplacian(self, free: Sequence[int], anchors: Iterable[int]) -> np.ndarray:
        """L̃ (n, n) float64 over `free` (in the given order) of the graph induced on
        free ∪ anchors, anchored rows removed (edges to anchors add to the diagonal)."""
        free = list(free)
        W = self.weight_matrix(free)
        L = -W
        diag = W.sum(axis=1) + self.weight_to_set(free, anchors)
        L[np.diag_indices_from(L)] = diag
        return L

    def component(self, seeds: Iterable[int], within: Iterable[int],
                  max_hops: int | None = None) -> set[int]:
        """Nodes of `within` ∪ seeds reachable from `seeds` using only nodes in that set
        (at most `max_hops` edges away when given)."""
        allowed = set(within) | set(seeds)
        seen = set(seeds)
        frontier = list(seen)
        hops = 0
        while frontier and (max_hops is None or hops < max_hops):
            nxt = []
            for x in frontier:
                for nb in self._adj[x]:
                    if nb in allowed and nb not in seen:
                        seen.add(nb)
                        nxt.append(nb)
            frontier = nxt
            hops += 1
        return seen

    # ---- internals ------------------------------------------------------------------------
    def _as_id(self, kf_id: object) -> int:
        if isinstance(kf_id, bool) or not isinstance(kf_id, int | np.integer):
            raise ValueError(f"keyframe id must be an int, got {kf_id!r}")
        return int(kf_id)

    def _require(self, kf_id: object) -> int:
        k = self._as_id(kf_id)
        if k not in self._adj:
            raise ValueError(f"keyframe {k} is not in the pose graph")
        return k

    def _check_pair(self, a: int, b: int) -> None:
        self._require(a)
        self._require(b)
        if a == b:
            raise ValueError(f"edge ({a}, {b}): a keyframe cannot share an edge with itself")

    def _refresh(self, a: int, b: int) -> None:
        c = self._covis[a].get(b, 0)
        w = (float(c) if c >= self.min_covis_weight else 0.0)
        if b in self._imu[a]:
            w += self.imu_weight
        if w > 0:
            self._adj[a][b] = w
            self._adj[b][a] = w
        else:
            self._adj[a].pop(b, None)
            self._adj[b].pop(a, None)


def graph_from_edges(edges: Iterable[tuple[int, int, float]], nodes: Iterable[int] = ()
                     ) -> PoseGraph:
    """A PoseGraph with arbitrary positive edge weights (tests, recorded graphs): each edge is
    stored as covisibility with its weight rounded to int ≥ 1; nodes added in id order."""
    edges = list(edges)
    ids = sorted(set(nodes) | {int(a) for a, _, _ in edges} | {int(b) for _, b, _ in edges})
    g = PoseGraph(min_covis_weight=1)
    for i in ids:
        g.add_keyframe(i)
    for a, b, w in edges:
        if not w >= 0:
            raise ValueError(f"edge ({a}, {b}): weight must be ≥ 0, got {w!r}")
        g.set_covisibility(int(a), int(b), round(w))
    return g


def logdet_spd(M: np.ndarray) -> float:
    """log det of a symmetric positive definite matrix via Cholesky (LinAlgError if not)."""
    if M.shape[0] == 0:
        return 0.0
    L = np.linalg.cholesky(M)
    return 2.0 * float(np.log(np.diagonal(L)).sum())


def log_det_reduced(graph: PoseGraph, free: Iterable[int], anchors: Iterable[int]) -> float:
    """log det L̃(free; anchors) (scalar form). Raises DisconnectedError / ValueError."""
    free_l = graph.check_ids(free, "free keyframes")
    anchor_l = graph.check_ids(anchors, "anchor keyframes")
    if len(set(free_l)) != len(free_l):
        raise ValueError("free keyframes contain duplicates")
    both = set(free_l) & set(anchor_l)
    if both:
        raise ValueError(f"keyframe {min(both)} is both free and anchored")
    if not free_l:
        return 0.0
    L = graph.reduced_laplacian(free_l, anchor_l)
    try:
        return logdet_spd(L)
    except np.linalg.LinAlgError:
        pass
    reached = graph.component(anchor_l, free_l) if anchor_l else set()
    for kf in free_l:
        if kf not in reached:
            raise DisconnectedError(kf)
    sign, ld = np.linalg.slogdet(L)   # connected yet Cholesky failed: extreme weights
    if sign <= 0:
        raise ValueError("reduced Laplacian is numerically singular (extreme weight ratios)")
    return float(ld)


def uncertainty(graph: PoseGraph, free: Iterable[int], anchors: Iterable[int]) -> float:
    """Unc = −log det L̃(free; anchors), scalar n×n form (the pose form is 6× this, see
    module doc). Raises DisconnectedError naming a free keyframe with no path to an anchor."""
    return -log_det_reduced(graph, free, anchors)


def pose_uncertainty(graph: PoseGraph, free: Iterable[int], anchors: Iterable[int]) -> float:
    """−log det(L̃ ⊗ I₆) = 6 · uncertainty() (with I = identity)."""
    return KRONECKER_DIM * uncertainty(graph, free, anchors)
