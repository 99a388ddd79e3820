"""Fidelity benchmark: does the router deliver what the trace says? (`adaptslam netem fidelity`,
`adaptslam bench netem`).

Three namespaces (sender — router — receiver, `netem.nsutil`), the real router
(`adaptslam netem run` in the router namespace), real traffic (`netem.probes`):
1. idle one-way delay with a UDP probe (the namespaces share CLOCK_MONOTONIC);
2. one bulk TCP flow (cubic) for `duration` s: delivered bytes per trace interval on the
   router's uplink egress INTERFACE counters (sampled by the router at each rate change)
   vs share × the trace's bytes of that interval; utilisation = Σ delivered / Σ trace bytes
   over the measured intervals (first `WARMUP_S` excluded: slow start);
3. router CPU (router + delay-stage processes) in the trace's peak interval, from a short run
   started just before it; plus the machine-wide softirq CPU in that interval (kernel
   forwarding/shaping is softirq work not charged to the router; other load adds noise);
4. (--zenoh) Zenoh BLOCK publishing of `msg_bytes` messages (shm off): received message rate
   vs the rate the trace implies (trace bytes × TCP payload share 1448/1514 / message size),
   lost = published − received, order, and app bytes / egress bytes (proof the data crossed
   the router).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from netem.nsutil import RECEIVER_IP, Topology, cleanup_stale, netns_available
from netem.nsutil import py_cmd as _py_cmd
from traces import Trace

WARMUP_S = 2.0
TCP_PAYLOAD_SHARE = 1448 / 1514   # MSS (MTU 1500, timestamps) / Ethernet frame
ZENOH_MSG_OVERHEAD = 16           # bytes of Zenoh framing per message (approximate)


def py_cmd(ns: str, module: str, *args: str) -> list[str]:
    """Like nsutil.py_cmd; traffic probes get --rt (a loaded machine must not starve them:
    the benchmark measures the router, not the generators)."""
    extra = ["--rt"] if module == "netem.probes" else []
    return _py_cmd(ns, module, *args, *extra)


def _spawn(cmd: list[str], wait_ready: bool = True, timeout: float = 20.0) -> subprocess.Popen:
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if wait_ready:
        t0 = time.monotonic()
        assert p.stdout is not None
        while time.monotonic() - t0 < timeout:
            line = p.stdout.readline()
            if not line:
                err = p.stderr.read() if p.stderr else ""
                raise RuntimeError(f"{' '.join(cmd[-6:])} exited: {err.strip()[-800:]}")
            if line.startswith("ready") or '"event": "ready"' in line:
                p.ready_line = line  # type: ignore[attr-defined]
                return p
        p.kill()
        raise RuntimeError(f"{' '.join(cmd[-6:])} not ready after {timeout} s")
    return p


def _finish(p: subprocess.Popen, timeout: float = 30.0, term: bool = True) -> dict[str, Any]:
    """Stop (SIGTERM) a probe/router and return its last JSON stdout line ({} if none)."""
    if term and p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
    for line in reversed(out.strip().splitlines()):
        if line.startswith("{"):
            res = json.loads(line)
            res["_stderr"] = err[-2000:]
            return res
    return {"_stderr": err[-2000:], "_rc": p.returncode}


def router_cmd(topo: Topology, trace: str, share: float, delay_ms: float, offset_s: float,
               duration_s: float, log: Path, extra: list[str] | None = None,
               time_scale: float = 1.0) -> list[str]:
    """argv of the router inside the topology's router namespace."""
    return py_cmd(topo.router, "adaptslam.cli", "netem", "run", "--up", trace, "--down", trace,
                  "--dev-if", topo.dev_if, "--edge-if", topo.edge_if,
                  "--link-scale", str(share), "--delay-ms", str(delay_ms),
                  "--offset-s", str(offset_s), "--time-scale", str(time_scale),
                  "--duration", str(duration_s),
                  "--interval-log", str(log), *(extra or []))


def read_records(log: Path, direction: str = "up") -> list[dict[str, Any]]:
    """Interval records of one direction from a router's --interval-log."""
    if not log.exists():
        return []
    recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    return [r for r in recs if r.get("direction") == direction]


def evaluate_intervals(records: list[dict[str, Any]], trace: Trace, share: float,
                       t0_wall: float, t1_wall: float) -> dict[str, Any]:
    """Per-interval delivered bytes vs share × trace bytes, for records inside [t0, t1].

    Only whole trace intervals count (a record must start where its trace interval
    starts); outage intervals are reported as bytes leaked, not as relative errors.
    """
    errs, got, want, late_ms, leaked = [], 0.0, 0.0, [], 0
    for r in records:
        if r["wall_start"] < t0_wall or r["wall_end"] > t1_wall or r["interval"] is None:
            continue
        i = int(r["interval"])
        start_in_trace = r["trace_t_start"] % trace.duration_s
        if abs(start_in_trace - trace.starts_s[i]) > 1e-3 or not np.isfinite(r["trace_t_end"]):
            continue
        nominal = share * trace.bytes_between(r["trace_t_start"], r["trace_t_end"])
        late_ms.append(abs(r["window_s"] - (r["trace_t_end"] - r["trace_t_start"])) * 1e3)
        if r["trace_bps"] == 0:
            leaked += r["bytes"]
            continue
        errs.append(abs(r["bytes"] - nominal) / nominal * 100.0)
        got += r["bytes"]
        want += nominal
    if not errs:
        return {"intervals": 0}
    e = np.array(errs)
    return {
        "intervals": len(errs), "mean_abs_err_pct": float(e.mean()),
        "p95_abs_err_pct": float(np.percentile(e, 95)), "max_abs_err_pct": float(e.max()),
        "utilisation": got / want, "delivered_bytes": got, "trace_bytes": want,
        "outage_bytes_leaked": leaked,
        "window_timing_err_ms_p95": float(np.percentile(late_ms, 95)),
    }


def measure_delay(topo: Topology, count: int = 15) -> dict[str, Any]:
    """Idle one-way delays (both directions) and RTT with the UDP probe, ms."""
    echo = _spawn(py_cmd(topo.receiver, "netem.probes", "udp-echo", "--port", "5202"))
    try:
        p = subprocess.run(py_cmd(topo.sender, "netem.probes", "udp-probe", "--dst",
                                  RECEIVER_IP, "--port", "5202", "--count", str(count)),
                           capture_output=True, text=True, timeout=60)
        res = json.loads(p.stdout.strip().splitlines()[-1])
    finally:
        _finish(echo)
    up, down = res["one_way_up_ms"], res["one_way_down_ms"]
    return {"one_way_up_ms_median": float(np.median(up)) if up else None,
            "one_way_down_ms_median": float(np.median(down)) if down else None,
            "one_way_ms_p95": float(np.percentile(up + down, 95)) if up else None,
            "rtt_ms_median": float(np.median(res["rtt_ms"])) if up else None,
            "probes_lost": res["lost"]}


def measure_tcp(topo: Topology, trace_name: str, share: float, delay_ms: float,
                duration_s: float, offset_s: float, workdir: Path,
                with_delay: bool = True, time_scale: float = 1.0) -> dict[str, Any]:
    """Router + (delay probe) + one bulk TCP flow; per-interval fidelity."""
    from netem.cli import load_link_trace

    log = workdir / f"tcp-{share}-{offset_s}.jsonl"
    log.unlink(missing_ok=True)
    total = duration_s + WARMUP_S + (6.0 if with_delay else 2.0)
    router = _spawn(router_cmd(topo, trace_name, share, delay_ms, offset_s, total + 5, log,
                               time_scale=time_scale))
    try:
        ready_wall = time.monotonic()
        path = json.loads(router.ready_line)["path"]  # type: ignore[attr-defined]
        delay = measure_delay(topo) if with_delay else {}
        sink = _spawn(py_cmd(topo.receiver, "netem.probes", "tcp-sink", "--port", "5201"))
        t_bulk = time.monotonic()
        bulk = subprocess.run(py_cmd(topo.sender, "netem.probes", "tcp-bulk", "--dst",
                                     RECEIVER_IP, "--port", "5201", "--duration",
                                     str(duration_s + WARMUP_S)),
                              capture_output=True, text=True, timeout=duration_s + 90)
        t_end = t_bulk + duration_s + WARMUP_S
        sink_res = _finish(sink, term=False)
    finally:
        rres = _finish(router)
    trace = load_link_trace(trace_name, time_scale, offset_s)
    recs = read_records(log)
    ev = evaluate_intervals(recs, trace, share, t_bulk + WARMUP_S, t_end)
    bulk_res = json.loads(bulk.stdout.strip().splitlines()[-1]) if bulk.stdout.strip() else {}
    egress = sum(r["bytes"] for r in recs if r["wall_start"] >= ready_wall)
    return {**ev, **delay, "tcp_app_bytes": sink_res.get("bytes"), "egress_bytes": egress,
            "tcp_cc": bulk_res.get("cc"), "path": path,
            "router_stderr_tail": rres.get("_stderr", "")[-300:],
            "records": recs}


def measure_cpu_peak(topo: Topology, trace_name: str, share: float, delay_ms: float,
                     workdir: Path, time_scale: float = 1.0) -> dict[str, Any]:
    """Router CPU (cores) in the trace's highest-capacity interval, bulk TCP saturating it."""
    from traces import load_trace

    tr = load_trace(trace_name)
    peak = int(np.argmax(tr.bps))
    offset = max(0.0, float(tr.starts_s[peak]) - WARMUP_S - 1.0)
    res = measure_tcp(topo, trace_name, share, delay_ms, 4.0 / time_scale, offset, workdir,
                      with_delay=False, time_scale=time_scale)
    at_peak = [r for r in res["records"] if r["interval"] is not None
               and abs(r["trace_t_start"] * time_scale + offset - tr.starts_s[peak]) < 0.01]
    return {"peak_interval": peak,
            "peak_mbps": float(tr.bps[peak] * share * time_scale / 1e6),
            "router_cpu_cores": at_peak[0]["cpu_cores"] if at_peak else None,
            "softirq_cores_machine_at_peak": at_peak[0].get("softirq_cores_machine")
            if at_peak else None}


def measure_zenoh(topo: Topology, trace_name: str, share: float, delay_ms: float,
                  duration_s: float, msg_bytes: int, workdir: Path,
                  time_scale: float = 1.0, drain_s: float = 3.0) -> dict[str, Any]:
    """Zenoh BLOCK publisher (sender ns) → subscriber (receiver ns) through the router;
    `drain_s` after the publisher ends for in-flight messages to arrive."""
    from netem.cli import load_link_trace

    log = workdir / f"zenoh-{share}.jsonl"
    log.unlink(missing_ok=True)
    router = _spawn(router_cmd(topo, trace_name, share, delay_ms, 0.0, duration_s + 15, log,
                               time_scale=time_scale))
    ep = f"tcp/{RECEIVER_IP}:7447"
    try:
        sub = _spawn(py_cmd(topo.receiver, "netem.probes", "zsub", "--listen", ep))
        pub = subprocess.run(py_cmd(topo.sender, "netem.probes", "zpub", "--connect", ep,
                                    "--size", str(msg_bytes), "--duration", str(duration_s)),
                             capture_output=True, text=True, timeout=duration_s + 60)
        time.sleep(drain_s)   # let in-flight messages arrive
        sres = _finish(sub)
    finally:
        _finish(router)
    pres = json.loads(pub.stdout.strip().splitlines()[-1]) if pub.stdout.strip() else {}
    arr = sres.get("arrivals", [])
    recs = read_records(log)
    if len(arr) < 4 or not recs:
        return {"zenoh_error": f"too few messages ({len(arr)}): {pub.stderr[-500:]}"}
    trace = load_link_trace(trace_name, time_scale, 0.0)
    full = [r for r in recs if np.isfinite(r["trace_t_end"]) and r["interval"] is not None]
    w0 = float(np.median([r["wall_end"] - r["trace_t_end"] for r in full]))  # wall at trace 0
    t_arr = np.array([a[0] for a in arr])
    # steady window: arrivals after the warm-up until the publisher stopped; the rate is
    # (k - 1) messages over first→last arrival (no ±1-message quantisation)
    sel = t_arr[(t_arr > t_arr[0] + WARMUP_S) & (t_arr <= pres.get("t1", t_arr[-1]))]
    if sel.size < 3:
        return {"zenoh_error": f"too few messages in the steady window ({sel.size})"}
    a_wall, b_wall = float(sel[0]), float(sel[-1])
    n = sel.size - 1
    trace_bytes = share * trace.bytes_between(a_wall - w0, b_wall - w0)
    expected = trace_bytes * TCP_PAYLOAD_SHARE / (msg_bytes + ZENOH_MSG_OVERHEAD)
    egress = sum(r["bytes"] for r in recs)
    tcp = next((json.loads(line) for line in log.read_text().splitlines()
                if '"tcp_egress"' in line and '"dir": "up"' in line), {})
    uniq = tcp.get("unique_payload_bytes")
    return {
        "zenoh_app_over_unique_tcp_payload": len(arr) * msg_bytes / uniq if uniq else None,
        "zenoh_retransmitted_fraction": (tcp["dup_payload_bytes"] / tcp["tcp_payload_bytes"]
                                         if tcp.get("tcp_payload_bytes") else None),
        "zenoh_msgs_per_s": n / (b_wall - a_wall), "zenoh_expected_msgs_per_s":
            expected / (b_wall - a_wall),
        "zenoh_rate_err_pct": (n / expected - 1.0) * 100.0 if expected > 0 else None,
        "zenoh_published": pres.get("published"), "zenoh_received": sres.get("received"),
        "zenoh_lost": (pres.get("published", 0) - sres.get("received", 0)),
        "zenoh_in_order": sres.get("in_order"),
        "zenoh_app_over_egress_bytes": len(arr) * msg_bytes / egress if egress else None,
    }


def run_fidelity(args: argparse.Namespace) -> dict[str, Any]:
    """The whole benchmark for one trace and link scale (see the module docstring)."""
    reason = netns_available()
    if reason:
        raise ValueError(f"netem fidelity: {reason}")
    cleanup_stale()
    share, delay_ms = float(args.link_scale), float(args.delay_ms)
    ts = float(getattr(args, "time_scale", 1.0))
    out: dict[str, Any] = {"trace": args.trace, "link_scale": share, "time_scale": ts,
                           "delay_ms_configured": delay_ms, "duration_s": args.duration}
    with tempfile.TemporaryDirectory(prefix="netem-fid-") as td, Topology.new() as topo:
        wd = Path(td)
        tcp = measure_tcp(topo, args.trace, share, delay_ms, args.duration, args.offset_s, wd,
                          time_scale=ts)
        tcp.pop("records")
        out.update(tcp)
        out["delay_ms_measured"] = out.pop("one_way_up_ms_median", None)
        if not getattr(args, "no_cpu_peak", False):
            out.update(measure_cpu_peak(topo, args.trace, share, delay_ms, wd, ts))
        if getattr(args, "zenoh", False):
            out.update(measure_zenoh(topo, args.trace, share, delay_ms, args.zenoh_duration,
                                     args.msg_bytes, wd, ts))
    out.pop("router_stderr_tail", None)
    return out


TARGETS = {"mean_abs_err_pct": 1.5, "p95_abs_err_pct": 4.0, "utilisation": 0.98,
           "delay_err_ms": 2.0, "zenoh_rate_err_pct": 2.0}


def targets_met(r: dict[str, Any]) -> dict[str, bool | None]:
    """Which issue-6 targets one fidelity result meets."""
    d = r.get("delay_ms_measured")
    z = r.get("zenoh_rate_err_pct")
    return {
        "mean_abs_err_pct": r.get("mean_abs_err_pct", 1e9) <= TARGETS["mean_abs_err_pct"],
        "p95_abs_err_pct": r.get("p95_abs_err_pct", 1e9) <= TARGETS["p95_abs_err_pct"],
        "utilisation": r.get("utilisation", 0) >= TARGETS["utilisation"],
        "delay": None if d is None else abs(d - r["delay_ms_configured"]) <= 2.0,
        "zenoh_rate": None if z is None else abs(z) <= TARGETS["zenoh_rate_err_pct"],
        "zenoh_lost": None if "zenoh_lost" not in r else r["zenoh_lost"] == 0,
    }


def bench(args: argparse.Namespace) -> dict[str, Any]:
    """`adaptslam bench netem [--quick]`: foot1 at link scale 1 and 0.05 (SLAM share)."""
    quick = bool(getattr(args, "quick", False))
    res: dict[str, Any] = {"quick": quick}
    for scale in (1.0, 0.05):
        a = argparse.Namespace(trace="foot1", duration=10.0 if quick else 30.0, zenoh=True,
                               zenoh_duration=8.0 if quick else 12.0, msg_bytes=40_000,
                               link_scale=scale, time_scale=1.0, delay_ms=20.0, offset_s=0.0,
                               no_cpu_peak=quick and scale != 1.0)
        r = run_fidelity(a)
        r["targets_met"] = targets_met(r)
        res[f"scale_{scale:g}"] = r
    if not getattr(args, "json", False):
        for k, v in res.items():
            if isinstance(v, dict):
                print(f"== {k}\n{format_table(v)}")
    return res


def format_table(r: dict[str, Any]) -> str:
    """Human-readable summary of one fidelity result."""
    keys = ["trace", "link_scale", "path", "intervals", "mean_abs_err_pct", "p95_abs_err_pct",
            "max_abs_err_pct", "utilisation", "delay_ms_configured", "delay_ms_measured",
            "rtt_ms_median", "router_cpu_cores", "peak_mbps", "zenoh_msgs_per_s",
            "zenoh_expected_msgs_per_s", "zenoh_rate_err_pct", "zenoh_lost", "zenoh_in_order"]
    lines = []
    for k in keys:
        if k in r:
            v = r[k]
            lines.append(f"{k:28} {v:.4g}" if isinstance(v, float) else f"{k:28} {v}")
    return "\n".join(lines)
