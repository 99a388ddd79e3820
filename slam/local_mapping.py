"""Local mapping: per new keyframe, covisibility → pose graph, point culling, local-map
selection by the configured policy (K_loc, K_fixed) and local BA — in its own thread, the
GTSAM solve optionally in a worker process (`ba_process`: slam.ba_worker; GTSAM holds the GIL
for a whole call, a thread would stall tracking). Inline (no thread, in-process BA) is the
deterministic mode for tests. Threaded, as ORB-SLAM3's LocalMapping: a keyframe submitted
while a BA runs interrupts it after the current LM iteration (`n_aborted`), and a keyframe
whose successors already wait gets covisibility + culling only, no selection/BA
(`n_skipped`, `LocalMapStats.skipped == "queued"`).

Latencies are measured separately: `selection_ms` (policy.select_local) and `ba_ms` (problem
extraction + GTSAM graph + LM + write-back, including the transfer to/from the worker, which
is also reported on its own in `ba.extra`: extract_ms, send_ms, solve_ms, transfer_ms,
apply_ms). K_g,user (anchor pool) comes from `anchor_pool()` (keyframes whose
optimised pose came back from the edge); while it is empty the policy applies ORB-SLAM3's
fixed rule (it reports `fixed_rule`). Errors inside the thread are logged and counted, never
raised into tracking.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slam.ba_worker import BAWorker
from slam.camera import StereoCamera
from slam.local_ba import (
    BAResult,
    apply_solution,
    build_problem,
    local_bundle_adjustment,
    result_of,
)
from slam.map import Map
from slam.point_fusion import FusionStats, fuse_keyframe
from slam.selection.base import with_fixed_fallback, with_pool_minus_local

log = logging.getLogger(__name__)


@dataclass
class LocalMapStats:
    """What local mapping did for one keyframe (times in ms)."""

    kf_id: int
    selection_ms: float = 0.0
    ba_ms: float = 0.0
    covis_ms: float = 0.0
    culled_points: int = 0
    local: list[int] = field(default_factory=list)
    fixed: list[int] = field(default_factory=list)
    fixed_rule: str = ""
    unc: float | None = None
    ba: BAResult | None = None
    error: str = ""
    skipped: str = ""          # selection + BA not run (e.g. "queued": newer keyframes wait)
    fusion: FusionStats | None = None
    covis_rows: dict[int, dict[int, int]] = field(default_factory=dict)  # rows updated


class LocalMapper:
    """Runs `process(kf_id)` for each submitted keyframe (inline or in a worker thread)."""

    def __init__(self, map_: Map, cam: StereoCamera, T_B_C: np.ndarray, policy: Any,
                 graph: Any, l_loc: int, l_f: int, inertial: bool = False,
                 scale_factor: float = 1.2, ba_iterations: int = 10,
                 anchor_pool: Callable[[], Sequence[int]] | None = None,
                 on_done: Callable[[LocalMapStats], None] | None = None,
                 imu_edges: bool | None = None, ba_process: bool = False,
                 interrupt: bool = True, fusion: bool = True,
                 candidate_rule: str = "covisible", fixed_fallback: bool = False,
                 anchor_pool_rule: str = "minus-neighbours") -> None:
        self.map, self.cam, self.T_B_C = map_, cam, T_B_C
        self.policy, self.graph = policy, graph
        self.l_loc, self.l_f = l_loc, l_f
        self.inertial = inertial          # IMU factors in the local BA (switchable)
        self.imu_edges = inertial if imu_edges is None else imu_edges   # IMU pose-graph edges
        self.scale_factor = scale_factor
        self.ba_iterations = ba_iterations
        self.anchor_pool = anchor_pool or (lambda: [])
        self.fixed_fallback = fixed_fallback    # ablation: slam.selection.base.with_fixed_fallback
        if anchor_pool_rule not in ("minus-neighbours", "minus-local"):
            raise ValueError("anchor_pool_rule must be 'minus-neighbours' or 'minus-local', "
                             f"got {anchor_pool_rule!r}")
        self.anchor_pool_rule = anchor_pool_rule   # ablation: with_pool_minus_local
        self.on_done = on_done
        self.stats: list[LocalMapStats] = []
        self.errors = 0
        self._q: queue.Queue[int | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._busy = threading.Event()
        # > 1: after each keyframe the mapper still counts as busy for (stretch − 1) × its
        # wall time (a device this much slower; device.run sets 1 / link.time_scale)
        self.busy_stretch = 1.0
        self._busy_until = 0.0            # time.monotonic() until which it counts as busy
        self.graph_lock = threading.RLock()
        self.ba_process = ba_process      # solve local BA in a worker process
        self._worker: BAWorker | None = None
        # threaded mode, as ORB-SLAM3's LocalMapping: a new keyframe interrupts the running
        # BA (after its current LM iteration), and selection + BA are skipped for a keyframe
        # when newer ones already wait (their BA covers it)
        self.interrupt = interrupt
        self._abort = threading.Event()
        self.n_aborted = 0
        self.n_skipped = 0
        self.n_rejected = 0               # solved BAs not applied (stale / diverged)
        self.fusion = fusion              # map-point fusion with the neighbours (point_fusion)
        if candidate_rule not in ("covisible", "all"):
            raise ValueError(f"candidate_rule must be 'covisible' or 'all', got {candidate_rule!r}")
        self.candidate_rule = candidate_rule   # K_loc candidates (see _candidates)

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        """Start the worker thread (submit() then queues instead of running inline) and, with
        ba_process, the BA worker process."""
        if self.ba_process and self._worker is None:
            self._worker = BAWorker()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="local-mapping", daemon=True)
            self._thread.start()

    def submit(self, kf_id: int) -> None:
        """Process kf_id: queued for the worker if started, else right now."""
        if self._thread is None:
            self._safe_process(kf_id)
        else:
            self._q.put(kf_id)
            if self.interrupt and self._busy.is_set():
                self._abort.set()
                if self._worker is not None:
                    self._worker.abort()

    @property
    def queue_size(self) -> int:
        return self._q.qsize()

    @property
    def idle(self) -> bool:
        return (self._q.empty() and not self._busy.is_set()
                and time.monotonic() >= self._busy_until)

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Block until the queue is drained (True) or timeout."""
        t_end = time.monotonic() + timeout_s
        while not self.idle:
            if time.monotonic() > t_end:
                return False
            time.sleep(0.002)
        return True

    def stop(self) -> None:
        """Finish queued work and stop the worker thread and process."""
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
            self._thread = None
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    def _run(self) -> None:
        while True:
            kf_id = self._q.get()
            if kf_id is None:
                return
            self._busy.set()
            t0 = time.monotonic()
            try:
                self._safe_process(kf_id)
            finally:
                if self.busy_stretch > 1.0:
                    now = time.monotonic()
                    self._busy_until = now + (now - t0) * (self.busy_stretch - 1.0)
                self._busy.clear()

    def _safe_process(self, kf_id: int) -> LocalMapStats:
        try:
            st = self.process(kf_id)
        except Exception as e:  # never take tracking down
            self.errors += 1
            log.exception("local mapping failed on keyframe %s", kf_id)
            st = LocalMapStats(kf_id, error=f"{type(e).__name__}: {e}")
        self.stats.append(st)
        if self.on_done is not None:
            self.on_done(st)
        return st

    # ------------------------------------------------------------------ work
    def process(self, kf_id: int) -> LocalMapStats:
        """Covisibility → graph, culling, selection, local BA for keyframe kf_id."""
        st = LocalMapStats(kf_id)
        t0 = time.perf_counter()
        kf = self.map.keyframes[kf_id]
        if self.fusion:
            st.fusion = fuse_keyframe(self.map, kf_id, self.cam)
        covis = self.map.covisibility(kf_id)
        kf.extra["covis"] = covis
        st.covis_rows[kf_id] = covis
        changed = st.fusion.changed if st.fusion is not None else ()
        for a in changed:
            if a != kf_id and a in self.map.keyframes:
                row = self.map.covisibility(a)
                self.map.keyframes[a].extra["covis"] = row
                st.covis_rows[a] = row
        with self.graph_lock:
            ids = self.graph.ids()
            imu_prev = (self.imu_edges and kf.preint is not None and len(ids) > 0
                        and kf.prev_kf_id == ids[-1])
            self.graph.add_keyframe(kf_id, imu_to_previous=imu_prev)
            for a, row in st.covis_rows.items():
                if a in self.graph:
                    self.graph.set_covisibility_row(a, row)
        st.culled_points = self._cull_points(kf_id)
        t1 = time.perf_counter()
        st.covis_ms = (t1 - t0) * 1e3
        self._abort.clear()
        if self.interrupt and self._thread is not None and not self._q.empty():
            st.skipped = "queued"
            self.n_skipped += 1
            return st
        with self.graph_lock:
            candidates, anchors, pool = self._candidates(kf_id)
            sel = self.policy.select_local(self.graph, kf_id, candidates, anchors,
                                           self.l_loc, self.l_f)
            if self.anchor_pool_rule == "minus-local" and self.candidate_rule == "covisible" \
                    and pool:
                sel = with_pool_minus_local(self.policy, self.graph, sel, pool, self.l_f)
            if self.fixed_fallback and anchors:
                sel = with_fixed_fallback(self.graph, sel, self.l_f)
        t2 = time.perf_counter()
        st.selection_ms = (t2 - t1) * 1e3
        st.local, st.fixed = list(sel.local), list(sel.fixed)
        st.fixed_rule, st.unc = sel.fixed_rule, sel.unc
        if self.ba_process:
            st.ba = self._ba_in_worker(st.local, st.fixed)
        else:
            stop = self._abort.is_set if self.interrupt and self._thread is not None else None
            st.ba = local_bundle_adjustment(self.map, st.local, st.fixed, self.cam, self.T_B_C,
                                            self.scale_factor, self.inertial, self.ba_iterations,
                                            stop)
        st.ba_ms = (time.perf_counter() - t2) * 1e3
        if st.ba.extra.get("aborted"):
            self.n_aborted += 1
        if st.ba.extra.get("rejected"):
            self.n_rejected += 1
            log.warning("local BA on keyframe %s not applied: %s", kf_id, st.ba.extra["rejected"])
        return st

    def _candidates(self, kf_id: int) -> tuple[list[int], list[int], list[int]]:
        """(K_loc candidates, anchor pool, K_g,user in the graph) for keyframe kf_id (under
        graph_lock).

        "covisible" (default): the candidates are k's neighbours in the pose graph
        (covisibility ≥ min_covis_weight, IMU edge) — ORB-SLAM3's local window, which is also
        the candidate set of the authors' implementation (Optimizer.cc, LocalMapSize=10) —
        and the anchor pool is K_g,user minus those. "all": every keyframe of k's component
        not in K_g,user (the earliest reading of the paper; with a fast edge every keyframe
        older than one map version is in K_g,user and K_loc has almost nothing to pick)."""
        pool = [a for a in self.anchor_pool() if a in self.graph and a != kf_id]
        if self.candidate_rule == "covisible":
            nbs = self.graph.neighbors(kf_id)
            candidates = [k for k in self.graph.ids() if k in nbs]
            cset = set(candidates)
            return candidates, [a for a in pool if a not in cset], pool
        aset = set(pool)
        comp = self.graph.component([kf_id], self.graph.ids())
        candidates = [k for k in self.graph.ids() if k != kf_id and k not in aset
                      and k in comp]
        return candidates, [a for a in pool if a in comp], pool

    def _ba_in_worker(self, local: list[int], fixed: list[int]) -> BAResult:
        """Local BA: extract here, solve in the worker process, apply here."""
        t0 = time.perf_counter()
        prob = build_problem(self.map, local, fixed, self.cam, self.T_B_C, self.scale_factor,
                             self.inertial, self.ba_iterations)
        if isinstance(prob, str):
            return BAResult(skipped=prob)
        if self._worker is None:
            self._worker = BAWorker()
        t1 = time.perf_counter()
        sol, tr = self._worker.solve(prob)
        t2 = time.perf_counter()
        n = apply_solution(self.map, prob, sol)
        t3 = time.perf_counter()
        res = result_of(prob, sol, n)
        res.build_ms = (t1 - t0) * 1e3 + sol.graph_ms
        res.optimise_ms = (t3 - t1) * 1e3 - sol.graph_ms
        res.extra.update(extract_ms=(t1 - t0) * 1e3, send_ms=tr.send_ms, solve_ms=tr.solve_ms,
                         solve_cpu_ms=sol.cpu_ms, transfer_ms=tr.overhead_ms,
                         apply_ms=(t3 - t2) * 1e3, lm_ms=sol.lm_ms, graph_ms=sol.graph_ms,
                         bytes_out=tr.bytes_out, bytes_in=tr.bytes_in, pims_sent=tr.pims_sent,
                         restarts=self._worker.restarts)
        return res

    def _cull_points(self, kf_id: int) -> int:
        """ORB-SLAM-style culling of recent points: found/visible < 25 %, or seen by ≤ 2
        keyframes two keyframes after creation."""
        with self.map.lock:
            ids = self.map.recent_point_ids(max(0, kf_id - 3))
            ids = ids[self.map.first_keyframe(ids) < kf_id]
            if len(ids) == 0:
                return 0
            ratio = self.map.found_ratio(ids)
            nobs = self.map.n_observations(ids)
            age = kf_id - self.map.first_keyframe(ids)
            bad = (ratio < 0.25) | ((age >= 2) & (nobs <= 2))
            self.map.remove_points(ids[bad])
            return int(bad.sum())
