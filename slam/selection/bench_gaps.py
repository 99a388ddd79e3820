"""Selection benchmark, part 2: uncertainty gaps to brute force and the upload benchmark.

Gap study (Problems 3 and 1). Instances are built the way the timing grid and a running
system build them, at a keyframe k of the run. Layout "window": the candidates are the ρ
keyframes before k (K \\ K_g,user) and the anchor pool is EVERY older keyframe (K_g,user;
brute force enumerates only the pool keyframes adjacent to its K_loc). Layout "revisit":
half of the candidates are older keyframes covisible with the newest ones that are not in
K_g,user (see `instance`), which is where choosing K_loc is not just "keep the newest".
Graph families: the generated VI run (IMU chain, weight 500) and the same camera path
without IMU edges (V-SLAM: covisibility only), each for `seeds`; or the recorded graph.
Snapshots are spread over the whole run (first lap, revisits). Per problem and policy:
mean / p90 / max of (Unc − Unc_bf)/|Unc_bf|, how many instances the policy solves exactly
(gap ≤ 1e-9) and within 2 %. An instance where DropOldest already matches brute force is
"easy"; AdaptSLAM's gap is also given over the other ("hard") instances. For Problem 1,
AdaptSLAM's gap is split into the loss of the greedy Problem 4 (its anchors vs the best
anchors for its own K_loc, enumerated) and the loss of the decomposition (K_loc chosen with
k as the only anchor, Problem 3).
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from typing import Any

import numpy as np

from slam.selection import kernels
from slam.selection.base import POLICY_MODULES, get_policy
from slam.selection.bruteforce import TooManyCombinationsError, batch_logdet
from slam.selection.graphgen import RunModel, grow_graph
from slam.uncertainty import DisconnectedError, PoseGraph, uncertainty

GAP_POLICIES = ("adaptslam", "drop_oldest", "orbbuf", "random")
EXACT = 1e-9


def prefix_graph(src: PoseGraph, ids: list[int]) -> PoseGraph:
    """The graph as it was when ids[-1] was inserted (keyframes ids, all their edges)."""
    g = PoseGraph(imu_weight=src.imu_weight, min_covis_weight=src.min_covis_weight)
    keep = set(ids)
    for kf in ids:
        g.add_keyframe(kf)
    for a in ids:
        for b in src.neighbors(a):
            if b in keep and src.order(a) < src.order(b):
                if src.has_imu_edge(a, b):
                    g.add_imu_edge(a, b)
                c = src.covisibility(a, b)
                if c:
                    g.set_covisibility(a, b, c)
    return g


def rel_gap(u: float | None, ref: float) -> float | None:
    """(u − ref)/|ref|; None when u is None (disconnected selection)."""
    return None if u is None else (u - ref) / abs(ref)


def _unc(g: PoseGraph, free: list[int], anchors: list[int]) -> float | None:
    try:
        return uncertainty(g, free, anchors)
    except DisconnectedError:
        return None


def best_anchors_unc(g: PoseGraph, k: int, k_loc: list[int], pool: list[int], l_f: int
                     ) -> float | None:
    """min over K_fixed ⊆ pool (|K_fixed| ≤ l_f) of Unc(K_loc; {k} ∪ K_fixed), exhaustive over
    the pool keyframes adjacent to K_loc (maximal sets suffice: anchors only add to L̃)."""
    if not k_loc:
        return 0.0
    ps = set(pool)
    adj = sorted({nb for x in k_loc for nb in g.neighbors(x) if nb in ps}, key=g.order)
    r = min(l_f, len(adj))
    W = g.weight_matrix(k_loc)
    wa = g.weight_to_set(k_loc, [k])
    Wf = g.weight_block(k_loc, adj)
    combos = np.array(list(itertools.combinations(range(len(adj)), r)), dtype=int)
    combos = combos.reshape(max(1, math.comb(len(adj), r)), r)
    extra = Wf[:, combos].sum(axis=2).T
    idx = np.tile(np.arange(len(k_loc)), (len(combos), 1))
    ld = batch_logdet(W, wa, idx, extra).max()
    return None if not np.isfinite(ld) else -float(ld)


def instance(g: PoseGraph, ids: list[int], pos: int, rho: int, layout: str, seed: int
             ) -> tuple[int, list[int], list[int]]:
    """(k, candidates, anchor pool) at position pos. "window": the ρ keyframes before k are
    the candidates (K \\ K_g,user), every older keyframe is in the pool. "revisit": the ρ/2
    keyframes before k plus up to ρ/2 older keyframes that share an edge with them or with k
    (drawn with `seed`) are the candidates — older keyframes that never reached the user's
    global map (not uploaded under a tight budget, or a map download that lags a loop) —
    and the pool is every other older keyframe."""
    k = ids[pos]
    if layout == "window":
        return k, ids[pos - rho: pos], ids[: pos - rho]
    half = rho // 2
    newest = ids[pos - half: pos]
    near = {nb for x in [k, *newest] for nb in g.neighbors(x)}
    older = [x for x in ids[: pos - half] if x in near]
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(older), size=min(rho - half, len(older)), replace=False))
    extra = [older[i] for i in pick]
    cands = sorted([*extra, *newest], key=g.order)
    taken = set(cands)
    return k, cands, [x for x in ids[:pos] if x not in taken]


def _families(full: PoseGraph | None, seeds: tuple[int, ...], n_kf: int
              ) -> list[tuple[str, PoseGraph]]:
    if full is not None:
        return [("recorded", full)]
    out = []
    for inertial in (True, False):
        for s in seeds:
            m = RunModel(n_keyframes=n_kf, inertial=inertial, seed=s)
            out.append((f"{'vi' if inertial else 'v'}-seed{s}", grow_graph(m)))
    return out


def _summary(v: list[float]) -> dict[str, Any]:
    if not v:
        return {"n": 0, "mean": None, "p90": None, "max": None, "exact": 0, "within_2pct": 0}
    return {"n": len(v), "mean": round(statistics.mean(v), 6),
            "p90": round(float(np.percentile(v, 90)), 6), "max": round(max(v), 6),
            "exact": sum(x <= EXACT for x in v), "within_2pct": sum(x <= 0.02 for x in v)}


def bruteforce_gaps(full: PoseGraph | None, quick: bool, tiny: bool = False,
                    cap: int | None = None) -> dict[str, Any]:
    """The gap study (module docstring). `full` None = generated families. `cap`: brute-force
    combination cap (default 25 M with the compiled enumeration, else 2 M)."""
    if cap is None:
        cap = 25_000_000 if kernels.AVAILABLE else 2_000_000
    cases3 = [(12, 5), (16, 6), (20, 8)] if not quick else [(12, 5), (16, 6)]
    cases1 = [(10, 4, 3), (12, 5, 3)] if not quick else [(10, 4, 3)]
    seeds, n_snap, n_kf = ((0, 1), 6, 300) if not quick else ((0,), 3, 220)
    if tiny:
        cases3, cases1, seeds, n_snap, n_kf = [(8, 3)], [(8, 3, 2)], (0,), 1, 120
    fams = _families(full, seeds, n_kf)
    out: dict[str, Any] = {"instances": "layouts window (candidates = the ρ keyframes before "
                           "k, pool = every older keyframe) and revisit (half the candidates "
                           "older covisible keyframes not on the user's map); families "
                           + ", ".join(f for f, _ in fams),
                           "bruteforce_max_combinations": cap}
    t0 = time.perf_counter()
    for label, cases in (("problem3", cases3), ("problem1", cases1)):
        per: dict[str, list[float]] = {p: [] for p in GAP_POLICIES}
        hard: list[float] = []
        p4_loss: list[float] = []
        decomp: list[float] = []
        discon = {p: 0 for p in GAP_POLICIES}
        refused = 0
        by_family: dict[str, list[float]] = {}
        for fam, graph in fams:
            ids = graph.ids()
            for case in cases:
                rho, l_loc = case[0], case[1]
                l_f = case[2] if len(case) > 2 else 0
                if len(ids) < rho + 12:
                    continue
                lo = rho + 8
                for pos, layout in itertools.product(
                        sorted({int(x) for x in np.linspace(lo, len(ids) - 1, n_snap)}),
                        ("window", "revisit")):
                    g = prefix_graph(graph, ids[: pos + 1])
                    k, cands, pool = instance(g, ids, pos, rho, layout, seed=pos)
                    if label == "problem3":
                        pool = []
                    bfp = get_policy("bruteforce", _cfg(cap))
                    try:
                        bf = bfp.select_local(g, k, cands, pool, l_loc, l_f)
                    except TooManyCombinationsError:
                        refused += 1
                        continue
                    ref = bf.unc if label == "problem1" else _unc(g, bf.local[1:], [k])
                    if ref is None:
                        continue
                    sels = {p: get_policy(p, _cfg(cap)).select_local(g, k, cands, pool, l_loc,
                                                                    l_f)
                            for p in GAP_POLICIES}
                    gaps = {}
                    for p, sel in sels.items():
                        u = sel.unc if label == "problem1" else _unc(g, sel.local[1:], [k])
                        gaps[p] = rel_gap(u, ref)
                        if gaps[p] is None:
                            discon[p] += 1
                        else:
                            per[p].append(gaps[p])
                    ga = gaps["adaptslam"]
                    if ga is not None:
                        by_family.setdefault(f"{fam}/{layout}", []).append(ga)
                        if gaps["drop_oldest"] is None or gaps["drop_oldest"] > EXACT:
                            hard.append(ga)
                    if label == "problem1" and ga is not None:
                        ad = sels["adaptslam"]
                        best = best_anchors_unc(g, k, ad.local[1:], pool, l_f)
                        if best is not None:
                            p4_loss.append(rel_gap(ad.unc, best))
                            decomp.append(rel_gap(best, ref))
        res = {p: {**_summary(v), "disconnected": discon[p]} for p, v in per.items()}
        res["cases"] = [list(c) for c in cases]
        res["refused_over_cap"] = refused
        res["adaptslam_hard_instances"] = _summary(hard)
        res["adaptslam_by_family"] = {f: _summary(v) for f, v in by_family.items()}
        if label == "problem1":
            res["adaptslam_problem4_greedy_loss"] = _summary(p4_loss)
            res["adaptslam_decomposition_loss"] = _summary(decomp)
        out[label] = res
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


class _cfg:  # noqa: N801 - minimal SelectionConfig stand-in
    def __init__(self, cap: int) -> None:
        self.H, self.l_thr, self.reuse, self.seed = 5, 30, "exact", 0
        self.bruteforce_max_combinations = cap
        self.bruteforce_restrict = False       # the reference optimum: exact or refused


def upload_bench(full: PoseGraph, ids: list[int], repeats: int, timer: Any,
                 tiny: bool = False) -> dict[str, Any]:
    """Problem 2: ms per select_upload (ρ = 60) and global-Unc gap to brute force (ρ = 14).
    `timer(fn, repeats)` -> (best wall ms, result), with the cpu ms in timer.cpu_ms."""
    rng = np.random.default_rng(0)
    sizes = {kf: int(rng.lognormal(math.log(40_000), 0.3)) for kf in ids}
    out: dict[str, Any] = {"sizes": "lognormal, median 40 kB", "budget": "half the bytes"}
    pos = len(ids) - 1
    cases = (("timing", 20, 30), ("gap", 8, 10)) if tiny else (("timing", 60, 120),
                                                               ("gap", 14, 30))
    for label, rho, n_edge in cases:
        if len(ids) < rho + 4:
            continue
        g = prefix_graph(full, ids[: pos + 1])
        cands, edge = ids[pos - rho + 1: pos + 1], ids[max(0, pos - rho - n_edge + 1):
                                                       pos - rho + 1]
        budget = 0.5 * sum(sizes[c] for c in cands)
        glob: dict[str, float | None] = {}
        ms: dict[str, float] = {}
        cpu_up: dict[str, float] = {}
        for name in POLICY_MODULES:
            if name == "bruteforce" and label == "timing":
                continue
            pol = get_policy(name, _cfg(2_000_000))
            t, up = timer(lambda pol=pol, g=g, c=cands, e=edge, b=budget:
                          pol.select_upload(g, c, e, sizes, b),
                          1 if name == "bruteforce" else repeats)
            ms[name] = round(t, 3)
            cpu_up[name] = round(timer.cpu_ms, 3)
            glob[name] = _unc(g, [x for x in [*edge, *up] if x != edge[0]], [edge[0]])
        if label == "timing":
            out["rho"] = rho
            out["ms_per_selection"] = ms
            out["cpu_ms_per_selection"] = cpu_up
        else:
            ref = glob["bruteforce"]
            if ref is None:
                continue
            out["gap_rho"] = rho
            out["gap_vs_bruteforce"] = {p: (None if u is None else round(rel_gap(u, ref), 6))
                                        for p, u in glob.items() if p != "bruteforce"}
    return out
