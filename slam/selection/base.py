"""Common interface of the keyframe-selection policies, their registry and shared rules.

Every policy answers two questions (paper §VI-B):
- `select_local(graph, new_kf, candidates, anchor_pool, l_loc, l_f)` — Problem 1: the local
  keyframes K_loc ⊆ candidates (= K \\ K_g,user, new keyframe k excluded), |K_loc| ≤ l_loc, and
  the fixed keyframes K_fixed ⊆ anchor_pool (= K_g,user), |K_fixed| ≤ l_f. The returned
  `LocalSelection.local` is [k] + K_loc, so it has at most l_loc + 1 entries (the paper's
  constraint (9) bounds K_loc, k is always in the local map).
- `select_upload(graph, candidates, on_edge, sizes, budget_bytes)` — Problem 2: the keyframes
  K' ⊆ candidates (= K \\ K_g,edge) to upload, Σ sizes[K'] ≤ budget_bytes (bytes).

Uncertainty convention (shared by all policies, DESIGN §3, Alg. 3, Lemma 2): the new keyframe
k is the gauge anchor of the local map (its row of L_loc is deleted, "the first node"), so
`LocalSelection.unc` = Unc(K_loc free; {k} ∪ K_fixed anchored) in the scalar form of
`slam.uncertainty.uncertainty` (6× for the Kronecker pose form). It is None when the chosen
local set has a keyframe without a path to an anchor (possible for baselines such as Random);
`stats["disconnected_node"]` then names it.

Anchor pool empty (before the first map download): every policy uses ORB-SLAM3's fixed rule —
keyframes covisible with a local keyframe but not local themselves (any keyframe of the graph) —
limited to the l_f with the largest total edge weight to the local set (ties: newest first),
and reports `fixed_rule = "orbslam3-covisible"`.

Candidates not connected to k: a keyframe with no path to k or an anchor would make the reduced
Laplacian singular; all policies restrict K_loc to the connected component of k in the graph
induced on candidates ∪ {k} ∪ anchor_pool (`local_component`). AdaptSLAM's Problem 3 has
K_fixed = ∅, so its greedy only ever adds candidates adjacent to the growing K_loc ∪ {k};
baselines may pick a keyframe reachable only through an anchor they then do not fix, which
shows as `unc = None`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from slam.uncertainty import DisconnectedError, PoseGraph, uncertainty

if TYPE_CHECKING:
    from adaptslam.config import SelectionConfig

FIXED_RULE_ORBSLAM3 = "orbslam3-covisible"


@dataclass
class LocalSelection:
    """Result of `select_local`. Ids are keyframe ids of the pose graph."""

    local: list[int]                 # [new_kf] + K_loc
    fixed: list[int]                 # K_fixed
    unc: float | None                # Unc(K_loc; {k} ∪ K_fixed), scalar form; None if singular
    fixed_rule: str                  # e.g. "problem4-lazy-greedy", "orbslam3-covisible"
    stats: dict[str, Any] = field(default_factory=dict)


class SelectionPolicy(Protocol):
    """What every policy module provides (see module docstring for the semantics)."""

    name: str

    def select_local(self, graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                     anchor_pool: Sequence[int], l_loc: int, l_f: int) -> LocalSelection: ...

    def select_upload(self, graph: PoseGraph, candidates: Sequence[int],
                      on_edge: Sequence[int], sizes: Mapping[int, int],
                      budget_bytes: float) -> list[int]: ...


# ---- input validation ---------------------------------------------------------------------
def validate_local(graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                   anchor_pool: Sequence[int], l_loc: int, l_f: int
                   ) -> tuple[list[int], list[int]]:
    """Check the arguments of select_local; return (candidates, anchor_pool) as unique lists
    (order kept, new_kf dropped from candidates). ValueError names the bad argument."""
    if new_kf not in graph:
        raise ValueError(f"new_kf: keyframe {new_kf!r} is not in the pose graph")
    cands = _unique(graph.check_ids(candidates, "candidates"))
    pool = _unique(graph.check_ids(anchor_pool, "anchor_pool"))
    cands = [c for c in cands if c != new_kf]
    if new_kf in pool:
        raise ValueError(f"anchor_pool: contains the new keyframe {new_kf}")
    both = set(cands) & set(pool)
    if both:
        raise ValueError(f"keyframe {min(both)} is both a candidate and in anchor_pool "
                         "(candidates must be K \\ K_g,user)")
    for name, v in (("l_loc", l_loc), ("l_f", l_f)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name} must be an int ≥ 0, got {v!r}")
    return cands, pool


def validate_upload(graph: PoseGraph, candidates: Sequence[int], on_edge: Sequence[int],
                    sizes: Mapping[int, int], budget_bytes: float
                    ) -> tuple[list[int], list[int]]:
    """Check select_upload arguments; return (candidates, on_edge) as unique lists."""
    cands = _unique(graph.check_ids(candidates, "candidates"))
    edge = _unique(graph.check_ids(on_edge, "on_edge"))
    both = set(cands) & set(edge)
    if both:
        raise ValueError(f"keyframe {min(both)} is both a candidate and on_edge "
                         "(candidates must be K \\ K_g,edge)")
    if isinstance(budget_bytes, bool) or not isinstance(budget_bytes, int | float) \
            or math.isnan(budget_bytes) or budget_bytes < 0:
        raise ValueError(f"budget_bytes must be a number ≥ 0, got {budget_bytes!r}")
    for c in cands:
        if c not in sizes:
            raise ValueError(f"sizes: no size for candidate keyframe {c}")
        s = sizes[c]
        if isinstance(s, bool) or not isinstance(s, int | float) or not s > 0 \
                or not math.isfinite(s):
            raise ValueError(f"sizes[{c}] must be a finite number of bytes > 0, got {s!r}")
    return cands, edge


def upload_segments(graph: PoseGraph, cands: list[int], edge: list[int]
                    ) -> list[tuple[list[int], list[int]]]:
    """The map segments that hold candidates, for Problem 2 one segment at a time:
    (candidates, on-edge ids) of each connected component of the graph on K_g,edge ∪
    candidates, oldest first (the map's first keyframe leads). A segment without on-edge
    keyframes (after a tracking reset, say) is its own map, anchored on its oldest keyframe:
    it cannot be valued by the main map's objective, but its keyframes must not wait forever."""
    nodes = [*edge, *cands]
    seen: set[int] = set()
    out = []
    for n in sorted(nodes, key=graph.order):
        if n in seen:
            continue
        comp = graph.component([n], nodes)
        seen |= comp
        cs = [c for c in cands if c in comp]
        if cs:
            out.append((cs, [e for e in edge if e in comp]))
    return out


def _unique(ids: list[int]) -> list[int]:
    seen: set[int] = set()
    out = []
    for i in ids:
        if i not in seen:
            seen.add(i)
            out.append(i)
    return out


# ---- shared rules -------------------------------------------------------------------------
def local_component(graph: PoseGraph, new_kf: int, candidates: Sequence[int],
                    anchor_pool: Sequence[int] = ()) -> list[int]:
    """Candidates in the connected component of new_kf within the graph induced on
    candidates ∪ {new_kf} ∪ anchor_pool (paths may pass through anchors); order kept."""
    comp = graph.component([new_kf], [*candidates, *anchor_pool])
    return [c for c in candidates if c in comp]


def covisible_fixed(graph: PoseGraph, local: Sequence[int], pool: Sequence[int] | None,
                    l_f: int) -> list[int]:
    """ORB-SLAM3 rule: keyframes adjacent to a local keyframe, not local; restricted to `pool`
    when given (None = any keyframe of the graph). Keeps the l_f with the largest total weight
    to the local set (ties: newest first)."""
    local_set = set(local)
    allowed = None if pool is None else set(pool)
    score: dict[int, float] = {}
    for kf in local:
        for nb, w in graph.neighbors(kf).items():
            if nb in local_set or (allowed is not None and nb not in allowed):
                continue
            score[nb] = score.get(nb, 0.0) + w
    ranked = sorted(score, key=lambda x: (-score[x], -graph.order(x)))
    return ranked[:l_f]


FIXED_FALLBACK_SUFFIX = "+covisible-fallback"


def with_fixed_fallback(graph: PoseGraph, sel: LocalSelection, l_f: int) -> LocalSelection:
    """Ablation (selection.fixed_fallback, not the paper): `sel` unchanged if it fixes a
    keyframe; else its local map with ORB-SLAM3's covisible fixed rule over the whole graph
    (the rule every policy uses before the first map download), `fixed_rule` + the suffix.
    A local BA without a fixed keyframe is held by its oldest local keyframe alone."""
    if sel.fixed or l_f <= 0:
        return sel
    fixed = covisible_fixed(graph, sel.local, None, l_f)
    if not fixed:
        return sel
    out = finish_local(graph, sel.local[0], sel.local[1:], fixed,
                       sel.fixed_rule + FIXED_FALLBACK_SUFFIX, sel.stats)
    out.stats["n_fixed"] = len(fixed)
    return out


POOL_MINUS_LOCAL_SUFFIX = "+pool-minus-local"


def with_pool_minus_local(policy: SelectionPolicy, graph: PoseGraph, sel: LocalSelection,
                          pool: Sequence[int], l_f: int) -> LocalSelection:
    """Ablation (selection.anchor_pool = "minus-local", not the paper): K_fixed re-chosen by
    the policy's own fixed rule from `pool` (K_g,user) minus sel's local map, K_loc kept.

    `sel` was chosen with the anchor pool K_g,user minus every neighbour of k (the covisible
    candidate rule), so a K_g,user neighbour of k that the policy left out of K_loc could not
    be fixed. The second call of `policy.select_local` gets exactly sel's K_loc as candidates
    (l_loc = |K_loc|), so every policy keeps that K_loc and only its fixed rule sees the wider
    pool. If a policy would not keep all of K_loc, `sel` is returned unchanged with
    stats["pool_minus_local"] = "local-changed"."""
    new_kf, k_loc = sel.local[0], sel.local[1:]
    if l_f <= 0 or not k_loc:
        return sel
    local_set = set(sel.local)
    wide = [a for a in pool if a not in local_set]
    if not wide:
        return sel
    out = policy.select_local(graph, new_kf, k_loc, wide, len(k_loc), l_f)
    if set(out.local) != local_set:
        sel.stats["pool_minus_local"] = "local-changed"
        return sel
    out.fixed_rule += POOL_MINUS_LOCAL_SUFFIX
    out.stats["pool_minus_local"] = "applied"
    return out


def local_unc(graph: PoseGraph, new_kf: int, k_loc: Sequence[int], fixed: Sequence[int]
              ) -> tuple[float | None, dict[str, Any]]:
    """(Unc(K_loc; {k} ∪ K_fixed), stats) — None + stats['disconnected_node'] if singular."""
    try:
        return uncertainty(graph, k_loc, [new_kf, *fixed]), {}
    except DisconnectedError as e:
        return None, {"disconnected_node": e.node}


def finish_local(graph: PoseGraph, new_kf: int, k_loc: Sequence[int], fixed: Sequence[int],
                 fixed_rule: str, stats: dict[str, Any] | None = None) -> LocalSelection:
    """Assemble a LocalSelection with its uncertainty."""
    unc, extra = local_unc(graph, new_kf, k_loc, fixed)
    st = dict(stats or {})
    st.update(extra)
    st.setdefault("n_local", len(k_loc) + 1)
    st.setdefault("n_fixed", len(fixed))
    return LocalSelection(local=[new_kf, *k_loc], fixed=list(fixed), unc=unc,
                          fixed_rule=fixed_rule, stats=st)


def upload_fill(order: Sequence[int], sizes: Mapping[int, int], budget_bytes: float
                ) -> list[int]:
    """Take keyframes in `order` while they fit (a keyframe that does not fit is skipped)."""
    out, used = [], 0.0
    for kf in order:
        if used + sizes[kf] <= budget_bytes:
            out.append(kf)
            used += sizes[kf]
    return out


# ---- registry -----------------------------------------------------------------------------
POLICY_MODULES: dict[str, str] = {
    "adaptslam": "slam.selection.adaptslam",
    "random": "slam.selection.random_policy",
    "drop_oldest": "slam.selection.drop_oldest",
    "orbbuf": "slam.selection.orbbuf",
    "bruteforce": "slam.selection.bruteforce",
    "orbslam3": "slam.selection.orbslam3",
}


def get_policy(name: str, cfg: SelectionConfig | None = None) -> SelectionPolicy:
    """Instantiate policy `name` (see POLICY_MODULES) configured by `cfg`
    (adaptslam.config.SelectionConfig; None = defaults). ValueError for unknown names."""
    import importlib

    if name not in POLICY_MODULES:
        raise ValueError(f"unknown selection policy {name!r}; expected one of "
                         f"{sorted(POLICY_MODULES)}")
    if cfg is None:
        from adaptslam.config import SelectionConfig
        cfg = SelectionConfig()
    mod = importlib.import_module(POLICY_MODULES[name])
    return mod.Policy(cfg)
