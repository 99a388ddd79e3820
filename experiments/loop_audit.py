"""Audit of the edge's loop closing against ground truth: which revisits the uploaded keyframes
offered, which loops the edge accepted, and whether those were true.

A *revisit pair* is two keyframes of the global map more than `gap_s` seconds apart whose
ground-truth body poses are within `radius_m` metres and `angle_deg` degrees of relative
rotation (the cameras are rigid on the body, so the relative rotation angle of the cameras is
the same). A *revisit query* is a keyframe with at least one earlier revisit partner: the
keyframes on which an ideal loop detector could close a loop. An accepted loop is *true* when
its two keyframes satisfy the looser `true_radius_m` / `true_angle_deg` (a loop may link views
some way apart that still overlap). Times are sequence seconds; poses world ← body (TUM).
When the run recorded each loop's relative pose (summary `global_map.loop_T_b`, body frame),
a loop is also judged by that pose: *wrong* when it is off the ground truth's by more than
`wrong_m` metres or `wrong_deg` degrees, whatever the distance of its keyframes (what pulls a
map apart; experiments.loop_replay uses the same thresholds, in the camera frame).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, associate, quat_to_rot
from evaluation.metrics import uplink_counters


@dataclass(frozen=True)
class AuditParams:
    """Thresholds (seconds, metres, degrees)."""

    gap_s: float = 10.0
    radius_m: float = 1.0
    angle_deg: float = 30.0
    true_radius_m: float = 2.0
    true_angle_deg: float = 45.0
    max_dt_s: float = 0.02
    wrong_m: float = 0.3
    wrong_deg: float = 5.0


def _gt_at(gt: PoseArrays, t_s: np.ndarray, max_dt_s: float) -> tuple[np.ndarray, np.ndarray,
                                                                      np.ndarray]:
    """(index into t_s that matched, p (m,3), R (m,3,3)) of the ground truth at t_s."""
    i_t, i_g = associate(np.asarray(t_s, np.float64), gt.t_s, max_dt_s)
    return i_t, gt.p[i_g], quat_to_rot(gt.q_wxyz[i_g])


def _rel_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Rotation angle of Raᵀ Rb, degrees; broadcasts over leading axes."""
    tr = np.einsum("...ji,...ji->...", Ra, Rb)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def audit_loops(gt: PoseArrays, kf_t_s: Sequence[float], loops_t_s: Sequence[Sequence[float]],
                params: AuditParams | None = None,
                loops_T_b: Sequence[Sequence[float]] | None = None) -> dict[str, Any]:
    """Revisit opportunities among the keyframes at `kf_t_s` and the truth of the loops
    `loops_t_s` ([[t_a, t_b]]): {keyframes, revisit_pairs, revisit_queries, loops, true_loops,
    false_loops, queries_closed, recall (queries_closed / revisit_queries, None if 0),
    precision (true / loops, None if 0)}; with `loops_T_b` (each loop's T_a_b, body frame,
    16 floats) also wrong_loops and worst_loop_err_m / _deg (module doc; None without)."""
    p = params or AuditParams()
    t = np.sort(np.asarray(kf_t_s, np.float64))
    it, P, R = _gt_at(gt, t, p.max_dt_s)
    t = t[it]
    n = t.size
    dist = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2) if n else np.zeros((0, 0))
    ang = _rel_angle_deg(R[:, None], R[None, :]) if n else np.zeros((0, 0))
    dt = t[:, None] - t[None, :]                     # query (row) later than partner (column)
    revisit = (dt > p.gap_s) & (dist < p.radius_m) & (ang < p.angle_deg)
    queries = np.flatnonzero(revisit.any(axis=1))
    n_true, closed = 0, set()
    for ta, tb in loops_t_s if n else ():
        # the keyframes nearest the loop's times (the map file's stamps are rounded text)
        ia, ib = int(np.argmin(np.abs(t - ta))), int(np.argmin(np.abs(t - tb)))
        if dist[ia, ib] < p.true_radius_m and ang[ia, ib] < p.true_angle_deg:
            n_true += 1
        closed.add(max(ia, ib, key=lambda i: t[i]))
    q_closed = len(closed & set(queries.tolist()))
    n_loops = len(loops_t_s)
    by_pose = _pose_judgement(gt, loops_t_s, loops_T_b, p)
    return {**by_pose, "keyframes": int(n), "revisit_pairs": int(revisit.sum()),
            "revisit_queries": int(queries.size), "loops": int(n_loops),
            "true_loops": int(n_true), "false_loops": int(n_loops - n_true),
            "queries_closed": int(q_closed),
            "recall": q_closed / queries.size if queries.size else None,
            "precision": n_true / n_loops if n_loops else None}


def _pose_judgement(gt: PoseArrays, loops_t_s: Sequence[Sequence[float]],
                    loops_T_b: Sequence[Sequence[float]] | None, p: AuditParams
                    ) -> dict[str, Any]:
    """{wrong_loops, worst_loop_err_m, worst_loop_err_deg}: loops judged by relative pose
    against ground truth (None each without poses or with a count that does not match)."""
    from experiments.loop_replay import pose_delta

    none = {"wrong_loops": None, "worst_loop_err_m": None, "worst_loop_err_deg": None}
    if loops_T_b is None or len(loops_T_b) != len(loops_t_s):
        return none
    if not loops_t_s:
        return {"wrong_loops": 0, "worst_loop_err_m": None, "worst_loop_err_deg": None}
    ts = np.asarray(loops_t_s, np.float64).reshape(-1)
    i_t, P, R = _gt_at(gt, ts, p.max_dt_s)
    T_w = {int(i): (R[k], P[k]) for k, i in enumerate(i_t.tolist())}
    wrong, worst_m, worst_deg = 0, 0.0, 0.0
    for n, T_flat in enumerate(loops_T_b):
        a, b = T_w.get(2 * n), T_w.get(2 * n + 1)
        if a is None or b is None:
            continue
        T_gt = np.eye(4)
        T_gt[:3, :3], T_gt[:3, 3] = a[0].T @ b[0], a[0].T @ (b[1] - a[1])
        err_m, err_deg = pose_delta(T_gt, np.asarray(T_flat, np.float64).reshape(4, 4))
        wrong += err_m > p.wrong_m or err_deg > p.wrong_deg
        worst_m, worst_deg = max(worst_m, err_m), max(worst_deg, err_deg)
    return {"wrong_loops": int(wrong), "worst_loop_err_m": worst_m,
            "worst_loop_err_deg": worst_deg}


def audit_run(run_dir: Any, groundtruth: Any, params: AuditParams | None = None
              ) -> dict[str, Any]:
    """audit_loops on a run's device output: global_map.txt (the edge's keyframes) and
    summary.json's global_map.loop_t_s. ValueError naming the file when either is missing."""
    import json
    from pathlib import Path

    from evaluation.ate import as_pose_arrays, read_tum
    from experiments.global_map_eval import GLOBAL_MAP_FILE

    d = Path(run_dir)
    s_path, m_path = d / "summary.json", d / GLOBAL_MAP_FILE
    if not m_path.is_file():
        raise ValueError(f"{m_path}: no global map (a run with an edge writes it)")
    gm = json.loads(s_path.read_text(encoding="utf-8")).get("global_map", {}) \
        if s_path.is_file() else {}
    if "loop_t_s" not in gm:
        raise ValueError(f"{s_path}: global_map.loop_t_s missing (run made before the audit "
                         "fields; rerun it)")
    kf = read_tum(m_path)
    out = audit_loops(as_pose_arrays(groundtruth), kf.t_s, gm["loop_t_s"], params,
                      gm.get("loop_T_b"))
    out["loop_stats"] = gm.get("loop_stats", {})
    traj = d / "trajectory.txt"
    if traj.is_file() and len(kf):
        out["coverage"] = upload_coverage(read_tum(traj).t_s, kf.t_s)
    return out


def upload_coverage(frame_t_s: Sequence[float], kf_t_s: Sequence[float],
                    far_s: float = 5.0) -> dict[str, float]:
    """How the edge's keyframes cover the device trajectory (seconds from its first frame):
    {trajectory_s, first_kf_s, last_kf_s, gap_p50_s, gap_max_s, far_frames (fraction of
    frames more than far_s from every edge keyframe)}."""
    ft = np.asarray(frame_t_s, np.float64)
    kt = np.sort(np.asarray(kf_t_s, np.float64))
    t0 = ft.min()
    gaps = np.diff(kt) if kt.size > 1 else np.zeros(1)
    pos = np.clip(np.searchsorted(kt, ft), 1, max(kt.size - 1, 1))
    near = np.minimum(np.abs(ft - kt[pos - 1]), np.abs(ft - kt[np.minimum(pos, kt.size - 1)]))
    return {"trajectory_s": float(ft.max() - t0), "first_kf_s": float(kt[0] - t0),
            "last_kf_s": float(kt[-1] - t0), "gap_p50_s": float(np.median(gaps)),
            "gap_max_s": float(gaps.max()), "far_frames": float(np.mean(near > far_s))}


def run_row(run_dir: Any, groundtruth: Any, params: AuditParams | None = None
            ) -> dict[str, Any]:
    """audit_run plus the run's own figures from summary.json, for one table row: policy and
    upload_policy, trace, device and edge-map RMS ATE (m), frames and frames dropped, keyframes
    made, keyframes acked by the edge, resends. A missing figure is None."""
    import json
    from pathlib import Path

    d = Path(run_dir)
    out = audit_run(d, groundtruth, params)
    s = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    link = uplink_counters(s)
    gm = s.get("global_map") or {}
    trace = (s.get("link") or {}).get("up_trace")
    stack = d.parent / "stack.json"          # a compose run's stack record names its trace
    if trace is None and stack.is_file():
        trace = json.loads(stack.read_text(encoding="utf-8")).get("trace")
    out.update(
        run=d.parent.name if d.name == "device" else d.name, policy=s.get("policy"),
        upload_policy=s.get("upload_policy"), trace=trace,
        device_ate_m=(s.get("ate") or {}).get("rmse_m"),
        edge_map_ate_m=(gm.get("ate") or {}).get("rmse_m"), frames=s.get("frames"),
        dropped=s.get("dropped"), made_keyframes=s.get("keyframes"),
        acked=link.get("uploaded"), resent=link.get("resent"))
    return out


def _fmt(x: Any, spec: str = "") -> str:
    return "–" if x is None else format(x, spec)


def _trace_name(trace: Any) -> Any:
    """A trace path's file stem (const-80mbps), a trace name (foot3) as it is."""
    return trace.rsplit("/", 1)[-1].removesuffix(".csv") if isinstance(trace, str) else trace


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """One Markdown row per run_row: what ran, its ATEs, what reached the edge and how the
    edge's keyframes cover the run (span, frames > 5 s from every edge keyframe), loops."""
    head = ("| run | trace | policy (upload) | device ATE [m] | edge-map ATE [m] | dropped | "
            "keyframes | acked by edge | resent | edge kf span [s] | frames > 5 s | "
            "revisit queries | loops (true; wrong by pose) |")
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for r in rows:
        c = r.get("coverage") or {}
        made, acked = r.get("made_keyframes"), r.get("acked")
        share = f" ({100 * acked / made:.0f} %)" if made and acked is not None else ""
        span = (f"{c['first_kf_s']:.0f}–{c['last_kf_s']:.0f} of {c['trajectory_s']:.0f}"
                if c else "–")
        lines.append(
            f"| {r['run']} | {_fmt(_trace_name(r.get('trace')))} | {_fmt(r.get('policy'))} "
            f"({_fmt(r.get('upload_policy'))}) | {_fmt(r.get('device_ate_m'), '.3f')} | "
            f"{_fmt(r.get('edge_map_ate_m'), '.3f')} | {_fmt(r.get('dropped'))} | "
            f"{_fmt(made)} | {_fmt(acked)}{share} | {_fmt(r.get('resent'))} | {span} | "
            + (f"{100 * c['far_frames']:.0f} %" if c else "–")
            + f" | {r['revisit_queries']} | {r['loops']} ({r['true_loops']}"
            + ("" if r.get("wrong_loops") is None else f"; {r['wrong_loops']} wrong")
            + ") |")
    return "\n".join(lines)


AUDIT_KEY = "loop_audit"      # extra_json key of a stored audit: {"params": {...}, "row": run_row}


def _plain(x: Any) -> Any:
    """`x` with numpy scalars/arrays made JSON-native (for extra_json)."""
    import json

    return json.loads(json.dumps(x, default=lambda v: v.tolist() if hasattr(v, "tolist")
                                 else str(v)))


def folder_audit(src: str | None, sequence: str, cache: dict[str, Any],
                 params: AuditParams | None = None,
                 groundtruth: Callable[[str], Any] | None = None) -> dict[str, Any] | None:
    """run_row of the run folder `src`, or None when there is no folder or it holds no edge map
    (global_map.txt). `cache` keeps loaded ground truths by sequence; `groundtruth(sequence)`
    loads one (default sequences.load_groundtruth). ValueError/OSError/KeyError when a file of
    the folder is malformed or missing."""
    from pathlib import Path

    if not src or not (Path(src) / "global_map.txt").is_file():
        return None
    if sequence not in cache:
        if groundtruth is None:
            from sequences import load_groundtruth as groundtruth
        cache[sequence] = groundtruth(sequence)
    return run_row(src, cache[sequence], params)


def store_run_audits(store: Any, params: AuditParams | None = None,
                     groundtruth: Callable[[str], Any] | None = None) -> tuple[int, int]:
    """Compute and store (extra_json AUDIT_KEY) the run_row of every complete sweep run whose
    device folder still holds its edge map and whose row has no audit yet, so that reports
    built from the results archive alone (another machine) keep the per-run loop audit.
    `groundtruth(sequence)` loads a sequence's ground truth (default sequences.load_groundtruth).
    Returns (stored, not auditable: folder present but a file malformed or missing)."""
    from dataclasses import asdict

    p = params or AuditParams()
    gts: dict[str, Any] = {}
    stored = bad = 0
    for r in store.runs(status="complete"):
        ex = r["extra"]
        if AUDIT_KEY in ex:
            continue
        seq = (ex.get("spec") or {}).get("sequence") or r["sequence"]
        try:
            row = folder_audit(ex.get("source_dir"), seq, gts, p, groundtruth)
        except (ValueError, OSError, KeyError):
            bad += 1
            continue
        if row is None:
            continue
        store.update_extra(r["run_id"], {AUDIT_KEY: {"params": asdict(p), "row": _plain(row)}})
        stored += 1
    return stored, bad
