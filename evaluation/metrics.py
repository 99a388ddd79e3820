"""Run metrics from telemetry records (wire.schemas.Telemetry or anything with its fields).

Records carry role (device|edge|netem), device_id, kind, seq_time_s (sender's sequence time,
s), wall_time_s (sender's Unix time, s) and a payload (INTERFACES.md kinds). Units: latency
ms, bytes B, rates bit/s, times s. `run_metrics` returns {name: (value, unit)} for the store.

End-to-end keyframe latency uses kind "kf_event" {kf_id, event} with event one of
created (device) → received (edge) → in_map (edge, in an optimised map) → on_device (device,
merged back); the differences of the senders' wall times per kf_id give each hop.
"""

from __future__ import annotations

import itertools
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

PERCENTILES: tuple[int, ...] = (50, 90, 95, 99)
KF_EVENTS: tuple[str, ...] = ("created", "received", "in_map", "on_device")
KF_ROLES: tuple[str, ...] = ("local", "anchor", "uploaded", "not_uploaded")
# Table I of the paper / DESIGN §8: the per-stage latencies the report lays out, in order.
LATENCY_STAGES: tuple[str, ...] = (
    "tracking", "local_map_selection", "local_ba", "upload_selection", "upload_queue",
    "link_transfer", "edge_optimisation", "downlink", "map_merge",
)


class Record(Protocol):
    role: str
    device_id: str
    kind: str
    seq_time_s: float
    wall_time_s: float
    payload: dict[str, Any]


@dataclass
class MalformedLog:
    """Counts of rejected telemetry, by reason (first words of the error), plus a few samples."""

    count: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    samples: list[str] = field(default_factory=list)

    def add(self, reason: str) -> None:
        self.count += 1
        key = reason.split(":", 1)[0][:60]
        self.by_reason[key] = self.by_reason.get(key, 0) + 1
        if len(self.samples) < 20:
            self.samples.append(reason[:300])


def read_jsonl(path: Path, malformed: MalformedLog | None = None) -> list[Any]:
    """telemetry.jsonl: one `Telemetry.to_obj()` JSON object per line → validated Telemetry.

    Bad lines are counted in `malformed` (with file:line) and skipped, never raised."""
    from wire.schemas import Telemetry, WireError

    bad = malformed if malformed is not None else MalformedLog()
    out: list[Any] = []
    with Path(path).open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise ValueError("not a JSON object")
                out.append(Telemetry.from_obj(obj))
            except (ValueError, WireError, TypeError, KeyError) as e:
                bad.add(f"{path}:{lineno}: {e}")
    return out


def write_jsonl(path: Path, records: Iterable[Any]) -> None:
    """Write records as telemetry.jsonl (atomically)."""
    from adaptslam.paths import atomic_write_text

    lines = [json.dumps(r.to_obj(), default=_json_default) for r in records]
    atomic_write_text(Path(path), "\n".join(lines) + ("\n" if lines else ""))


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, bytes):
        return o.hex()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _num(x: Any) -> float | None:
    if isinstance(x, bool) or not isinstance(x, int | float | np.number):
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def of_kind(records: Iterable[Record], kind: str, role: str | None = None) -> list[Record]:
    return [r for r in records if r.kind == kind and (role is None or r.role == role)]


def percentiles(values: Sequence[float]) -> dict[str, float]:
    """{p50, p90, p95, p99, mean, std, max, n} of `values` (empty → n=0 only)."""
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    out = {f"p{p}": float(np.percentile(a, p)) for p in PERCENTILES}
    out.update(mean=float(a.mean()), std=float(a.std()), max=float(a.max()), n=int(a.size))
    return out


def latency_samples(records: Iterable[Record]) -> dict[str, list[float]]:
    """stage → latency samples in ms (kind "latency" {stage, ms}), in record order."""
    per: dict[str, list[float]] = defaultdict(list)
    for r in of_kind(records, "latency"):
        ms = _num(r.payload.get("ms"))
        stage = r.payload.get("stage")
        if ms is not None and isinstance(stage, str):
            per[stage].append(ms)
    return dict(per)


def latency_by_stage(records: Iterable[Record]) -> dict[str, dict[str, float]]:
    """Per-stage latency statistics in ms, plus "local_map_total" = local_map_selection +
    local_ba per keyframe (Table I of the paper: local map construction and optimisation)."""
    records = list(records)
    per = latency_samples(records)
    out = {s: percentiles(v) for s, v in sorted(per.items())}
    sel, ba = per.get("local_map_selection", []), per.get("local_ba", [])
    by_kf: dict[int, dict[str, float]] = defaultdict(dict)
    for r in of_kind(records, "latency"):
        kf, stage, ms = r.payload.get("kf_id"), r.payload.get("stage"), _num(r.payload.get("ms"))
        if isinstance(kf, int) and stage in ("local_map_selection", "local_ba") and ms is not None:
            by_kf[kf].setdefault(stage, ms)
    paired = [d["local_map_selection"] + d["local_ba"] for d in by_kf.values() if len(d) == 2]
    if paired:                                  # records name their keyframe: pair by kf_id
        out["local_map_total"] = percentiles(paired)
    elif sel and ba and len(sel) == len(ba):
        out["local_map_total"] = percentiles([a + b for a, b in zip(sel, ba, strict=True)])
    elif sel or ba:
        tot = percentiles(sel or ba)
        other = percentiles(ba if sel else sel)
        if other.get("n"):
            tot = {"mean": tot["mean"] + other["mean"],
                   "std": float(np.hypot(tot["std"], other["std"])), "n": tot["n"]}
        out["local_map_total"] = tot
    return out


def _t(r: Record, clock: str) -> float:
    return float(r.wall_time_s if clock == "wall" else r.seq_time_s)


def preferred_role(records: Iterable[Record], kind: str, direction: str) -> str | None:
    """Which sender to trust for link `kind` ("bytes"/"capacity") in `direction`: netem (what
    the link carried / applied) when it reports, else device for up and edge for down."""
    roles = {r.role for r in of_kind(records, kind) if r.payload.get("direction") == direction}
    for role in ("netem", "device" if direction == "up" else "edge", "device", "edge"):
        if role in roles:
            return role
    return None


def series(records: Iterable[Record], kind: str, value_key: str, clock: str = "wall",
           role: str | None = None, **match: Any) -> tuple[np.ndarray, np.ndarray]:
    """(time, value) arrays of `kind` records (of `role` if given) whose payload matches
    `match`, sorted. clock "wall" = senders' Unix time (comparable across senders on one
    host), "seq" = senders' sequence time."""
    pts = []
    for r in of_kind(records, kind, role):
        if all(r.payload.get(k) == v for k, v in match.items()):
            v = _num(r.payload.get(value_key))
            if v is not None:
                pts.append((_t(r, clock), v))
    pts.sort()
    a = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    return a[:, 0], a[:, 1]


def capacity_series(records: Sequence[Record], direction: str, clock: str = "wall"
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(time, bit/s) of the capacity applied in `direction`, from the preferred sender."""
    role = preferred_role(records, "capacity", direction)
    return series(records, "capacity", "bps", clock, role=role, direction=direction)


def throughput_series(records: Sequence[Record], direction: str, clock: str = "wall",
                      role: str | None = None, bin_s: float = 1.0
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, bytes per window, bit/s) of kind "bytes" in `direction` (up|down) from `role`
    (default: `preferred_role`). Per-message records (window_s 0) are summed in `bin_s` bins."""
    role = role or preferred_role(records, "bytes", direction)
    pts: list[tuple[float, float, float]] = []
    events: list[tuple[float, float]] = []
    for r in of_kind(records, "bytes", role):
        if r.payload.get("direction") != direction:
            continue
        b, w = _num(r.payload.get("bytes")), _num(r.payload.get("window_s"))
        if b is None:
            continue
        if w is not None and w > 0:
            pts.append((_t(r, clock), b, 8.0 * b / w))
        else:
            events.append((_t(r, clock), b))
    if events and not pts:
        t = np.array([e[0] for e in events])
        b = np.array([e[1] for e in events])
        k = np.floor((t - t.min()) / bin_s).astype(np.int64)
        sums = np.bincount(k, weights=b)
        tb = t.min() + bin_s * np.arange(sums.size)
        pts = [(float(tt), float(bb), 8.0 * float(bb) / bin_s) for tt, bb in zip(tb, sums,
                                                                              strict=True)]
    pts.sort()
    a = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return a[:, 0], a[:, 1], a[:, 2]


def budget_use(records: Sequence[Record]) -> dict[str, float]:
    """Uplink bytes vs budget D per window (device records). Each "budget" record is matched to
    the device's "bytes" up record nearest in sequence time (within half a window)."""
    up: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for r in of_kind(records, "bytes", role="device"):
        b = _num(r.payload.get("bytes"))
        if r.payload.get("direction") == "up" and b is not None:
            up[r.device_id].append((float(r.seq_time_s), b))
    used, budget, binding = [], [], []
    for r in of_kind(records, "budget", role="device"):
        d, w = _num(r.payload.get("D_bytes")), _num(r.payload.get("window_s"))
        cands = up.get(r.device_id)
        if d is None or w is None or not cands:
            continue
        t = np.array([c[0] for c in cands])
        k = int(np.argmin(np.abs(t - r.seq_time_s)))
        if abs(t[k] - r.seq_time_s) <= 0.5 * w + 1e-9:
            used.append(cands[k][1])
            budget.append(d)
            cb = _num(r.payload.get("candidate_bytes"))
            binding.append(cb is not None and cb >= d)   # more waiting than the budget
    if not budget:
        return {"windows": 0}
    u, b, bind = np.asarray(used), np.asarray(budget), np.asarray(binding, dtype=bool)
    ratio = np.divide(u, b, out=np.zeros_like(u), where=b > 0)
    out = {"windows": int(b.size), "total_use": float(u.sum() / b.sum()) if b.sum() > 0
           else 0.0, "mean_use": float(ratio.mean()),
           "over_budget_windows": int(np.sum(u > b + 1e-9)),
           "budget_bytes_total": float(b.sum()), "used_bytes_total": float(u.sum()),
           "binding_windows": int(bind.sum())}
    if bind.any() and b[bind].sum() > 0:   # issue 5's target: use of a binding budget
        out["binding_use"] = float(u[bind].sum() / b[bind].sum())
    return out


def keyframe_roles(records: Iterable[Record]) -> dict[int, set[str]]:
    """kf_id → every role it was reported with (kind "keyframe", device side)."""
    roles: dict[int, set[str]] = defaultdict(set)
    for r in of_kind(records, "keyframe"):
        kf, role = r.payload.get("kf_id"), r.payload.get("role")
        if isinstance(kf, int) and isinstance(role, str):
            roles[kf].add(role)
    return dict(roles)


def uploaded_fraction(records: Iterable[Record]) -> tuple[float | None, int, int]:
    """(fraction of keyframes ever uploaded, n uploaded, n keyframes)."""
    roles = keyframe_roles(records)
    if not roles:
        return None, 0, 0
    n_up = sum(1 for s in roles.values() if "uploaded" in s)
    return n_up / len(roles), n_up, len(roles)


def tracking_loss(records: Iterable[Record]) -> dict[str, float]:
    """From "pose" records (device): fraction of frames not tracked, loss episodes, longest
    loss in sequence seconds."""
    poses = sorted(((float(r.seq_time_s), bool(r.payload.get("tracked")))
                    for r in of_kind(records, "pose")), key=lambda x: x[0])
    if not poses:
        return {"frames": 0}
    lost = [not tr for _, tr in poses]
    episodes, longest, start = 0, 0.0, None
    for (t, _), is_lost in zip(poses, lost, strict=True):
        if is_lost and start is None:
            start, episodes = t, episodes + 1
        elif not is_lost and start is not None:
            longest, start = max(longest, t - start), None
    if start is not None:
        longest = max(longest, poses[-1][0] - start)
    return {"frames": len(poses), "lost_fraction": float(np.mean(lost)),
            "episodes": episodes, "longest_s": longest}


def keyframe_e2e(records: Iterable[Record]) -> dict[str, dict[str, float]]:
    """Per-hop and end-to-end keyframe latency in ms from "kf_event" records (wall times;
    the first report of each (kf_id, event) counts)."""
    first: dict[int, dict[str, float]] = defaultdict(dict)
    for r in of_kind(records, "kf_event"):
        kf, ev = r.payload.get("kf_id"), r.payload.get("event")
        if isinstance(kf, int) and ev in KF_EVENTS:
            first[kf].setdefault(ev, float(r.wall_time_s))
    hops: dict[str, list[float]] = defaultdict(list)
    for evs in first.values():
        for a, b in itertools.pairwise(KF_EVENTS):
            if a in evs and b in evs:
                hops[f"{a}_to_{b}"].append(1e3 * (evs[b] - evs[a]))
        if "created" in evs and "on_device" in evs:
            hops["e2e"].append(1e3 * (evs["on_device"] - evs["created"]))
    return {k: percentiles(v) for k, v in hops.items()}


def counters(records: Iterable[Record]) -> dict[str, float]:
    """Last value of every "counter" record, keyed "<role>.<name>"."""
    out: dict[str, float] = {}
    for r in sorted(of_kind(records, "counter"), key=lambda r: r.wall_time_s):
        v, name = _num(r.payload.get("value")), r.payload.get("name")
        if v is not None and isinstance(name, str):
            out[f"{r.role}.{name}"] = v
    return out


def uplink_counters(summary: dict[str, Any]) -> dict[str, Any]:
    """The device's uplink counters (keyframes, uploaded, sent_bytes, resent, acks, in_flight)
    from a device summary.json: in-process runs nest them under edge_link.uploader, compose
    runs write them flat in edge_link. {} when the run had no edge link."""
    link = summary.get("edge_link")
    if not isinstance(link, dict):
        return {}
    up = link.get("uploader", link)
    return up if isinstance(up, dict) else {}


def run_metrics(records: Sequence[Record], ate: dict[str, Any] | None = None
                ) -> dict[str, tuple[float | None, str]]:
    """Every scalar metric of a run for the results store: {name: (value, unit)}."""
    m: dict[str, tuple[float | None, str]] = {}
    if ate:
        for k in ("rmse_m", "mean_m", "median_m", "max_m", "std_m"):
            if k in ate:
                m[f"ate_{k[:-2]}"] = (ate[k], "m")
        m["ate_n_matched"] = (ate.get("n_matched"), "poses")
        if ate.get("align") == "sim3":
            m["ate_scale"] = (ate.get("scale"), "")
    for stage, st in latency_by_stage(records).items():
        for k, v in st.items():
            m[f"latency.{stage}.{k}"] = (v, "" if k == "n" else "ms")
    for direction in ("up", "down"):
        t, b, bps = throughput_series(records, direction)
        if t.size:
            m[f"bytes_{direction}_total"] = (float(b.sum()), "B")
            m[f"bytes_{direction}_per_window_mean"] = (float(b.mean()), "B")
            m[f"throughput_{direction}_mean"] = (float(bps.mean()), "bit/s")
        tc, cap = capacity_series(records, direction)
        if tc.size:
            m[f"capacity_{direction}_mean"] = (float(cap.mean()), "bit/s")
    bu = budget_use(records)
    if bu.get("windows"):
        m["budget_use_total"] = (bu["total_use"], "")
        m["budget_use_mean"] = (bu["mean_use"], "")
        if "binding_use" in bu:
            m["budget_use_binding"] = (bu["binding_use"], "")
            m["budget_binding_windows"] = (bu["binding_windows"], "")
        m["budget_over_windows"] = (bu["over_budget_windows"], "windows")
    frac, n_up, n_kf = uploaded_fraction(records)
    if n_kf:
        m["kf_uploaded_fraction"] = (frac, "")
        m["kf_count"] = (n_kf, "keyframes")
        m["kf_uploaded"] = (n_up, "keyframes")
    tl = tracking_loss(records)
    if tl.get("frames"):
        m["tracking_lost_fraction"] = (tl["lost_fraction"], "")
        m["tracking_loss_episodes"] = (tl["episodes"], "")
        m["tracking_longest_loss"] = (tl["longest_s"], "s")
        m["frames"] = (tl["frames"], "frames")
    for hop, st in keyframe_e2e(records).items():
        for k in ("p50", "p95", "mean", "std", "max", "n"):
            if k in st:
                m[f"kf_latency.{hop}.{k}"] = (st[k], "" if k == "n" else "ms")
    for name, v in counters(records).items():
        m[f"counter.{name}"] = (v, "")
    m["faults"] = (len(of_kind(records, "fault")), "")
    return m
