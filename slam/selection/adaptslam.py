"""AdaptSLAM policy (paper §VII): Alg. 2 + Alg. 3 for K_loc (Problem 3), lazy greedy for
K_fixed (Problem 4), budgeted Alg. 2 for the upload set K' (Problem 2).

Local map: K_loc is grown from ∅ by the top-h greedy (H, l_thr from the config) over the
candidates connected to k, with k anchored (Problem 3: K_fixed = ∅). Then K_fixed ⊆ anchor_pool
is chosen by lazy greedy on log det Ĩ_loc(K_loc ∪ {k}, K_fixed) (k stays the gauge anchor,
Lemma 2); only anchors adjacent to K_loc can have a positive gain. Empty anchor pool → the
ORB-SLAM3 covisible rule (see base.py).

Upload: the global map Ĩ_glob(K_g,edge ∪ K') is anchored on its first (oldest) keyframe, the
gauge: the oldest on-edge keyframe, or, when nothing is on the edge yet, the oldest candidate
that fits the budget (then uploaded first). On-edge keyframes not connected to the gauge
within K_g,edge are left out of the objective. Candidates are added by the budgeted top-h
greedy (marginal log det gain per byte, best-single check; see greedy.py) among those that
are adjacent to the current set. Candidates with no path to the map cannot be valued by that
objective: each such component is then selected as its own map (gauge = its oldest keyframe)
with the budget that is left, so budget never idles while keyframes wait. With a large map,
on-edge keyframes that touch no candidate are first eliminated exactly (Schur complement
onto the map's boundary), so the per-step cost no longer grows with the size of K_g,edge.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    LocalSelection,
    covisible_fixed,
    finish_local,
    upload_segments,
    validate_local,
    validate_upload,
)
from slam.selection.greedy import grow, lazy_greedy_anchors
from slam.selection.reuse import boundary_schur, logdet_or_ninf, reduced_from_weights
from slam.uncertainty import PoseGraph

FIXED_RULE_PROBLEM4 = "problem4-lazy-greedy"
SCHUR_MIN_BASE = 40   # on-edge keyframes above which the map interior is eliminated first


class Policy:
    """AdaptSLAM selection. `cfg`: SelectionConfig (H, l_thr, reuse)."""

    name = "adaptslam"

    def __init__(self, cfg: Any) -> None:
        self.H = int(cfg.H)
        self.l_thr = int(cfg.l_thr)
        self.reuse = str(cfg.reuse)

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection:
        cands, pool = validate_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)
        # Problem 3's greedy only adds keyframes adjacent to K_loc ∪ {k}: whatever it can pick
        # is within l_loc hops of k, so the universe is cut there (exact, keeps W small when
        # the candidate set is the whole run)
        reach = graph.component([new_kf], cands, max_hops=l_loc)
        comp = [c for c in cands if c in reach]
        W = graph.weight_matrix(comp)
        wa = graph.weight_to_set(comp, [new_kf])
        res = grow(W, wa, 0, max_add=l_loc, H=self.H, l_thr=self.l_thr, mode=self.reuse)
        k_loc = [comp[i] for i in res.chosen]
        stats: dict[str, Any] = {"n_component": len(comp), "n_evals": res.stats["n_evals"],
                                 "reuse": self.reuse}
        if not pool or not k_loc:
            fixed = covisible_fixed(graph, [new_kf, *k_loc], pool or None, l_f)
            return finish_local(graph, new_kf, k_loc, fixed, FIXED_RULE_ORBSLAM3, stats)
        pool_set = set(pool)
        rel_set = {nb for kf in k_loc for nb in graph.neighbors(kf) if nb in pool_set}
        rel = sorted(rel_set, key=graph.order)
        Wfp = graph.weight_block(k_loc, rel)
        A = reduced_from_weights(W, wa, np.asarray(res.chosen, dtype=int))
        picked, gain, st = lazy_greedy_anchors(A, Wfp, l_f)
        fixed = [rel[i] for i in picked]
        stats["n_anchor_evals"] = st["n_evals"]
        stats["n_anchor_pool_adjacent"] = len(rel)
        sel = LocalSelection(local=[new_kf, *k_loc], fixed=fixed, unc=-(res.logdet + gain),
                             fixed_rule=FIXED_RULE_PROBLEM4, stats=stats)
        stats.update(n_local=len(sel.local), n_fixed=len(fixed))
        return sel

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]:
        cands, edge = validate_upload(graph, candidates, on_edge, sizes, budget_bytes)
        left = float(budget_bytes)
        chosen: list[int] = []
        # Problem 2 on each map segment in turn (base.upload_segments), the main map first,
        # with the budget the earlier segments left. Before, a segment no on-edge keyframe
        # reached stopped the loop: after a tracking reset on V102 (fig5, unlimited link) the
        # device uploaded 4 of 223 keyframes.
        for seg_cands, seg_edge in upload_segments(graph, cands, edge):
            more = budgeted_upload(graph, seg_cands, seg_edge, sizes, left, H=self.H,
                                   l_thr=self.l_thr, mode=self.reuse)
            chosen += more
            left -= sum(sizes[c] for c in more)
        return chosen


def upload_problem(graph: PoseGraph, cands: list[int], edge: list[int],
                   sizes: Mapping[int, int], budget: float
                   ) -> tuple[int | None, list[int], list[int], list[int], float]:
    """Set up Problem 2: (gauge, prefix, base, pool, room). `prefix` = [gauge] when the gauge
    is a candidate (nothing on the edge yet), `base` = free on-edge ids connected to the gauge,
    `pool` = candidates reachable from the map that fit, `room` = budget left after prefix.
    gauge None when nothing can be uploaded."""
    prefix: list[int] = []
    if edge:
        gauge = min(edge, key=graph.order)
        base_set = graph.component([gauge], edge)
    else:
        fits = sorted((c for c in cands if sizes[c] <= budget), key=graph.order)
        if not fits:
            return None, [], [], [], budget
        gauge = fits[0]
        prefix = [gauge]
        budget -= sizes[gauge]
        base_set = {gauge}
    base = [b for b in graph.ids() if b in base_set and b != gauge]
    rest = [c for c in cands if c != gauge]
    reach = graph.component(list(base_set), rest)
    pool = [c for c in rest if c in reach and sizes[c] <= budget]
    return gauge, prefix, base, pool, budget


def budgeted_upload(graph: PoseGraph, cands: list[int], edge: list[int],
                    sizes: Mapping[int, int], budget: float, *, H: int, l_thr: int,
                    mode: str) -> list[int]:
    """Problem 2 by the budgeted top-h greedy (module docstring)."""
    gauge, prefix, base, pool, room = upload_problem(graph, cands, edge, sizes, budget)
    if gauge is None or not pool:
        return prefix
    universe = base + pool
    W = graph.weight_matrix(universe)
    wa = graph.weight_to_set(universe, [gauge])
    nb = len(base)
    kw: dict[str, Any] = {}
    touch = (W[:nb, nb:] > 0).any(axis=1)                  # on-edge keyframes next to a cand.
    if mode != "off" and nb > SCHUR_MIN_BASE and not touch.all():
        # exact reduction: candidates only see the boundary of the map, so the interior is
        # eliminated once (Schur complement); gains and the argmax are unchanged
        bnd, S, Aii = boundary_schur(W, wa, touch)
        keep = np.concatenate([bnd, np.arange(nb, len(universe))])
        universe = [universe[i] for i in keep]
        W, wa = W[np.ix_(keep, keep)], wa[keep]
        kw = {"base_matrix": S, "logdet_offset": logdet_or_ninf(Aii), "beam_base_size": nb}
        nb = bnd.size
    costs = np.zeros(len(universe))
    costs[nb:] = [float(sizes[c]) for c in pool]
    res = grow(W, wa, nb, costs=costs, budget=room, H=H, l_thr=l_thr, mode=mode, **kw)
    return prefix + [universe[i] for i in res.chosen]
