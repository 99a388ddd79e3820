"""Which stored runs answer which sweep and which claim (no formatting, no I/O but the store).

A stored run carries the spec the runner gave it (extra_json "spec"); a sweep's runs are the
ones whose spec matches one of its cells, grouped by variant (max_frames, edge, code revision)
so runs of different code are never pooled. A claim's pairs are, per cell of the figure's grid,
the metric values of its two policies' complete runs.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from typing import Any

import numpy as np

from experiments import claims as cl
from experiments.loop_audit import AUDIT_KEY
from experiments.sweeps import PAPER_SEQUENCES, SWEEPS, Sweep

MATCH_FIELDS: tuple[str, ...] = ("sequence", "mode", "policy", "local_policy", "upload_policy",
                                 "l_loc", "l_f", "constraint", "share")
UNPINNED = "unpinned"       # runs stored before code revisions were recorded per sweep run
LATENCY_PARTS: tuple[str, ...] = ("latency.local_map_selection.mean", "latency.local_ba.mean")
GLOBAL_MAP_SWEEPS: tuple[str, ...] = ("fig4",)   # the paper reports the edge's global map
# keep-up rule: a run whose paced device dropped more than KEEP_UP_MAX_DROPPED of the camera's
# frames AND tracked more than KEEP_UP_SLOW_FACTOR × slower per frame than the median of its
# section's runs on the same sequence and mode ran on a host too slow for 1× playback (the
# same code does the same work per frame); it is shown but left out of means and claims
KEEP_UP_MAX_DROPPED = 0.10
KEEP_UP_SLOW_FACTOR = 1.5
TRACKING_METRIC = "latency.tracking.mean"


def local_map_latency_ms(metrics: dict[str, float | None]) -> float | None:
    """Table I metric of one run when the runner did not store `local_map_latency_ms` (from
    summary.json): latency.local_map_total.mean, else local_map_selection + local_ba means
    of the telemetry [ms]."""
    tot = metrics.get("latency.local_map_total.mean")
    if tot is not None:
        return float(tot)
    parts = [metrics.get(k) for k in LATENCY_PARTS]
    return float(sum(parts)) if all(p is not None for p in parts) else None  # type: ignore[misc]


def dropped_share(metrics: dict[str, float | None]) -> float | None:
    """Share of the camera's frames the paced device dropped because it was behind (0..1):
    summary.dropped / summary.frames, else over dropped + frames tracked (latency.tracking.n,
    runs stored before summary.frames was); None when the run recorded neither."""
    d = metrics.get("summary.dropped")
    if d is None:
        return None
    n = metrics.get("summary.frames")
    if n is None:
        tracked = metrics.get("latency.tracking.n")
        n = None if tracked is None else float(d) + float(tracked)
    return float(d) / float(n) if n else None


def host_starved(rows: Iterable[dict[str, Any]]) -> set[str]:
    """run_ids of the complete rows whose device fell behind because the host was slow (the
    keep-up rule above). Both signs are needed: on TUM-VI's room1 the device drops 6-17 % of
    the frames at normal tracking speed on every host, which is the device's own pace, not
    the host's; a slow host shows as tracking slower than the run's peers."""
    done = [r for r in rows if r["status"] == "complete"
            and r["metrics"].get(TRACKING_METRIC) is not None]
    def peer_key(r: dict[str, Any]) -> tuple[Any, Any]:
        return r["spec"].get("sequence"), r["spec"].get("mode")

    peers: dict[tuple[Any, Any], list[float]] = defaultdict(list)
    for r in done:
        peers[peer_key(r)].append(float(r["metrics"][TRACKING_METRIC]))
    median = {k: float(np.median(v)) for k, v in peers.items()}
    out = set()
    for r in done:
        share = dropped_share(r["metrics"])
        if share is not None and share > KEEP_UP_MAX_DROPPED and \
                float(r["metrics"][TRACKING_METRIC]) > KEEP_UP_SLOW_FACTOR * median[peer_key(r)]:
            out.add(str(r["run_id"]))
    return out


def load_rows(store: Any) -> list[dict[str, Any]]:
    """Every sweep run in the store: {run_id, status, spec, metrics, error, seconds}."""
    rows = []
    for r in store.runs():
        spec = r["extra"].get("spec")
        if not isinstance(spec, dict):
            continue
        mets = {k: v for k, (v, _) in store.metrics(r["run_id"]).items()}
        if mets.get(cl.LATENCY_METRIC) is None:
            mets[cl.LATENCY_METRIC] = local_map_latency_ms(mets)
        rows.append({"run_id": r["run_id"], "status": r["status"], "spec": spec,
                     "metrics": mets, "error": r["extra"].get("error"),
                     "seconds": r["extra"].get("seconds"),
                     "code_rev": r["extra"].get("code_rev") or UNPINNED,
                     "source_dir": r["extra"].get("source_dir"),
                     "loop_audit": (r["extra"].get(AUDIT_KEY) or {}).get("row")})
    return rows


def canon(x: Any) -> str:
    """x as sorted-key JSON: the comparable form of a spec field (dicts, lists, None)."""
    return json.dumps(x, sort_keys=True, default=str)


def _sig(spec: dict[str, Any]) -> tuple[Any, ...]:
    # an ablation's overrides (absent from the specs of runs without any) tell its runs
    # apart from the figure's own: fig5-horizon's cells are fig5's plus one override
    extra = canon(list(spec.get("overrides") or []))
    return (*(canon(spec.get(f)) for f in MATCH_FIELDS if f != "sequence"), extra)


def stored_spec(spec: Any) -> dict[str, Any]:
    """A RunSpec as the nested dict a stored run's spec is compared with."""
    from dataclasses import asdict

    return {**asdict(spec), "constraint": asdict(spec.constraint)}


def sweep_rows(sweep: Sweep, rows: Iterable[dict[str, Any]]
               ) -> dict[tuple[Any, Any, str], list[dict]]:
    """Rows belonging to `sweep`, keyed by variant (max_frames, edge, code revision: runs of
    different code are never pooled into one claim): the row's spec matches
    one of the sweep's cells in everything but the sequence, and the sequence is one of the
    sweep's or a stand-in outside every sweep's set (e.g. euroc-micro via --sequences; not
    fig2-degraded's render, whose cells are fig2's)."""
    cells = {_sig(stored_spec(s)) for s in sweep.expand(trials=1)}
    named = {*PAPER_SEQUENCES, *(q for sw in SWEEPS.values() for q in sw.sequences)}
    out: dict[tuple[Any, Any, str], list[dict]] = defaultdict(list)
    for r in rows:
        seq = r["spec"].get("sequence")
        if _sig(r["spec"]) in cells and (seq in sweep.sequences or seq not in named):
            out[(r["spec"].get("max_frames"), r["spec"].get("edge"),
                 str(r.get("code_rev") or UNPINNED))].append(r)
    return out


def cell_of(spec: dict[str, Any], drop: tuple[str, ...] = ("policy",)) -> tuple[Any, ...]:
    """The cell a run belongs to: (sequence, mode, l_loc, constraint) minus `drop`, canonical."""
    keys = ("sequence", "mode", "l_loc", "constraint")
    return tuple(canon(spec.get(k)) for k in keys if k not in drop)


def spec_field(spec: dict[str, Any], name: str) -> Any:
    """A spec field a claim selects on; `bandwidth` is the constraint's Mbit/s (else None)."""
    if name == "bandwidth":
        c = spec.get("constraint") or {}
        return float(c["value"]) if c.get("kind") == "bandwidth" else None
    return spec.get(name)



def has_metric(rows: Iterable[dict[str, Any]], metric: str) -> bool:
    """Whether any complete row recorded `metric`."""
    return any(r["status"] == "complete" and r["metrics"].get(metric) is not None
               for r in rows)


def claim_metric(claim: cl.Claim, rows: list[dict[str, Any]]) -> str:
    """The metric `claim` is judged on: its own when a complete row has it, else its fallback."""
    if claim.fallback is None or has_metric(rows, claim.metric):
        return claim.metric
    return claim.fallback


def sweep_metric(sweep: Sweep, rows: list[dict[str, Any]]) -> tuple[str, bool]:
    """(metric of the section's table, True when it is the device-ATE fallback of a sweep that
    reports the global map)."""
    if sweep.figure == "table1":
        return cl.LATENCY_METRIC, False
    if sweep.figure in GLOBAL_MAP_SWEEPS:
        ok = has_metric(rows, cl.GLOBAL_MAP_METRIC)
        return (cl.GLOBAL_MAP_METRIC, False) if ok else (cl.DEVICE_ATE_METRIC, True)
    return cl.DEVICE_ATE_METRIC, False


def _claim_sides(claim: cl.Claim) -> tuple[tuple[tuple[tuple[str, object], ...], str],
                                           tuple[tuple[tuple[str, object], ...], str],
                                           tuple[str, ...]]:
    """((selection, policy) of group A, of group B, spec fields dropped from the cell key)."""
    if claim.kind == "increase":
        return (claim.where, claim.policy), (claim.against, claim.baseline), ("policy", "l_loc")
    # orbslam3 ignores l_loc (its cells have none): pair it with every l_loc
    drop = ("policy", "l_loc") if "orbslam3" in (claim.policy, claim.baseline) else ("policy",)
    return (claim.where, claim.policy), (claim.where, claim.baseline), drop


def claim_pairs(claim: cl.Claim, rows: list[dict[str, Any]], metric: str | None = None
                ) -> list[tuple[list[float], list[float]]]:
    """(values A, values B) per cell for `claim` from complete rows, on `metric` (default:
    claim_metric). Callers leave host-starved rows out first (host_starved)."""
    metric = metric or claim_metric(claim, rows)
    (sel_a, pol_a), (sel_b, pol_b), drop = _claim_sides(claim)

    def vals(select: tuple[tuple[str, object], ...], policy: str) -> dict[tuple[Any, ...],
                                                                          list[float]]:
        g: dict[tuple[Any, ...], list[float]] = defaultdict(list)
        for r in rows:
            s = r["spec"]
            if r["status"] != "complete" or s.get("policy") != policy:
                continue
            if any(spec_field(s, k) != v for k, v in select):
                continue
            v = r["metrics"].get(metric)
            if v is not None and np.isfinite(v):
                g[cell_of(s, drop)].append(float(v))
        return g

    a, b = vals(sel_a, pol_a), vals(sel_b, pol_b)
    return [(a[k], b[k]) for k in sorted(set(a) & set(b))]


def grid_specs(sweep: Sweep, rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The specs (as stored dicts) of one trial of `sweep`'s whole grid: on the sweep's own
    sequences, or on the stand-ins a section ran (euroc-micro smoke runs) when it ran none of
    them. A claim is judged only on a section that covers its cells of this grid."""
    present = {r["spec"].get("sequence") for r in rows}
    seqs = sweep.sequences if present & set(sweep.sequences) else tuple(sorted(map(str, present)))
    return [stored_spec(s) for s in sweep.expand(trials=1, sequences=seqs)]


def grid_cells(claim: cl.Claim, specs: Iterable[dict[str, Any]]) -> int:
    """How many cells `claim` averages over in the grid `specs` (grid_specs)."""
    (sel_a, pol_a), (sel_b, pol_b), drop = _claim_sides(claim)
    specs = list(specs)

    def cells(select: tuple[tuple[str, object], ...], policy: str) -> set[tuple[Any, ...]]:
        return {cell_of(s, drop) for s in specs if s.get("policy") == policy
                and all(spec_field(s, k) == v for k, v in select)}

    return len(cells(sel_a, pol_a) & cells(sel_b, pol_b))

