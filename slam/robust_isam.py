"""iSAM2 that survives a failed update (used by the edge's global pose graphs).

A GTSAM exception inside `ISAM2.update` (an indeterminate linear system, a key without a
value, …) leaves the solver half-updated: the new factors and values are already in it, so the
same values cannot be inserted again ("key already exists") and the bad factors make every later
update that touches their clique fail too. Before this wrapper one such batch killed a device's
edge map for good.

`RecoveringISAM2` keeps its own record of the live factors (by a stable handle; iSAM2 factor
indices change on a rebuild) and the last good estimate. When an update fails it

1. rebuilds a fresh iSAM2 from the live factors at the last good estimate (the state that was
   solvable before the batch), and retries the batch once on it (a failure can come from the
   old solver's numerical state alone);
2. if the retry fails too, rebuilds again and returns None: the batch was not applied, the
   solver holds exactly the last good state, and the caller decides what to add instead
   (`pose_fallbacks` builds the usual safer batches).

Counters: `n_failures` (failed update calls), `n_rebuilds`, `n_refused` (batches refused after
the retry), `last_error` (first line of the last GTSAM message).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence

import gtsam
import numpy as np

log = logging.getLogger(__name__)

# σ of the prior that holds a pose whose own factors were refused (rad, m): the weak prior the
# pose graphs already use for a keyframe without any link
WEAK_PRIOR_SIGMAS = (1.0, 10.0)


def weak_pose_prior(key: int, T: gtsam.Pose3) -> gtsam.PriorFactorPose3:
    """A prior that fixes a pose's gauge without pulling it (σ WEAK_PRIOR_SIGMAS)."""
    r, t = WEAK_PRIOR_SIGMAS
    return gtsam.PriorFactorPose3(key, T, gtsam.noiseModel.Diagonal.Sigmas(
        np.array([r] * 3 + [t] * 3)))


class RecoveringISAM2:
    """iSAM2 with rebuild-on-failure (module doc). Not thread-safe."""

    def __init__(self, params_factory: Callable[[], gtsam.ISAM2Params]):
        self._params_factory = params_factory
        self._isam = gtsam.ISAM2(params_factory())
        self._factors: dict[int, gtsam.NonlinearFactor] = {}   # live factors by handle
        self._index: dict[int, int] = {}                       # handle → iSAM2 index
        self._next = 0
        self.estimate = gtsam.Values()                         # last good estimate
        self.n_failures = 0
        self.n_rebuilds = 0
        self.n_refused = 0
        self.last_error = ""

    @property
    def isam(self) -> gtsam.ISAM2:
        """The current iSAM2 (introspection; replaced by a rebuild)."""
        return self._isam

    def update(self, factors: Sequence[gtsam.NonlinearFactor], values: gtsam.Values,
               remove: Iterable[int] = ()) -> list[int] | None:
        """Add `factors` and `values`, remove the factors with handles `remove`, one iSAM2
        step. Returns the new factors' handles, or None when the batch was refused (nothing
        of it applied; the solver is at the last good state)."""
        remove = list(remove)
        handles = list(range(self._next, self._next + len(factors)))
        for attempt in (0, 1):
            try:
                self._apply(factors, values, remove, handles)
                return handles
            except RuntimeError as e:
                self._failed(e, "update" if attempt == 0 else "retry on a rebuilt solver")
                self._rebuild()
        self.n_refused += 1
        return None

    def iterate(self, n: int) -> None:
        """`n` extra iSAM2 iterations; a failure rebuilds the last good state."""
        try:
            for _ in range(max(0, n)):
                self._isam.update()
            self.estimate = self._isam.calculateEstimate()
        except RuntimeError as e:
            self._failed(e, "iteration")
            self._rebuild()

    def _apply(self, factors: Sequence[gtsam.NonlinearFactor], values: gtsam.Values,
               remove: list[int], handles: list[int]) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        res = self._isam.update(graph, values, [self._index[h] for h in remove])
        estimate = self._isam.calculateEstimate()
        # bookkeeping only once the step went through
        for h in remove:
            del self._factors[h], self._index[h]
        for h, f, i in zip(handles, factors, res.getNewFactorsIndices(), strict=True):
            self._factors[h], self._index[h] = f, int(i)
        self._next = handles[-1] + 1 if handles else self._next
        self.estimate = estimate

    def _failed(self, e: RuntimeError, what: str) -> None:
        self.n_failures += 1
        msg = " ".join(str(e).split())
        self.last_error = msg[:200]
        log.warning("iSAM2 %s failed (%d so far): %s", what, self.n_failures, self.last_error)

    def _rebuild(self) -> None:
        """A fresh iSAM2 holding the live factors at the last good estimate."""
        self.n_rebuilds += 1
        self._isam = gtsam.ISAM2(self._params_factory())
        handles = sorted(self._factors)
        graph = gtsam.NonlinearFactorGraph()
        for h in handles:
            graph.add(self._factors[h])
        res = self._isam.update(graph, self.estimate)
        self._index = {h: int(i) for h, i in zip(handles, res.getNewFactorsIndices(),
                                                  strict=True)}
        self.estimate = self._isam.calculateEstimate()


def pose_fallbacks(factors: Sequence[gtsam.NonlinearFactor], values: gtsam.Values,
                   pose_keys: Sequence[int], keep: Callable[[gtsam.NonlinearFactor], bool],
                   link: Callable[[int], gtsam.NonlinearFactor | None]
                   ) -> Iterator[tuple[list[gtsam.NonlinearFactor], gtsam.Values]]:
    """Safer replacements for a refused batch, safest last. Only the new poses' values
    (`pose_keys`, Pose3, in insertion order) are carried over.

    1. the factors `keep` accepts, plus, for each group of new poses those factors do not tie
       to a pose already in the graph, `link(first pose of the group)` — a factor to an
       earlier pose (the device's relative pose), or a weak prior when it gives None;
    2. `link(k)` (else a weak prior) for every new pose alone.
    A group held only by a weak prior would be ill-conditioned next to strong factors."""
    keys = [k for k in pose_keys if values.exists(k)]
    new = set(keys)
    poses = gtsam.Values()
    for k in keys:
        poses.insert(k, values.atPose3(k))

    def tie(k: int) -> gtsam.NonlinearFactor:
        f = link(k)
        return f if f is not None else weak_pose_prior(k, values.atPose3(k))

    kept = [f for f in factors if keep(f)]
    parent = {k: k for k in keys}

    def find(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    anchored: set[int] = set()
    for f in kept:
        ks = [int(k) for k in f.keys()]   # noqa: SIM118 (a GTSAM factor, not a dict)
        inside = [k for k in ks if k in new]
        for k in inside[1:]:
            parent[find(k)] = find(inside[0])
        if inside and len(inside) < len(ks):
            anchored.add(inside[0])
    anchored = {find(k) for k in anchored}
    roots: dict[int, int] = {}
    for k in keys:                     # first (earliest) pose of each group
        roots.setdefault(find(k), k)
    yield kept + [tie(k) for r, k in roots.items() if r not in anchored], poses
    yield [tie(k) for k in keys], poses
