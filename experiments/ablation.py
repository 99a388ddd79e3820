"""An ablation sweep against the sweep it varies, read from two results archives
(docs/results/<sweep>@<rev12>.jsonl, evaluation.archive): no run folders needed.

Runs are matched into cells by (sequence, mode, constraint, policy, l_loc) and, by default,
on the seeds both archives hold for that cell (`seeds="common"`; `"all"` keeps every trial).
For each cell: the device trajectory's RMS ATE [m] (`ate_rmse`), the edge map's RMS ATE [m]
(`global_map_ate_rmse`, Fig. 4's metric), where the edge map ends [s of sequence time] (the
loop audit's coverage) and the wrong loops. Then, per (mode, constraint, policy), the
ablation's effect: the reduction 1 − mean_ablation / mean_base averaged over sequences with
a bootstrap CI (experiments.claims.estimate); and inside each archive the reduction of one
policy against another (e.g. AdaptSLAM vs ORBBuf), so a reader sees whether the ablation
changes a claim's comparison and why.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from experiments.claims import Estimate, estimate

METRICS: dict[str, str] = {"device": "ate_rmse", "edge": "global_map_ate_rmse"}
CellKey = tuple[str, str, str, str, Any]      # sequence, mode, constraint, policy, l_loc


@dataclass(frozen=True)
class RunPoint:
    """One complete run of an archive: its cell, seed and measured values (None: absent)."""

    sequence: str
    mode: str
    constraint: str
    policy: str
    l_loc: int | None
    seed: int
    device: float | None         # device trajectory RMS ATE [m]
    edge: float | None           # edge map RMS ATE [m]
    map_end_s: float | None      # last edge keyframe [s of sequence time]
    trajectory_s: float | None
    wrong_loops: int | None

    @property
    def cell(self) -> CellKey:
        return (self.sequence, self.mode, self.constraint, self.policy, self.l_loc)


def constraint_label(c: dict[str, Any] | None) -> str:
    """'fraction=0.5', 'bandwidth=80', 'trace=foot1', or 'unlimited' for a spec's constraint."""
    if not c or c.get("kind") in (None, "unlimited"):
        return "unlimited"
    if c.get("trace"):
        return f"trace={c['trace']}"
    return f"{c['kind']}={c.get('value', 0):g}"


def _metric(rec: dict[str, Any], name: str) -> float | None:
    v = rec["metrics"].get(name, [None, ""])[0]
    return None if v is None or not np.isfinite(v) else float(v)


def run_points(records: Iterable[dict[str, Any]], where: str = "archive") -> list[RunPoint]:
    """The complete sweep runs of `records` (evaluation.archive.read_archive lines); a line
    without a sweep spec is a ValueError naming `where` and the run."""
    out = []
    for rec in records:
        run = rec["run"]
        if run["status"] != "complete":
            continue
        spec = run["extra"].get("spec")
        if not isinstance(spec, dict) or "sequence" not in spec or "seed" not in spec:
            raise ValueError(f"{where}: run {run['run_id']} has no sweep spec (extra.spec); "
                             "compare archives of `adaptslam sweep` runs")
        row = (run["extra"].get("loop_audit") or {}).get("row") or {}
        cov = row.get("coverage") or {}
        out.append(RunPoint(
            sequence=str(spec["sequence"]), mode=str(spec.get("mode", run.get("mode"))),
            constraint=constraint_label(spec.get("constraint")),
            policy=str(spec.get("policy", run.get("policy"))), l_loc=spec.get("l_loc"),
            seed=int(spec["seed"]), device=_metric(rec, METRICS["device"]),
            edge=_metric(rec, METRICS["edge"]), map_end_s=cov.get("last_kf_s"),
            trajectory_s=cov.get("trajectory_s"), wrong_loops=row.get("wrong_loops")))
    return out


def _by_cell(points: Iterable[RunPoint]) -> dict[CellKey, dict[int, RunPoint]]:
    cells: dict[CellKey, dict[int, RunPoint]] = defaultdict(dict)
    for p in points:
        cells[p.cell][p.seed] = p
    return cells


def matched_cells(base: Sequence[RunPoint], ablation: Sequence[RunPoint], seeds: str = "common"
                  ) -> dict[CellKey, tuple[list[RunPoint], list[RunPoint]]]:
    """Cells both archives hold: (base runs, ablation runs), on the seeds both hold unless
    `seeds` is "all". A cell left with no run on either side is dropped."""
    if seeds not in ("common", "all"):
        raise ValueError(f"seeds {seeds!r}: expected common or all")
    b, a = _by_cell(base), _by_cell(ablation)
    out = {}
    for key in sorted(set(b) & set(a), key=str):
        keep = set(b[key]) & set(a[key]) if seeds == "common" else None
        bs = [b[key][s] for s in sorted(b[key]) if keep is None or s in keep]
        ab = [a[key][s] for s in sorted(a[key]) if keep is None or s in keep]
        if bs and ab:
            out[key] = (bs, ab)
    return out


def _vals(runs: Iterable[RunPoint], metric: str) -> list[float]:
    return [v for v in (getattr(r, metric) for r in runs) if v is not None]


def _mean(runs: Sequence[RunPoint], metric: str) -> float | None:
    v = _vals(runs, metric)
    return float(np.mean(v)) if v else None


def cell_rows(cells: dict[CellKey, tuple[list[RunPoint], list[RunPoint]]]
              ) -> list[dict[str, Any]]:
    """One row per cell: N, the means of both metrics on both sides, the edge maps' end
    range and the wrong loops (sums)."""
    rows = []
    for (seq, mode, con, pol, l_loc), (bs, ab) in cells.items():
        row: dict[str, Any] = {"sequence": seq, "mode": mode, "constraint": con,
                               "policy": pol, "l_loc": l_loc, "n_base": len(bs),
                               "n_ablation": len(ab)}
        for side, runs in (("base", bs), ("ablation", ab)):
            for m in METRICS:
                row[f"{m}_{side}"] = _mean(runs, m)
            ends = _vals(runs, "map_end_s")
            row[f"map_end_{side}"] = (min(ends), max(ends)) if ends else None
            row[f"wrong_loops_{side}"] = sum(_vals(runs, "wrong_loops"))
        tr = _vals(bs + ab, "trajectory_s")
        row["trajectory_s"] = max(tr) if tr else None
        rows.append(row)
    return rows


def _reduction(pairs: Iterable[tuple[list[float], list[float]]]
               ) -> tuple[int, dict[str, Any] | None]:
    """(cells with values on both sides, their experiments.claims.estimate as a dict or None)."""
    kept = [p for p in pairs if p[0] and p[1]]
    est: Estimate | None = estimate("reduction", kept)
    return len(kept), None if est is None else asdict(est)


def ablation_effects(cells: dict[CellKey, tuple[list[RunPoint], list[RunPoint]]]
                     ) -> list[dict[str, Any]]:
    """Per (mode, constraint, policy, l_loc) and metric: the ablation's reduction of the ATE
    against the base (positive: the ablation is more accurate), mean over sequences."""
    groups: dict[tuple[str, str, str, Any], list[CellKey]] = defaultdict(list)
    for key in cells:
        groups[key[1:]].append(key)
    out = []
    for (mode, con, pol, l_loc), keys in sorted(groups.items(), key=str):
        for m in METRICS:
            n, est = _reduction((_vals(cells[k][1], m), _vals(cells[k][0], m)) for k in keys)
            out.append({"mode": mode, "constraint": con, "policy": pol, "l_loc": l_loc,
                        "metric": m, "sequences": n, "estimate": est})
    return out


def policy_contrasts(points: Sequence[RunPoint], policy: str, baseline: str,
                     seeds: set[tuple[CellKey, int]] | None = None) -> list[dict[str, Any]]:
    """Inside one archive, per (mode, constraint, l_loc) and metric: the reduction of
    `policy`'s ATE against `baseline`'s, mean over the sequences holding both. `seeds`, if
    given, keeps only those (cell, seed) runs (the ones matched against the other archive)."""
    cells = _by_cell(p for p in points if seeds is None or (p.cell, p.seed) in seeds)
    groups: dict[tuple[str, str, Any], dict[str, dict[str, list[RunPoint]]]] = defaultdict(
        lambda: defaultdict(dict))
    for (seq, mode, con, pol, l_loc), runs in cells.items():
        if pol in (policy, baseline):
            groups[(mode, con, l_loc)][seq][pol] = list(runs.values())
    out = []
    for (mode, con, l_loc), by_seq in sorted(groups.items(), key=str):
        both = [s for s in sorted(by_seq) if policy in by_seq[s] and baseline in by_seq[s]]
        for m in METRICS:
            n, est = _reduction((_vals(by_seq[s][policy], m), _vals(by_seq[s][baseline], m))
                                for s in both)
            out.append({"mode": mode, "constraint": con, "l_loc": l_loc, "metric": m,
                        "policy": policy, "baseline": baseline, "sequences": n,
                        "min_trials": 0 if est is None else est["min_trials"],
                        "estimate": est})
    return out


def compare(base: Sequence[RunPoint], ablation: Sequence[RunPoint], policy: str,
            baseline: str, seeds: str = "common") -> dict[str, Any]:
    """Everything `adaptslam ablation` prints: {cells: cell_rows, effects: ablation_effects,
    contrasts: {base, ablation: policy_contrasts on the matched runs of each side}}."""
    cells = matched_cells(base, ablation, seeds)
    used = [{(r.cell, r.seed) for pair in cells.values() for r in pair[i]} for i in (0, 1)]
    return {"cells": cell_rows(cells), "effects": ablation_effects(cells),
            "contrasts": {side: policy_contrasts(pts, policy, baseline, used[i])
                          for i, (side, pts) in enumerate((("base", base),
                                                           ("ablation", ablation)))}}


def _pct(est: dict[str, Any] | None) -> str:
    if est is None:
        return "–"
    return f"{100 * est['value']:+.1f} % [{100 * est['lo']:+.1f}, {100 * est['hi']:+.1f}]"


def _m(v: float | None) -> str:
    return "–" if v is None else f"{v:.4f}"


def _with_l_loc(name: str, l_loc: Any) -> str:
    return name + (f" l_loc={l_loc}" if l_loc is not None else "")


def _span(v: tuple[float, float] | None) -> str:
    return "–" if v is None else f"{v[0]:.0f}–{v[1]:.0f}"


def markdown(base_name: str, ablation_name: str, rows: list[dict[str, Any]],
             effects: list[dict[str, Any]], contrasts: dict[str, list[dict[str, Any]]]) -> str:
    """The three tables: cells, the ablation's effect per policy, the policy contrasts."""
    L = [f"Base: `{base_name}`; ablation: `{ablation_name}`. RMS ATE [m], means over the "
         "matched trials; edge map ends: the last edge keyframe's time range [s].", "",
         "| sequence | mode | constraint | policy | N base / abl. | device base | device abl. "
         "| edge map base | edge map abl. | map ends base | map ends abl. | trajectory [s] "
         "| wrong loops base / abl. |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pol = _with_l_loc(r["policy"], r["l_loc"])
        tr = "–" if r["trajectory_s"] is None else f"{r['trajectory_s']:.0f}"
        L.append(f"| {r['sequence']} | {r['mode']} | {r['constraint']} | {pol} "
                 f"| {r['n_base']} / {r['n_ablation']} | {_m(r['device_base'])} "
                 f"| {_m(r['device_ablation'])} | {_m(r['edge_base'])} "
                 f"| {_m(r['edge_ablation'])} | {_span(r['map_end_base'])} "
                 f"| {_span(r['map_end_ablation'])} | {tr} "
                 f"| {r['wrong_loops_base']} / {r['wrong_loops_ablation']} |")
    L += ["", "The ablation's effect (reduction of the ATE against the base, mean over "
          "sequences, 95 % bootstrap CI; positive: the ablation is more accurate):", "",
          "| mode | constraint | policy | metric | sequences | reduction [CI] |",
          "|---|---|---|---|---|---|"]
    for e in effects:
        pol = _with_l_loc(e["policy"], e["l_loc"])
        L.append(f"| {e['mode']} | {e['constraint']} | {pol} | {e['metric']} "
                 f"| {e['sequences']} | {_pct(e['estimate'])} |")
    for side, cs in contrasts.items():
        if not cs:
            continue
        c0 = cs[0]
        L += ["", f"{c0['policy']} vs {c0['baseline']} inside the {side} (reduction of "
              f"{c0['policy']}'s ATE, mean over sequences, on the matched trials):", "",
              "| mode | constraint | metric | sequences | min N | reduction [CI] |",
              "|---|---|---|---|---|---|"]
        for c in cs:
            con = _with_l_loc(c["constraint"], c["l_loc"])
            L.append(f"| {c['mode']} | {con} | {c['metric']} | {c['sequences']} "
                     f"| {c['min_trials']} | {_pct(c['estimate'])} |")
    return "\n".join(L)
