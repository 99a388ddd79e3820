"""Run evaluation and reports: one run folder → metrics, store rows, report.md, PNGs, run.rrd;
many stored runs → a comparison table (rich + Markdown), ATE box plots, Table I bars.

A run folder (a device's out dir) holds trajectory.txt (TUM, body frame, seconds),
summary.json (sequence, policy, mode, trace, scale, seed, config, status, ...) and optionally
telemetry.jsonl (see evaluation.metrics.read_jsonl). The collector passes its in-memory
telemetry instead of telemetry.jsonl.
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adaptslam.paths import DataNotFoundError, atomic_write_text
from evaluation import metrics as mt
from evaluation import plots
from evaluation.ate import PoseArrays, ate_errors, ate_rmse, read_tum, rot_to_quat, rpe

log = logging.getLogger(__name__)
META_KEYS: tuple[str, ...] = ("sequence", "policy", "mode", "trace", "scale", "seed")


@dataclass
class RunInputs:
    """What a run left behind."""

    run_dir: Path
    summary: dict[str, Any] = field(default_factory=dict)
    estimate: PoseArrays | None = None
    records: list[Any] = field(default_factory=list)
    malformed: mt.MalformedLog = field(default_factory=mt.MalformedLog)


def estimate_from_records(records: list[Any]) -> PoseArrays | None:
    """The tracked device poses of "pose" telemetry as a trajectory (world <- body)."""
    rows = []
    for r in mt.of_kind(records, "pose", role="device"):
        p = r.payload
        if not p.get("tracked", False):
            continue
        try:
            T = np.asarray(p["T_w_b"], np.float64).reshape(4, 4)
            rows.append((float(p.get("t_s", r.seq_time_s)), T))
        except (KeyError, TypeError, ValueError):
            continue
    if len(rows) < 3:
        return None
    rows.sort(key=lambda x: x[0])
    Ts = np.stack([T for _, T in rows])
    return PoseArrays(np.array([t for t, _ in rows]), Ts[:, :3, 3].copy(),
                      rot_to_quat(Ts[:, :3, :3]))


def run_meta(summary: dict[str, Any], records: list[Any]) -> dict[str, Any]:
    """Run metadata from summary.json, completed from the "run" start telemetry / config."""
    meta: dict[str, Any] = {}
    for r in mt.of_kind(records, "run"):
        if r.payload.get("event") == "start":
            meta.update({k: r.payload[k] for k in (*META_KEYS, "config") if k in r.payload})
    meta.update({k: v for k, v in summary.items() if v is not None})
    cfg = meta.get("config") if isinstance(meta.get("config"), dict) else {}
    run_cfg = cfg.get("run", {}) if isinstance(cfg.get("run"), dict) else {}
    link_cfg = cfg.get("link", {}) if isinstance(cfg.get("link"), dict) else {}
    for k in ("sequence", "policy", "mode", "seed"):
        meta.setdefault(k, run_cfg.get(k))
    meta.setdefault("trace", link_cfg.get("up_trace"))
    meta.setdefault("scale", link_cfg.get("time_scale"))
    return meta


def load_run_dir(run_dir: Path, records: list[Any] | None = None) -> RunInputs:
    """Read a device out dir. Missing trajectory.txt is fine when pose telemetry exists."""
    run_dir = Path(run_dir)
    inp = RunInputs(run_dir)
    sp = run_dir / "summary.json"
    if sp.is_file():
        try:
            inp.summary = json.loads(sp.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{sp}:{e.lineno}: invalid JSON: {e.msg}") from None
        if not isinstance(inp.summary, dict):
            raise ValueError(f"{sp}: expected a JSON object")
    if records is not None:
        inp.records = list(records)
    elif (run_dir / "telemetry.jsonl").is_file():
        inp.records = mt.read_jsonl(run_dir / "telemetry.jsonl", inp.malformed)
    tp = run_dir / "trajectory.txt"
    inp.estimate = read_tum(tp) if tp.is_file() else estimate_from_records(inp.records)
    if inp.estimate is None and not inp.records and not inp.summary:
        raise FileNotFoundError(f"{run_dir}: no trajectory.txt, summary.json or telemetry")
    return inp


def _find_gt(meta: dict[str, Any], summary: dict[str, Any]) -> PoseArrays | None:
    from evaluation.groundtruth import load_groundtruth

    for cand in (summary.get("groundtruth"), meta.get("sequence")):
        if cand:
            try:
                return load_groundtruth(cand)
            except (DataNotFoundError, ValueError) as e:
                log.warning("no ground truth from %r: %s", cand, e)
    return None


def write_run_report(run_dir: Path, *, out_dir: Path | None = None, db: Path | None = None,
                     records: list[Any] | None = None, gt: PoseArrays | None = None,
                     run_id: str | None = None, rrd: bool = True,
                     malformed: mt.MalformedLog | None = None,
                     extra_meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate one run: ATE/RPE, telemetry metrics, store rows (if `db`), report.md + PNGs and
    run.rrd in `out_dir` (default `run_dir`). `extra_meta` overrides the run metadata; keys
    beyond the run columns are stored in the run's extra_json. Returns {run_id, metrics,
    files, status, seconds, notes}."""
    t0 = time.perf_counter()
    inp = load_run_dir(run_dir, records)
    if malformed is not None:
        inp.malformed.count += malformed.count
        for k, v in malformed.by_reason.items():
            inp.malformed.by_reason[k] = inp.malformed.by_reason.get(k, 0) + v
    out = Path(out_dir) if out_dir is not None else Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = run_meta(inp.summary, inp.records)
    meta.update(extra_meta or {})
    gt = gt if gt is not None else _find_gt(meta, inp.summary)
    align = "sim3" if str(meta.get("mode", "")).startswith("mono") else "se3"
    files: dict[str, str] = {}
    ate: dict[str, Any] | None = None
    rpe_res: dict[str, Any] | None = None
    notes: list[str] = []
    if inp.estimate is not None and gt is not None:
        try:
            ate = ate_rmse(gt, inp.estimate, align=align)
            t_m, err, info = ate_errors(gt, inp.estimate, align=align)
            files["trajectory"] = str(plots.plot_trajectory(
                out / "trajectory.png", info["p_gt"], info["p_est_aligned"],
                f"{meta.get('sequence')} {meta.get('policy')} {meta.get('mode')}"))
            files["ate_over_time"] = str(plots.plot_ate_over_time(
                out / "ate_over_time.png", t_m, err, ate["rmse_m"]))
            try:
                rpe_res = rpe(gt, inp.estimate, delta=1.0, unit="m", align=align)
            except ValueError as e:
                notes.append(f"RPE not computed: {e}")
        except ValueError as e:
            notes.append(f"ATE not computed: {e}")
    else:
        notes.append("ATE not computed: " + ("no estimate" if inp.estimate is None
                                             else "no ground truth found"))
    values = mt.run_metrics(inp.records, ate)
    values.update(global_map_metrics(Path(run_dir), gt, align, notes))
    if rpe_res:
        values["rpe_1m_rmse"] = (rpe_res["rmse_m"], "m")
    if inp.estimate is not None:
        values["poses_estimated"] = (len(inp.estimate), "poses")
    values["telemetry_records"] = (len(inp.records), "")
    values["telemetry_malformed"] = (inp.malformed.count, "")
    lat = mt.latency_by_stage(inp.records)
    if not lat:                       # no telemetry: the device summary's percentiles
        lat = summary_latency(inp.summary)
        for stage, st in lat.items():
            for k, v in st.items():
                values[f"latency.{stage}.{k}"] = (v, "" if k == "n" else "ms")
        if lat:
            notes.append("latency from summary.json (no telemetry)")
    if any(st.get("n") for st in lat.values()):
        files["latency"] = str(plots.plot_latency_stages(out / "latency.png", lat))
    link = _link_series(inp.records)
    if any(len(t) for t, _ in link.values()):
        files["link"] = str(plots.plot_link(out / "link.png", link))
    status = _status(meta, inp)
    if db is not None:
        from evaluation.store import ResultsStore

        with ResultsStore(db) as st:
            store_meta = {k: meta.get(k) for k in (*META_KEYS, "config")}
            store_meta["seed"] = _int_or_none(store_meta.get("seed"))
            store_meta.update({k: v for k, v in (extra_meta or {}).items()
                               if k not in store_meta and k != "run_id"})   # → extra_json
            store_meta.update(run_id=run_id or meta.get("run_id"), status=status,
                              run_dir=str(out), source_dir=str(run_dir))
            run_id = st.add_run(store_meta)
            st.add_metrics(run_id, values)
    if rrd:
        files["rrd"] = str(write_rrd(out / "run.rrd", inp, gt))
    md = _run_markdown(run_id, meta, status, values, lat, ate, files, notes, inp.malformed)
    atomic_write_text(out / "report.md", md)
    files["report"] = str(out / "report.md")
    metrics_json = {k: {"value": v, "unit": u} for k, (v, u) in values.items()}
    atomic_write_text(out / "metrics.json", json.dumps(metrics_json, indent=1, default=float))
    return {"run_id": run_id, "metrics": values, "files": files, "status": status,
            "seconds": time.perf_counter() - t0, "notes": notes}


GLOBAL_MAP_FILE = "global_map.txt"


def global_map_metrics(run_dir: Path, gt: PoseArrays | None, align: str, notes: list[str]
                       ) -> dict[str, tuple[float | None, str]]:
    """Metrics of the edge's global map (run_dir/global_map.txt: TUM, body frame, one pose per
    keyframe on the edge; experiments.global_map_eval): global_map_keyframes and, with ground
    truth, global_map_ate_rmse / _mean / _max / _n_matched — the same ate_rmse (association,
    alignment) as the device ATE. Empty without the file; a failure becomes a note."""
    path = Path(run_dir) / GLOBAL_MAP_FILE
    if not path.is_file():
        return {}
    rows = [ln for ln in path.read_text(encoding="utf-8").splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]
    out: dict[str, tuple[float | None, str]] = {"global_map_keyframes": (len(rows), "keyframes")}
    if gt is None or len(rows) < 3:
        notes.append("global-map ATE not computed: " + (
            "no ground truth" if gt is None else f"{len(rows)} keyframes on the edge"))
        return out
    try:
        a = ate_rmse(gt, read_tum(path), align=align)  # type: ignore[arg-type]
    except ValueError as e:
        notes.append(f"global-map ATE not computed: {e}")
        return out
    for k in ("rmse", "mean", "max"):
        out[f"global_map_ate_{k}"] = (a[f"{k}_m"], "m")
    out["global_map_ate_n_matched"] = (a["n_matched"], "poses")
    return out


def summary_latency(summary: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per-stage latency stats (ms) from a device summary.json: latency_ms.tracking,
    local_mapping.selection_ms / ba_ms; local_map_total = their means summed (std in
    quadrature)."""
    out: dict[str, dict[str, float]] = {}

    def take(d: Any) -> dict[str, float] | None:
        if not isinstance(d, dict) or not d.get("n"):
            return None
        return {k: (v if isinstance(v, int) else float(v)) for k, v in d.items()
                if isinstance(v, int | float) and not isinstance(v, bool)}

    lat_ms = summary.get("latency_ms") if isinstance(summary.get("latency_ms"), dict) else {}
    lm = summary.get("local_mapping") if isinstance(summary.get("local_mapping"), dict) else {}
    for stage, d in (("tracking", lat_ms.get("tracking")),
                     ("local_map_selection", lm.get("selection_ms")),
                     ("local_ba", lm.get("ba_ms"))):
        st = take(d)
        if st:
            out[stage] = st
    sel, ba = out.get("local_map_selection"), out.get("local_ba")
    if sel and ba and "mean" in sel and "mean" in ba:
        out["local_map_total"] = {"mean": sel["mean"] + ba["mean"],
                                  "std": float(np.hypot(sel.get("std", 0.0), ba.get("std", 0.0))),
                                  "n": min(sel["n"], ba["n"])}
    return out


def _int_or_none(v: Any) -> int | None:
    """Seeds from JSON may arrive as 3, 3.0 or "3"; anything else is not a seed."""
    if isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, str) and v.strip().lstrip("-").isdigit():
        return int(v)
    return None


def _status(meta: dict[str, Any], inp: RunInputs) -> str:
    st = meta.get("status")
    for r in mt.of_kind(inp.records, "run"):
        if r.payload.get("event") == "end":
            st = r.payload.get("status", st or "complete")
    return st if st in ("complete", "incomplete") else (
        "complete" if inp.estimate is not None else "incomplete")


def _link_series(records: list[Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Wall-time series for the link plot (capacity and throughput from the preferred sender,
    budget D and uploaded bytes per window from the device)."""
    s: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for d in ("up", "down"):
        s[f"capacity_{d}"] = mt.capacity_series(records, d)
        t, _, bps = mt.throughput_series(records, d)
        s[f"throughput_{d}"] = (t, bps)
    t, b, _ = mt.throughput_series(records, "up", role="device")
    s["used_up"] = (t, b)
    s["budget_D"] = mt.series(records, "budget", "D_bytes", role="device")
    return s


def write_rrd(path: Path, inp: RunInputs, gt: PoseArrays | None) -> Path:
    """run.rrd from telemetry (or from trajectory.txt when there is none), with throttled
    camera images when the sequence is available locally."""
    from evaluation.rerun_log import RunRecorder

    seq = _try_sequence(inp)
    with RunRecorder(path, gt=gt) as rec:
        has_poses = any(r.kind == "pose" for r in inp.records)

        def image(r: Any) -> None:
            if seq is not None:
                _maybe_image(rec, seq, int(r.payload.get("frame", -1)), r.wall_time_s,
                             r.seq_time_s)

        rec.log_records(sorted(inp.records, key=lambda r: r.wall_time_s), on_pose=image)
        if not has_poses and inp.estimate is not None:
            from evaluation.ate import quat_to_rot

            Rs = quat_to_rot(inp.estimate.q_wxyz)
            for i, (t, p) in enumerate(zip(inp.estimate.t_s, inp.estimate.p, strict=True)):
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = Rs[i], p
                rec.log_pose(i, t, t, T)
    return path


def _try_sequence(inp: RunInputs) -> Any:
    name = inp.summary.get("sequence")
    if not name:
        return None
    try:
        from sequences import load_sequence

        return load_sequence(str(name))
    except (DataNotFoundError, ValueError, OSError, ImportError) as e:
        log.info("no camera images for the recording: %s", e)
        return None


def _maybe_image(rec: Any, seq: Any, frame: int, wall: float, t_s: float) -> None:
    if frame < 0 or frame >= len(seq.cam_t_ns) or not rec.image_due(t_s):
        return
    try:
        left, _ = seq.load_stereo(frame)
    except (ValueError, OSError):
        return
    rec.log_image(frame, wall, t_s, left)


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e5 else f"{v:.3e}"
    return str(v)


def _run_markdown(run_id: str | None, meta: dict[str, Any], status: str,
                  values: dict[str, tuple[float | None, str]],
                  lat: dict[str, dict[str, float]], ate: dict[str, Any] | None,
                  files: dict[str, str], notes: list[str], bad: mt.MalformedLog) -> str:
    L = [f"# Run {run_id or '(not stored)'}", ""]
    L += ["| field | value |", "|---|---|"]
    for k in (*META_KEYS,):
        L.append(f"| {k} | {_fmt(meta.get(k))} |")
    L.append(f"| status | {status} |")
    if ate:
        L.append(f"| ATE alignment | {ate['align']} ({ate['n_matched']} matched poses) |")
    L += ["", "## Metrics", "", "| metric | value | unit |", "|---|---|---|"]
    for name, (v, u) in values.items():
        if not name.startswith("latency."):
            L.append(f"| {name} | {_fmt(v)} | {u} |")
    if lat:
        L += ["", "## Latency per stage (ms)", "",
              "| stage | n | mean | std | p50 | p95 | p99 | max |", "|---" * 8 + "|"]
        for s in plots._stage_order(list(lat)) + (["local_map_total"]
                                                  if "local_map_total" in lat else []):
            st = lat[s]
            L.append(f"| {s} | {st.get('n', 0)} | " + " | ".join(
                _fmt(st.get(k), 4) for k in ("mean", "std", "p50", "p95", "p99", "max")) + " |")
    L += ["", "## Figures", ""]
    for key in ("trajectory", "ate_over_time", "latency", "link"):
        if key in files:
            L.append(f"![{key}]({Path(files[key]).name})")
    if "rrd" in files:
        L.append(f"\nrerun recording: `{Path(files['rrd']).name}` "
                 f"(open with `rerun {Path(files['rrd']).name}`)")
    if bad.count:
        L += ["", f"Malformed telemetry: {bad.count} messages"]
        L += [f"- {k}: {v}" for k, v in sorted(bad.by_reason.items())]
    if notes:
        L += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------- multi-run reports --------
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("ATE [m]", "ate_rmse", "{:.4f}"),
    ("KF up", "kf_uploaded_fraction", "{:.2f}"),
    ("budget use", "budget_use_total", "{:.2f}"),
    ("lost", "tracking_lost_fraction", "{:.3f}"),
    ("local map [ms]", "latency.local_map_total.mean", "{:.1f}"),
)


def runs_table(db: Path, run_ids: list[str] | None = None) -> list[dict[str, Any]]:
    """One dict per stored run: metadata + its metrics {name: value}."""
    from evaluation.store import ResultsStore

    with ResultsStore(db) as st:
        runs = st.runs(run_ids)
        if run_ids:
            missing = set(run_ids) - {r["run_id"] for r in runs}
            if missing:
                raise ValueError(f"{db}: no runs {sorted(missing)}")
        for r in runs:
            r["metrics"] = {k: v for k, (v, _) in st.metrics(r["run_id"]).items()}
    return runs


def write_runs_report(db: Path, out_dir: Path, run_ids: list[str] | None = None,
                      console: Any = None) -> dict[str, Any]:
    """Comparison of stored runs: prints a rich table, writes report.md, ate_by_policy.png and
    latency_by_policy.png (Table I layout) into `out_dir`."""
    from rich.console import Console
    from rich.table import Table

    runs = runs_table(db, run_ids)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = Table(title=f"runs in {db}")
    heads = ["run", "sequence", "mode", "policy", "trace", "status"]
    for h in heads:
        table.add_column(h)
    for h, _, _ in TABLE_COLUMNS:
        table.add_column(h, justify="right")
    md = ["# Runs", "", "| " + " | ".join(heads + [h for h, _, _ in TABLE_COLUMNS]) + " |",
          "|" + "---|" * (len(heads) + len(TABLE_COLUMNS))]
    for r in runs:
        cells = [str(r.get(k) or "–") for k in ("run_id", "sequence", "mode", "policy",
                                                  "trace", "status")]
        for _, key, fmt in TABLE_COLUMNS:
            v = r["metrics"].get(key)
            cells.append(fmt.format(v) if v is not None else "–")
        table.add_row(*cells)
        md.append("| " + " | ".join(cells) + " |")
    import sys

    (console or Console(width=None if sys.stdout.isatty() else 200)).print(table)
    ate_groups: dict[str, list[float]] = defaultdict(list)
    lat_groups: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for r in runs:
        key = str(r.get("policy"))
        if r["metrics"].get("ate_rmse") is not None:
            ate_groups[key].append(float(r["metrics"]["ate_rmse"]))
        m, s = (r["metrics"].get("latency.local_map_total.mean"),
                r["metrics"].get("latency.local_map_total.std"))
        if m is not None:
            lat_groups[key].append((float(m), float(s or 0.0)))
    files: dict[str, str] = {}
    if ate_groups:
        files["ate_by_policy"] = str(plots.plot_ate_by_policy(out_dir / "ate_by_policy.png",
                                                              ate_groups))
        md += ["", "## RMS ATE per policy (over trials)", "",
               "| policy | trials | mean [m] | std [m] | median [m] |", "|---|---|---|---|---|"]
        for k, v in ate_groups.items():
            a = np.asarray(v)
            md.append(f"| {k} | {a.size} | {a.mean():.4f} | {a.std():.4f} | "
                      f"{np.median(a):.4f} |")
        md.append("\n![ATE per policy](ate_by_policy.png)")
    if lat_groups:
        rows = {k: (float(np.mean([m for m, _ in v])),
                    float(np.sqrt(np.mean([s * s for _, s in v])))) for k, v in lat_groups.items()}
        files["latency_by_policy"] = str(plots.plot_latency_by_policy(
            out_dir / "latency_by_policy.png", rows))
        md += ["", "## Table I: local map construction + optimisation latency", "",
               "| Method | Latency (ms) |", "|---|---|"]
        md += [f"| {k} | {m:.1f}±{s:.1f} |" for k, (m, s) in rows.items()]
        md.append("\n![latency per policy](latency_by_policy.png)")
    atomic_write_text(out_dir / "report.md", "\n".join(md) + "\n")
    files["report"] = str(out_dir / "report.md")
    return {"runs": len(runs), "files": files}
