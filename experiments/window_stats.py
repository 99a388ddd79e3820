"""Local-map window statistics of device runs, from <run>/device/local_mapping.jsonl (one line
per processed keyframe: K_loc ids with the new keyframe first, K_fixed ids, the BA's counts;
written by device.run since session 24).

What a policy's windows look like, per run: how many local BAs ran and how many were not
applied (the map was re-expressed meanwhile), the mean |K_loc| (new keyframe excluded) and
|K_fixed|, the share of BAs that fixed nothing, the map points and observations per point a BA
refined, how often the previous keyframe k−1 was in K_loc and the median age (k − id) of K_loc.
`window_stats` is pure (records in, numbers out); `run_window_stats` reads a run folder.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

WINDOW_FILE = "local_mapping.jsonl"
COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (key, header, format)
    ("bas", "BAs", "{:.0f}"),
    ("not_applied", "not applied", "{:.0f}"),
    ("local_mean", "K_loc", "{:.2f}"),
    ("fixed_mean", "K_fixed", "{:.2f}"),
    ("no_fixed_share", "no fixed", "{:.3f}"),
    ("points_mean", "points/BA", "{:.0f}"),
    ("obs_per_point", "obs/point", "{:.2f}"),
    ("prev_in_local", "k−1 in K_loc", "{:.2f}"),
    ("local_age_median", "K_loc age", "{:.1f}"),
)


class WindowFileError(ValueError):
    """A missing or malformed local_mapping.jsonl: the message names the file (and line)."""


class MissingWindowFileError(WindowFileError):
    """The run folder has no local_mapping.jsonl (still running, or older code)."""


def window_file(run_dir: Path) -> Path:
    """The window log of a run folder: <run>/device/local_mapping.jsonl (a sweep run) or
    <run>/local_mapping.jsonl (an `adaptslam run --out` folder)."""
    for p in (run_dir / "device" / WINDOW_FILE, run_dir / WINDOW_FILE):
        if p.is_file():
            return p
    raise MissingWindowFileError(f"{run_dir}: no {WINDOW_FILE} (runs before session 24 do "
                                 "not write it; rerun with the current code)")


def read_windows(path: Path) -> list[dict[str, Any]]:
    """The records of one window log (WindowFileError naming file:line)."""
    out: list[dict[str, Any]] = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise WindowFileError(f"{path}:{n}: not JSON ({e.msg})") from None
        if not (isinstance(rec, dict) and isinstance(rec.get("kf_id"), int)
                and isinstance(rec.get("local"), list) and isinstance(rec.get("fixed"), list)):
            raise WindowFileError(f"{path}:{n}: needs kf_id (int), local and fixed (lists)")
        out.append(rec)
    return out


def _ran(rec: dict[str, Any]) -> bool:
    ba = rec.get("ba")
    return bool(ba) and not rec.get("skipped") and not rec.get("error") and not ba.get("skipped")


def window_stats(records: Iterable[dict[str, Any]]) -> dict[str, float]:
    """The COLUMNS numbers over the BAs that ran (NaN where there is none)."""
    ran = [r for r in records if _ran(r)]
    nan = float("nan")
    if not ran:
        return {k: (0.0 if k in ("bas", "not_applied") else nan) for k, _, _ in COLUMNS}
    pts = np.array([r["ba"]["n_points"] for r in ran], float)
    obs = np.array([r["ba"]["n_observations"] for r in ran], float)
    ages = [np.median([r["kf_id"] - x for x in r["local"][1:]]) for r in ran
            if len(r["local"]) > 1]
    return {
        "bas": float(len(ran)),
        "not_applied": float(sum(1 for r in ran if r["ba"].get("rejected"))),
        "local_mean": float(np.mean([len(r["local"]) - 1 for r in ran])),
        "fixed_mean": float(np.mean([len(r["fixed"]) for r in ran])),
        "no_fixed_share": float(np.mean([not r["fixed"] for r in ran])),
        "points_mean": float(pts.mean()),
        "obs_per_point": float(obs.sum() / pts.sum()) if pts.sum() > 0 else nan,
        "prev_in_local": float(np.mean([(r["kf_id"] - 1) in r["local"] for r in ran])),
        "local_age_median": float(np.median(ages)) if ages else nan,
    }


def run_window_stats(run_dir: Path) -> dict[str, Any]:
    """window_stats of a run folder plus its policy, RMS ATE [m] and lost frames (summary.json)
    and, for a sweep run, its sweep, l_loc and seed (spec.yaml)."""
    path = window_file(run_dir)
    row: dict[str, Any] = {"run": str(run_dir), **window_stats(read_windows(path))}
    summ = path.parent / "summary.json"
    if summ.is_file():
        s = json.loads(summ.read_text())
        row.update(policy=s.get("policy"), lost=s.get("lost"),
                   ate_rmse_m=(s.get("ate") or {}).get("rmse_m"))
    spec = _spec(run_dir) or {}
    row.update(seed=spec.get("seed"), sweep=spec.get("sweep"), l_loc=spec.get("l_loc"))
    if spec.get("policy"):
        row["policy"] = spec["policy"]
    return row


def _spec(run_dir: Path) -> dict[str, Any] | None:
    p = run_dir / "spec.yaml"
    if not p.is_file():
        return None
    import yaml

    d = yaml.safe_load(p.read_text())
    return d if isinstance(d, dict) else None


def _group(r: dict[str, Any]) -> str:
    parts = [r.get("sweep"), r.get("policy"),
             None if r.get("l_loc") is None else f"l_loc={r['l_loc']}"]
    return " ".join(str(x) for x in parts if x)


def markdown(rows: Sequence[dict[str, Any]], by_policy: bool = False) -> str:
    """A Markdown table, a row per run (or, by_policy, the mean per sweep, policy and l_loc
    over its runs)."""
    if by_policy:
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault(_group(r), []).append(r)
        rows = [{"run": f"{p} (N = {len(g)})", "policy": g[0].get("policy"),
                 **{k: float(np.nanmean([x[k] for x in g])) for k, _, _ in COLUMNS},
                 "ate_rmse_m": float(np.mean([x["ate_rmse_m"] for x in g
                                              if x.get("ate_rmse_m") is not None] or [np.nan])),
                 "lost": float(np.mean([x["lost"] for x in g if x.get("lost") is not None]
                                       or [np.nan]))}
                for p, g in sorted(groups.items())]
    head = ["run", "policy", "seed", "ATE [m]", "lost"] + [h for _, h, _ in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        ate = r.get("ate_rmse_m")
        cells = [Path(r["run"]).name if not by_policy else r["run"], str(r.get("policy", "")),
                 "" if r.get("seed") is None else str(r["seed"]),
                 "" if ate is None else f"{ate:.4f}",
                 "" if r.get("lost") is None else f"{r['lost']:.1f}".rstrip("0").rstrip(".")]
        cells += [fmt.format(r[k]) for k, _, fmt in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
