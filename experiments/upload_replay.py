"""Offline replay of the upload decision (Problem 2) on a recorded keyframe graph.

Input: the file `adaptslam run --record-graph` writes (version 1: the keyframe insertion
stream with times, the final graph's nodes and total edge weights). Keyframes arrive at their
recorded times (sequence seconds from the first keyframe) and join the upload graph with their
final-graph edges to keyframes already there (culled keyframes are left out). Every window of
`window_s` the policy picks from the candidates (arrived, not on the edge, and with a horizon
no older than `horizon_s`) under a token-bucket budget of `fraction` × the run's mean keyframe
rate × window_s keyframes, every keyframe costing 1 (the real messages differ by a few %).
What is picked is on the edge from the next window on (no link delay, no loss).

This isolates the policies' upload rule from tracking, local mapping, the link and the edge:
the same graph, the same budget, deterministic (Random: its seed). It answers where each
rule's edge map ends and how far it trails the device. Problem 2's objective gives a keyframe
with no edge to K_g,edge ∪ K' no gain, so AdaptSLAM grows one connected region from the first
keyframe; below the keyframe rate that region trails the device further every window, and a
thin covisibility cut (V102 at 41-46 s) holds it while gaps behind it remain. Edge weights are
the final graph's (the device's grow while points are fused). No I/O here but `load_stream`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slam.uncertainty import PoseGraph


@dataclass(frozen=True)
class KeyframeStream:
    """Keyframe ids in insertion order with their times [s from the first keyframe] and the
    final graph's edges {(a, b): total weight} (a < b), over the final graph's nodes."""

    ids: tuple[int, ...]
    t_s: tuple[float, ...]
    edges: dict[tuple[int, int], float]
    min_weight: int                     # the run's min_covis_weight (shared points)

    @property
    def duration_s(self) -> float:
        return self.t_s[-1] if self.t_s else 0.0


@dataclass(frozen=True)
class ReplayResult:
    """One policy's replay: keyframes uploaded, time [s] of the newest keyframe on the edge at
    the end, the mean over windows of device time − newest edge keyframe time [s], and the
    share of keyframes with no edge keyframe within `near_s` seconds at the end."""

    policy: str
    horizon_s: float | None
    uploaded: int
    keyframes: int
    last_edge_kf_s: float
    mean_trail_s: float
    far_share: float


def stream_from_obj(obj: dict[str, Any], source: str = "graph") -> KeyframeStream:
    """The keyframe stream of a recorded graph (ValueError naming `source` and the field)."""
    if obj.get("version") != 1 or not isinstance(obj.get("keyframes"), list):
        raise ValueError(f"{source}: not a version-1 recorded graph (adaptslam run "
                         "--record-graph): need 'version': 1 and a 'keyframes' list")
    nodes = obj.get("nodes")
    if not isinstance(nodes, list):
        raise ValueError(f"{source}: recorded graph without a 'nodes' list")
    keep = {int(n) for n in nodes}
    seen: dict[int, float] = {}
    for i, k in enumerate(obj["keyframes"]):
        try:
            kid, t = int(k["id"]), float(k["t_s"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{source}: keyframes[{i}] needs an integer 'id' and a 't_s'"
                             ) from None
        if kid in keep and kid not in seen:
            seen[kid] = t
    if not seen:
        raise ValueError(f"{source}: no keyframe of 'nodes' in the 'keyframes' stream")
    t0 = min(seen.values())
    order = sorted(seen, key=lambda k: (seen[k], k))
    edges: dict[tuple[int, int], float] = {}
    for i, e in enumerate(obj.get("edges", [])):
        try:
            a, b, w = int(e[0]), int(e[1]), float(e[2])
        except (IndexError, TypeError, ValueError):
            raise ValueError(f"{source}: edges[{i}] must be [a, b, weight]") from None
        if a in seen and b in seen and a != b and w > 0:
            edges[(min(a, b), max(a, b))] = w
    return KeyframeStream(tuple(order), tuple(seen[k] - t0 for k in order), edges,
                          max(1, int(obj.get("min_covis_weight", 1))))


def load_stream(path: Path) -> KeyframeStream:
    """`stream_from_obj` of a JSON file (ValueError naming the file when it is not JSON)."""
    try:
        obj = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read a recorded graph: {e}") from None
    return stream_from_obj(obj, str(path))


def replay(stream: KeyframeStream, policy: Any, *, fraction: float, window_s: float = 1.0,
           horizon_s: float | None = None, near_s: float = 5.0, name: str = "") -> ReplayResult:
    """Replay `policy` (a slam.selection policy: select_upload) on `stream` (module doc)."""
    if not 0 < fraction <= 1 or window_s <= 0 or (horizon_s is not None and horizon_s <= 0):
        raise ValueError(f"replay: fraction must be in (0, 1] (got {fraction}), window_s > 0 "
                         f"(got {window_s}) and horizon_s > 0 or unset (got {horizon_s})")
    n = len(stream.ids)
    rate = n / max(stream.duration_s, window_s)               # keyframes per second
    per_window = fraction * rate * window_s
    # recorded totals enter as covisibility, kept from the run's threshold on (as on the device)
    g = PoseGraph(min_covis_weight=stream.min_weight)
    nbrs: dict[int, dict[int, float]] = {}
    for (a, b), w in stream.edges.items():
        nbrs.setdefault(a, {})[b] = w
        nbrs.setdefault(b, {})[a] = w
    t_of = dict(zip(stream.ids, stream.t_s, strict=True))
    on_edge: list[int] = []
    edge_set: set[int] = set()
    tokens, nxt, trail, t = 0.0, 0, [], 0.0
    while True:
        while nxt < n and stream.t_s[nxt] <= t:
            kid = stream.ids[nxt]
            g.add_keyframe(kid)
            for other, w in nbrs.get(kid, {}).items():
                if other in g:
                    g.set_covisibility(kid, other, round(w))
            nxt += 1
        tokens = min(tokens + per_window, per_window + 1.0)
        oldest = -float("inf") if horizon_s is None else t - horizon_s
        cands = [k for k in stream.ids[:nxt] if k not in edge_set and t_of[k] >= oldest]
        if cands and tokens >= 1.0:
            picked = policy.select_upload(g, cands, list(on_edge), dict.fromkeys(cands, 1),
                                          float(int(tokens)))
            tokens -= len(picked)
            on_edge += picked                  # candidates: none of them is on the edge yet
            edge_set.update(picked)
        if nxt:
            newest = max((t_of[k] for k in on_edge), default=0.0)
            trail.append(min(t, stream.duration_s) - newest)
        if nxt >= n and t >= stream.duration_s:
            break
        t += window_s
    edge_t = sorted(t_of[k] for k in on_edge)
    far = sum(1 for k in stream.ids if not any(abs(t_of[k] - e) <= near_s for e in edge_t))
    label = name or str(getattr(policy, "name", type(policy).__name__))
    return ReplayResult(label, horizon_s, len(on_edge), n, edge_t[-1] if edge_t else 0.0,
                        sum(trail) / len(trail) if trail else 0.0, far / n)


def markdown(results: list[ReplayResult], fraction: float) -> str:
    """The replays as a Markdown table."""
    L = [f"Upload replay: {fraction:.0%} of the keyframe rate per window, equal sizes.", "",
         "| policy | horizon [s] | uploaded | newest edge kf at the end [s] | mean trail [s] | "
         "kfs > 5 s from the edge map |", "|---|---|---|---|---|---|"]
    for r in results:
        L.append(f"| {r.policy} | {r.horizon_s or '–'} | {r.uploaded} of {r.keyframes} | "
                 f"{r.last_edge_kf_s:.1f} | {r.mean_trail_s:.1f} | {r.far_share:.0%} |")
    return "\n".join(L)
