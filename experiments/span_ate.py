"""Global-map ATE of two upload policies over the time span both edge maps cover.

Fig. 4's metric is the RMS ATE of each policy's edge map (global_map.txt: the keyframes the
edge holds, after its optimisation). Two maps of one run pair need not cover the same part of
the trajectory: on a budget, AdaptSLAM's connected greedy (Problem 2) fills the early part of
the run and its edge map can stop half-way, while ORBBuf's spreads over the whole run. A map
covering less of the run has less drift to correct, so its ATE is not comparable like for like.

This module compares a pair on their **common span** [max(first keyframe), min(last
keyframe)] (seconds of the sequence): each map's keyframes inside it are aligned to ground
truth again (evaluation.ate, SE(3); Sim(3) for monocular modes) and their RMS ATE computed.
Pairs are runs of one sweep, code revision, sequence, mode, constraint and seed that differ
only in the upload policy.

`common_span`, `span_ate` and `pair_rows` are pure (poses in, numbers out); `load_run` and
`run_pairs` read sweep run folders (spec.yaml + device/global_map.txt).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, as_pose_arrays, ate_rmse
from experiments.global_map_eval import GLOBAL_MAP_FILE, align_for

MIN_POSES = 3            # Umeyama needs three positions
GROUP_FIELDS = ("sweep", "rev", "sequence", "mode", "constraint", "seed")
WHICH = ("full", "common", "device")   # edge map, edge map on the common span, device


class SpanError(ValueError):
    """A run folder that cannot be compared: the message names the folder and the file."""


@dataclass(frozen=True)
class EdgeMapRun:
    """One run's edge map and what identifies its pair: `group` = GROUP_FIELDS values."""

    run_dir: Path
    policy: str
    group: tuple[Any, ...]
    poses: PoseArrays
    device_ate_m: float = float("nan")    # RMS ATE of the device trajectory (summary.json)


def common_span(a: PoseArrays, b: PoseArrays) -> tuple[float, float]:
    """(t0, t1) seconds both trajectories cover: [max of first times, min of last times].
    t1 < t0 when they do not overlap."""
    if len(a) == 0 or len(b) == 0:
        raise ValueError("common_span: an empty trajectory")
    return max(float(a.t_s.min()), float(b.t_s.min())), min(float(a.t_s.max()),
                                                            float(b.t_s.max()))


def within(traj: PoseArrays, t0: float, t1: float) -> PoseArrays:
    """The poses of `traj` with t0 <= t_s <= t1."""
    return traj.subset(np.flatnonzero((traj.t_s >= t0) & (traj.t_s <= t1)))


def span_ate(groundtruth: Any, traj: PoseArrays, t0: float, t1: float,
             align: str = "se3") -> dict[str, float]:
    """RMS ATE [m] of the poses of `traj` inside [t0, t1], aligned on those poses only:
    {rmse_m, n}. rmse_m is NaN when fewer than MIN_POSES poses are inside or match."""
    sub = within(traj, t0, t1)
    if len(sub) < MIN_POSES:
        return {"rmse_m": float("nan"), "n": len(sub)}
    try:
        a = ate_rmse(groundtruth, sub, align=align)  # type: ignore[arg-type]
    except ValueError:
        return {"rmse_m": float("nan"), "n": 0}
    if a["n_matched"] < MIN_POSES:
        return {"rmse_m": float("nan"), "n": int(a["n_matched"])}
    return {"rmse_m": float(a["rmse_m"]), "n": int(a["n_matched"])}


def pair_row(groundtruth: Any, a: PoseArrays, b: PoseArrays, align: str = "se3"
             ) -> dict[str, float]:
    """Both maps' ATE over their own keyframes (`full`) and over the common span (`common`),
    their spans and the common span [s from the ground truth's first pose]: keys a_full,
    b_full, a_common, b_common, n_a, n_b, a_t0, a_t1, b_t0, b_t1, t0, t1."""
    t0, t1 = common_span(a, b)
    origin = float(as_pose_arrays(groundtruth).t_s[0])
    row: dict[str, float] = {"t0": t0 - origin, "t1": t1 - origin}
    for name, traj in (("a", a), ("b", b)):
        full = span_ate(groundtruth, traj, -np.inf, np.inf, align)
        common = span_ate(groundtruth, traj, t0, t1, align)
        row.update({f"{name}_full": full["rmse_m"], f"{name}_common": common["rmse_m"],
                    f"n_{name}": common["n"], f"{name}_t0": float(traj.t_s.min()) - origin,
                    f"{name}_t1": float(traj.t_s.max()) - origin})
    return row


def pair_rows(runs: Iterable[EdgeMapRun], policy: str, baseline: str,
              groundtruth: Any) -> list[dict[str, Any]]:
    """One pair_row per group that has a run of both `policy` (a) and `baseline` (b), with the
    group's fields. `groundtruth(sequence)` gives a sequence's ground truth (cached here)."""
    by_group: dict[tuple[Any, ...], dict[str, EdgeMapRun]] = defaultdict(dict)
    for r in runs:
        by_group[r.group][r.policy] = r
    gts: dict[str, Any] = {}
    rows = []
    for g, pols in sorted(by_group.items(), key=lambda kv: tuple(map(str, kv[0]))):
        if policy not in pols or baseline not in pols:
            continue
        fields = dict(zip(GROUP_FIELDS, g, strict=True))
        seq = str(fields["sequence"])
        if seq not in gts:
            gts[seq] = as_pose_arrays(groundtruth(seq))
        align = align_for(str(fields["mode"]))
        rows.append({**fields, "a_run": pols[policy].run_dir.name,
                     "b_run": pols[baseline].run_dir.name,
                     "a_device": pols[policy].device_ate_m,
                     "b_device": pols[baseline].device_ate_m,
                     **pair_row(gts[seq], pols[policy].poses, pols[baseline].poses, align)})
    return rows


def cells(rows: Sequence[dict[str, Any]], which: str
          ) -> dict[tuple[Any, ...], tuple[list[float], list[float]]]:
    """Per (sweep, rev, sequence, mode, constraint): (policy values, baseline values) of
    `which` ("full", "common" or "device"), pairs with a NaN left out; for
    experiments.claims.estimate."""
    out: dict[tuple[Any, ...], tuple[list[float], list[float]]] = {}
    for r in rows:
        key = tuple(r[f] for f in GROUP_FIELDS[:-1])
        a, b = out.setdefault(key, ([], []))
        if np.isfinite(r[f"a_{which}"]) and np.isfinite(r[f"b_{which}"]):
            a.append(float(r[f"a_{which}"]))
            b.append(float(r[f"b_{which}"]))
    return out


def load_run(run_dir: Path) -> EdgeMapRun:
    """A sweep run folder's edge map and pair key (spec.yaml, device/global_map.txt or
    global_map.txt). SpanError naming the file when one is missing or malformed."""
    import yaml

    from evaluation.ate import read_tum

    spec_p = run_dir / "spec.yaml"
    if not spec_p.is_file():
        raise SpanError(f"{spec_p}: missing (not a sweep run folder)")
    try:
        spec = yaml.safe_load(spec_p.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        raise SpanError(f"{spec_p}: not YAML ({e})") from None
    missing = [k for k in ("sequence", "mode", "seed") if not isinstance(spec, dict)
               or spec.get(k) is None]
    if missing:
        raise SpanError(f"{spec_p}: needs {', '.join(missing)}")
    policy = spec.get("upload_policy") or spec.get("policy")
    if not policy:
        raise SpanError(f"{spec_p}: needs upload_policy or policy")
    gm = next((p for p in (run_dir / "device" / GLOBAL_MAP_FILE, run_dir / GLOBAL_MAP_FILE)
               if p.is_file()), None)
    if gm is None:
        raise SpanError(f"{run_dir}: no {GLOBAL_MAP_FILE} (a run without an edge, or still "
                        "running)")
    try:
        poses = read_tum(gm)
    except (ValueError, OSError) as e:
        raise SpanError(f"{gm}: {e}") from None
    if len(poses) < MIN_POSES:
        raise SpanError(f"{gm}: {len(poses)} keyframes (needs {MIN_POSES})")
    c = spec.get("constraint") or {}
    constraint = f"{c.get('kind')}={c.get('trace') or c.get('value')}" if c else "-"
    rev = run_dir.name.rsplit("-", 1)[1] if "-" in run_dir.name else ""
    group = (spec.get("sweep") or "", rev, spec["sequence"], spec["mode"], constraint,
             int(spec["seed"]))
    return EdgeMapRun(run_dir, str(policy), group, poses, _device_ate(gm.parent))


def _device_ate(device_dir: Path) -> float:
    """summary.json's device RMS ATE [m] beside the edge map, NaN when absent or unreadable."""
    import json

    try:
        s = json.loads((device_dir / "summary.json").read_text(encoding="utf-8"))
        return float(s["ate"]["rmse_m"])
    except (OSError, ValueError, KeyError, TypeError):
        return float("nan")


def run_pairs(run_dirs: Iterable[Path]) -> tuple[list[EdgeMapRun], list[str]]:
    """The comparable runs among `run_dirs` and a message per folder left out (SpanError)."""
    runs, skipped = [], []
    for d in run_dirs:
        try:
            runs.append(load_run(Path(d)))
        except SpanError as e:
            skipped.append(str(e))
    return runs, skipped


def paper_claim(sweep: str, mode: str, policy: str, baseline: str) -> Any:
    """The paper's global-map claim (experiments.claims) for this sweep's figure, mode and
    pair, or None. An ablation/calibration sweep `figN-...` is judged by figN's claim."""
    from experiments.claims import CLAIMS, GLOBAL_MAP_METRIC

    fig = sweep.split("-", 1)[0]
    for c in CLAIMS:
        if (c.sweep == fig and c.metric == GLOBAL_MAP_METRIC and c.kind == "reduction"
                and c.policy == policy and c.baseline == baseline
                and dict(c.where).get("mode", mode) == mode):
            return c
    return None


def _sweep_sequences(sweep: str) -> tuple[str, ...]:
    """The sequences of a named sweep (experiments.sweeps), () for an unknown name: a claim
    gets a verdict only with all of them, as in the report."""
    from experiments.sweeps import SWEEPS

    s = SWEEPS.get(sweep)
    return tuple(s.sequences) if s is not None else ()


def summary(rows: Sequence[dict[str, Any]], policy: str, baseline: str
            ) -> list[dict[str, Any]]:
    """Per (sweep, rev, mode, constraint): the reduction of `policy`'s ATE against
    `baseline`'s over the sequences (experiments.claims.estimate, mean of per-sequence
    1 − mean_a / mean_b with a bootstrap CI) on the full maps and on the common spans, and the
    paper claim's verdict for each where there is one (insufficient data unless every
    sequence of the sweep is in)."""
    from experiments.claims import estimate, verdict

    out = []
    groups: dict[tuple[Any, ...], dict[str, dict[Any, Any]]] = defaultdict(dict)
    for which in WHICH:
        for key, ab in cells(rows, which).items():
            sweep, rev, seq, mode, constraint = key
            groups[(sweep, rev, mode, constraint)].setdefault(which, {})[seq] = ab
    for (sweep, rev, mode, constraint), by in sorted(groups.items()):
        claim = paper_claim(str(sweep), str(mode), policy, baseline)
        row: dict[str, Any] = {"sweep": sweep, "rev": rev, "mode": mode,
                               "constraint": constraint,
                               "paper": claim.paper if claim else None}
        want = _sweep_sequences(str(sweep))
        for which in WHICH:
            have = sorted(by.get(which, {}))
            est = estimate("reduction", [by[which][s] for s in have])
            row[which] = est
            if claim is None or which == "device":    # the claim is on the edge map
                row[f"{which}_verdict"] = "–"
            elif want and len(set(want) & set(have)) < len(want):
                row[f"{which}_verdict"] = (f"insufficient data ({len(set(want) & set(have))} "
                                           f"of {len(want)} sequences)")
            else:
                row[f"{which}_verdict"] = verdict("reduction", claim.paper, est)
        out.append(row)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:+.1f} %" if np.isfinite(x) else "–"


def markdown(rows: Sequence[dict[str, Any]], policy: str, baseline: str) -> str:
    """Two tables: the pairs' means per cell, then the claim on full maps, on common spans
    and on the device trajectories."""
    lines = [f"Pairs {policy} (a) / {baseline} (b), means over the pairs: edge-map RMS ATE [m] "
             "over each map's own keyframes (full) and over the span both maps cover (common), "
             "device-trajectory RMS ATE [m]; spans in s from the start of the ground truth.", "",
             "| sweep @rev | sequence | mode | constraint | pairs | a full | b full | a common "
             "| b common | a device | b device | a span | b span | common span |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by_cell: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_cell[tuple(r[f] for f in GROUP_FIELDS[:-1])].append(r)

    def m(rs: list[dict[str, Any]], k: str) -> float:
        v = np.array([r[k] for r in rs], np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    for (sweep, rev, seq, mode, cons), rs in sorted(by_cell.items(),
                                                     key=lambda kv: tuple(map(str, kv[0]))):
        span = {n: f"{m(rs, n + '_t0'):.0f}–{m(rs, n + '_t1'):.0f}"
                for n in ("a", "b")}
        lines.append(
            f"| {sweep} @{rev[:7]} | {seq} | {mode} | {cons} | {len(rs)} | {m(rs, 'a_full'):.4f} "
            f"| {m(rs, 'b_full'):.4f} | {m(rs, 'a_common'):.4f} | {m(rs, 'b_common'):.4f} "
            f"| {m(rs, 'a_device'):.4f} | {m(rs, 'b_device'):.4f} | {span['a']} | {span['b']} "
            f"| {m(rs, 't0'):.0f}–{m(rs, 't1'):.0f} |")
    lines += ["", f"Reduction of {policy}'s ATE against {baseline}'s, mean over sequences "
              "(95 % bootstrap CI; verdict by the report's rule):", "",
              "| sweep @rev | mode | constraint | paper | full maps | verdict | common span "
              "| verdict | device trajectories |", "|---|---|---|---|---|---|---|---|---|"]
    for s in summary(rows, policy, baseline):
        cols = []
        for which in WHICH:
            e = s[which]
            cols.append("–" if e is None else f"{_pct(e.value)} [{_pct(e.lo)}, {_pct(e.hi)}] "
                        f"({e.cells} seq., N ≥ {e.min_trials})")
        paper = "–" if s["paper"] is None else _pct(s["paper"])
        lines.append(f"| {s['sweep']} @{str(s['rev'])[:7]} | {s['mode']} | {s['constraint']} "
                     f"| {paper} | {cols[0]} | {s['full_verdict']} | {cols[1]} "
                     f"| {s['common_verdict']} | {cols[2]} |")
    return "\n".join(lines)
