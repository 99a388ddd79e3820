"""Data-path checks of one testbed run, from the files it left in results/<run-id>/.

Used by scripts/stack.py after the stack is down; stdlib only (runs with any python3).
  * verify_path: TCP payload bytes netem forwarded device → edge (tx_bytes − 66 B × packets:
    Ethernet + IPv4 + TCP with timestamps) vs the Zenoh payload bytes the device reports
    sending, and the bytes delivered per trace interval (and per ~1 s window of the 0.2 s
    counter samples) vs the capacity netem applied;
  * headline: the evaluation's headline table (metrics.json).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

FRAME_OVERHEAD_B = 66          # Ethernet 14 + IPv4 20 + TCP 20 + timestamps option 12
CAPACITY_TOLERANCE = 0.05      # issue 8: throughput never above capacity + 5 %
BYTES_TOLERANCE = 0.05         # issue 8: netem bytes ≈ device bytes within 5 %
RATE_CHANGE_GRACE_S = 0.05     # a tc rate change takes effect within this after its interval


def per_second_check(samples: list[dict[str, float]], up: list[dict[str, Any]]
                     ) -> dict[str, Any]:
    """Bytes delivered in each 1-s window (from the samples) vs the capacity netem applied
    over that window (∫ applied_bps / 8 over the interval log's wall_start..wall_end)."""
    segs = sorted((float(r["wall_start"]), float(r["wall_end"]), float(r["applied_bps"]))
                  for r in up if "wall_start" in r and "applied_bps" in r)
    if len(samples) < 10 or not segs:
        return {"windows": 0}

    # a rate change reaches the kernel a little after the interval's counters were sampled
    # (the tc batch write); for RATE_CHANGE_GRACE_S after a rate DROP the previous, higher
    # rate is allowed in the violation test (`max_ratio` is the strict integral)
    drops = [(s0, min(e, s0 + RATE_CHANGE_GRACE_S), segs[i - 1][2] - bps)
             for i, (s0, e, bps) in enumerate(segs) if i and segs[i - 1][2] > bps]

    def capacity_bytes(a: float, b: float) -> float | None:
        if a < segs[0][0] or b > segs[-1][1]:
            return None                     # outside what the interval log covers
        return sum(max(0.0, min(b, e) - max(a, s0)) * bps / 8 for s0, e, bps in segs)

    def grace_bytes(a: float, b: float) -> float:
        return sum(max(0.0, min(b, e) - max(a, s0)) * d / 8 for s0, e, d in drops)

    worst, viol, n, i = 0.0, 0, 0, 0
    worst_windows: list[dict[str, float]] = []
    for j in range(len(samples)):
        while samples[j]["t"] - samples[i]["t"] > 1.25:    # windows of ~1 s (0.95–1.25)
            i += 1
        if samples[j]["t"] - samples[i]["t"] < 0.95:
            continue
        a, b = samples[i]["t"], samples[j]["t"]
        cap = capacity_bytes(a, b)
        if cap is None or cap < 20 * 1514:
            continue
        got = samples[j]["tx_bytes"] - samples[i]["tx_bytes"]
        n += 1
        worst = max(worst, got / cap)
        # allowance: 5 %, one frame of packet granularity, and the HTB bucket (netem/tc.py:
        # burst = 1 ms of traffic, at least two frames), which may drain at once after idle
        burst = max(2 * 1514, max(bps for _, _, bps in segs) / 8 * 1e-3)
        if got > (cap + grace_bytes(a, b)) * (1 + CAPACITY_TOLERANCE) + 1514 + burst:
            viol += 1
            worst_windows.append({"t0": round(a, 3), "t1": round(b, 3), "bytes": got,
                                  "capacity_bytes": round(cap), "ratio": round(got / cap, 4)})
    return {"windows": n, "max_ratio": worst, "violations": viol,
            "violating_windows": worst_windows[:10]}


# ---------------------------------------------------------------- data-path verification
def _find_number(obj: Any, names: tuple[str, ...]) -> float | None:
    """First numeric value under any of `names`, searching nested dicts depth-first."""
    if isinstance(obj, dict):
        for n in names:
            v = obj.get(n)
            if isinstance(v, int | float) and not isinstance(v, bool):
                return float(v)
        for v in obj.values():
            r = _find_number(v, names)
            if r is not None:
                return r
    return None


def device_zenoh_bytes(run_dir: Path) -> tuple[float | None, str]:
    """Zenoh payload bytes the device reports having sent on the data session, and where from:
    probe-send.json, else the device's summary.json (the data endpoint's `endpoint_sent_bytes`:
    keyframes and heartbeats; older summaries: the uploader's keyframe `sent_bytes`), else
    the sum of its "bytes" telemetry (direction up)."""
    probe = run_dir / "probe-send.json"
    if probe.is_file():
        return float(json.loads(probe.read_text())["payload_bytes"]), "probe-send.json"
    for p in (run_dir / "device" / "summary.json", run_dir / "summary.json"):
        if p.is_file():
            try:
                # every byte published on the data session (keyframes + map-ack heartbeats)
                v = _find_number(json.loads(p.read_text()),
                                 ("endpoint_sent_bytes", "sent_bytes", "zenoh_sent_bytes"))
            except (json.JSONDecodeError, OSError):
                v = None
            if v is not None:
                return v, f"{p.relative_to(run_dir)}: sent_bytes"
    total, found = 0.0, False
    tel = run_dir / "telemetry.jsonl"
    if tel.is_file():
        for line in tel.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            pl = r.get("payload") or {}
            if (r.get("role"), r.get("kind"), pl.get("direction")) == ("device", "bytes", "up"):
                total += float(pl.get("bytes", 0))
                found = True
    return (total, "telemetry.jsonl: device bytes (up)") if found else (None, "none")


def verify_path(run_dir: Path, counters: dict[str, dict[str, int]]) -> dict[str, Any]:
    """Issue 8 item 4: netem's shaped-interface bytes vs the device's Zenoh bytes, and the
    delivered bytes per trace interval vs the capacity applied in it."""
    res: dict[str, Any] = {"ok": False}
    log = run_dir / "netem-intervals.jsonl"
    rows = []
    if log.is_file():
        for line in log.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    up = [r for r in rows if r.get("direction") == "up"]
    egress = next((r for r in rows if r.get("record") == "tcp_egress" and r.get("dir") == "up"),
                  None)
    res["intervals"] = len(up)
    if not up:
        res["reason"] = "no netem interval log (netem-intervals.jsonl) with uplink rows"
        return res
    wire_b = sum(int(r.get("bytes", 0)) for r in up)
    pkts = sum(int(r.get("packets", 0)) for r in up)
    if "edge_net" in counters:   # totals read from the interface at the end win
        wire_b, pkts = counters["edge_net"]["tx_bytes"], counters["edge_net"]["tx_packets"]
    payload = wire_b - FRAME_OVERHEAD_B * pkts
    dev_b, src = device_zenoh_bytes(run_dir)
    res.update({"netem_up_wire_bytes": wire_b, "netem_up_packets": pkts,
                "netem_up_payload_bytes": payload, "device_zenoh_bytes": dev_b,
                "device_bytes_source": src})
    bytes_ok = False
    if egress is not None:
        # TCP retransmissions cross the shaped interface twice; the stream the edge received
        # is the payload seen for the first time (netem.egress_count's scoreboard)
        res["netem_up_dup_payload_bytes"] = egress["dup_payload_bytes"]
        res["netem_up_unique_payload_bytes"] = egress["unique_payload_bytes"]
        res["retransmitted_fraction"] = (egress["dup_payload_bytes"]
                                         / max(1, egress["tcp_payload_bytes"]))
    if dev_b:
        res["bytes_ratio_with_retransmissions"] = payload / dev_b
        unique = egress["unique_payload_bytes"] if egress is not None else payload
        res["bytes_ratio"] = unique / dev_b
        bytes_ok = abs(unique / dev_b - 1.0) <= BYTES_TOLERANCE
    # capacity: per interval, delivered vs applied (allowance: one full frame per interval
    # for packet granularity at the interval edges; the strict ratio is reported too)
    worst, worst_i, viol, viol_strict, checked = 0.0, None, 0, 0, 0
    for r in up:
        exp = float(r.get("expected_bytes") or 0.0)
        got = int(r.get("bytes", 0))
        if float(r.get("window_s", 0)) < 0.5 or exp <= 0:
            continue
        checked += 1
        if got > exp * (1 + CAPACITY_TOLERANCE):
            viol_strict += 1
        if got > exp * (1 + CAPACITY_TOLERANCE) + 1514:
            viol += 1
        if exp >= 20 * 1514 and got / exp > worst:
            worst, worst_i = got / exp, r.get("interval")
    busy = [r for r in up if int(r.get("bytes", 0)) > 0.5 * float(r.get("expected_bytes") or 0)]
    res.update({"capacity_intervals_checked": checked,
                "capacity_violations": viol, "capacity_violations_strict": viol_strict,
                "max_bytes_over_capacity": worst, "max_at_interval": worst_i,
                "busy_intervals": len(busy)})
    samples = []
    sp = run_dir / "netem-samples.jsonl"
    if sp.is_file():
        for line in sp.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                samples.append(json.loads(line))
    res["per_second"] = per_second_check(samples, up)
    ps_viol = res["per_second"].get("violations", 0)
    res["bytes_ok"] = bytes_ok
    res["capacity_ok"] = viol == 0 and ps_viol == 0
    res["ok"] = bytes_ok and res["capacity_ok"]
    return res


def headline(run_dir: Path) -> str:
    """The headline table from the evaluation's metrics.json (ATE, latency, bytes, keyframes)."""
    p = run_dir / "metrics.json"
    if not p.is_file():
        return "  (no metrics.json: the evaluation did not write its report)"
    m = json.loads(p.read_text())

    def val(name: str) -> str:
        e = m.get(name)
        if not e or e.get("value") is None:
            return "-"
        v, unit = e["value"], e.get("unit") or ""
        if unit == "B" or name.startswith("bytes"):
            return f"{float(v) / 1e3:.1f} kB"
        if unit == "bit/s":
            return f"{float(v) / 1e6:.3f} Mbit/s"
        if isinstance(v, float):
            return f"{v:.4g} {unit}".strip()
        return f"{v} {unit}".strip()

    rows = [("ATE RMSE", val("ate_rmse")), ("poses / frames",
                                              f"{val('poses_estimated')} / {val('frames')}"),
            ("keyframes", val("kf_count")), ("keyframes uploaded", val("kf_uploaded")),
            ("uploaded fraction", val("kf_uploaded_fraction")),
            ("bytes up / down", f"{val('bytes_up_total')} / {val('bytes_down_total')}"),
            ("throughput / capacity up", f"{val('throughput_up_mean')} / "
                                         f"{val('capacity_up_mean')}"),
            ("budget use (mean)", val("budget_use_mean")),
            ("keyframe e2e latency p50", val("kf_latency.e2e.p50"))]
    stages = sorted({k.split(".")[1] for k in m if k.startswith("latency.") and k.count(".") == 2})
    rows += [(f"latency {st} p50 / p95", f"{val(f'latency.{st}.p50')} / "
                                          f"{val(f'latency.{st}.p95')}") for st in stages]
    return "\n".join(f"  {k:40} {v}" for k, v in rows)
