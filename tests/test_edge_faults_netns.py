"""Issue 5 faults (a) and (b) through real network namespaces: device — netem router — edge.

The device (tests/netns_device.py: real keyframes, the real Uploader, a Zenoh data session)
runs in the sender namespace, `adaptslam edge` in the receiver namespace, and the real router
(`adaptslam netem run`, HTB + delay stage) between them replays
  * the real foot3 trace from 429.8 s, so its 4-s outage (444.8–448.8 s) starts 15 s in;
  * a trace with a 30-s outage (longer than Zenoh's 10-s lease: the session breaks and
    reconnects through the router).
Checked: keyframes kept being registered during the outage, no ack crossed the dead link,
afterwards every keyframe is acknowledged exactly once (acked id set == sent id set, the
edge applied each id once: its map holds n keyframes), and the figures are printed. Fault (b):
the edge is SIGKILLed mid-run and restarted on its store, across the same topology.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netem.fidelity import _finish, _spawn, read_records
from netem.nsutil import RECEIVER_IP, Topology, netns_available, ns_cmd, py_cmd

pytestmark = [pytest.mark.netns, pytest.mark.integration]
_reason = netns_available()
if _reason:
    pytestmark.append(pytest.mark.skip(reason=f"network namespaces unavailable: {_reason}"))
ROOT = Path(__file__).resolve().parent.parent
EDGE_EP = f"tcp/{RECEIVER_IP}:7447"



def start_edge(topo: Topology, store: Path) -> subprocess.Popen:
    p = subprocess.Popen(py_cmd(topo.receiver, "adaptslam.cli", "edge", "--listen", EDGE_EP,
                                "--store", str(store)),
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    assert p.stdout is not None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if "edge ready" in line:
            return p
        if p.poll() is not None:
            raise RuntimeError(f"edge exited early: {line}{p.stdout.read()}")
    p.kill()
    raise RuntimeError("edge not ready in 30 s")


def run_case(topo: Topology, tmp_path: Path, trace: str, offset_s: float, period_s: float,
             wait_s: float, first_kf_s: float = 9.0, kill_edge_at: float | None = None,
             ) -> tuple[dict, tuple[float, float] | None]:
    """Router, edge and device; the device registers its first keyframe `first_kf_s` after
    the router started (its trace clock), whatever its own start-up took. `kill_edge_at`:
    SIGKILL the edge that many s after the router started and restart it 3 s later on the
    same store (fault b)."""
    log = tmp_path / "intervals.jsonl"
    router = _spawn(py_cmd(topo.router, "adaptslam.cli", "netem", "run", "--up", trace,
                           "--down", trace, "--offset-s", str(offset_s), "--link-scale", "0.1",
                           "--delay-ms", "10", "--dev-if", topo.dev_if, "--edge-if",
                           topo.edge_if, "--interval-log", str(log)))
    t_router = time.monotonic()
    edges = [start_edge(topo, tmp_path / "edge.sqlite")]
    try:
        dev = subprocess.Popen(ns_cmd(topo.sender, sys.executable,
                                      str(ROOT / "tests" / "netns_device.py"), "--connect",
                                      EDGE_EP, "--period", str(period_s), "--wait", str(wait_s),
                                      "--start-at", str(t_router + first_kf_s)),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        if kill_edge_at is not None:
            time.sleep(max(0.0, t_router + kill_edge_at - time.monotonic()))
            edges[0].kill()
            edges[0].wait(10)
            time.sleep(3.0)
            edges.append(start_edge(topo, tmp_path / "edge.sqlite"))
        out, err = dev.communicate(timeout=wait_s + 120)
    finally:
        for e in edges:
            if e.poll() is None:
                e.terminate()
                e.wait(10)
        _finish(router)
    assert dev.returncode == 0, err[-2000:]
    res = json.loads(out.strip().splitlines()[-1])
    dead = [r for r in read_records(log) if r["trace_bps"] == 0]
    if not dead:
        return res, None
    return res, (min(r["wall_start"] for r in dead), max(r["wall_end"] for r in dead))


def check(res: dict, outage: tuple[float, float] | None, label: str) -> None:
    assert outage is not None, "the router logged no outage interval"
    ids, acked = res["ids"], res["acked"]
    reg = {int(k): v for k, v in res["registered_at"].items()}
    ack = {int(k): v for k, v in res["acked_at"].items()}
    w0, w1 = outage
    during = [k for k, t in reg.items() if w0 <= t <= w1]
    acks_inside = [k for k, t in ack.items() if w0 + 0.5 <= t <= w1]
    lag = max(ack.values()) - w1
    d = res["edge"]["devices"]["dev0"]
    print(f"\nfault (a) {label}: outage {w1 - w0:.1f} s; {len(during)} keyframes registered "
          f"during it, {len(acks_inside)} acks inside it; after recovery {len(acked)}/{len(ids)} "
          f"acked, last ack {lag:.1f} s after the link returned; resent {res['resent']}, "
          f"resend timeouts {res['retx_timeouts']}, edge duplicates received "
          f"{res['edge']['duplicates']} (applied once: map holds {d['n_kf']})")
    assert during, "the device registered no keyframe during the outage"
    assert acks_inside == [], acks_inside            # nothing crossed the dead link
    assert acked == sorted(ids)                      # zero lost
    assert d["n_kf"] == len(ids)                     # each applied exactly once
    assert res["edge"]["rejected"] == 0 and res["edge"]["handler_errors"] == 0


def test_foot3_4s_outage_through_netem(topo: Topology, tmp_path: Path) -> None:
    res, outage = run_case(topo, tmp_path, "foot3", 429.8, 1.0, 60)
    assert 3.5 <= outage[1] - outage[0] <= 4.5
    check(res, outage, "foot3 4 s")


def test_30s_outage_through_netem(topo: Topology, tmp_path: Path) -> None:
    trace = tmp_path / "out30.csv"
    trace.write_text("t_s,mbps\n0,20\n15,0\n45,20\n300,20\n")
    res, outage = run_case(topo, tmp_path, str(trace), 0.0, 2.0, 90)
    assert 29.5 <= outage[1] - outage[0] <= 30.5
    check(res, outage, "30 s")


def test_edge_sigkill_and_restart_through_netem(topo: Topology, tmp_path: Path) -> None:
    """Fault (b) across namespaces: the edge is SIGKILLed 14 s in (keyframes still coming),
    restarted 3 s later on its store; the device resynchronises from its acked map version."""
    trace = tmp_path / "const.csv"
    trace.write_text("t_s,mbps\n0,20\n300,20\n")
    res, _ = run_case(topo, tmp_path, str(trace), 0.0, 1.0, 60, kill_edge_at=14.0)
    ids, st = res["ids"], res["edge"]
    d = st["devices"]["dev0"]
    print(f"\nfault (b) SIGKILL through netem: {len(res['acked'])}/{len(ids)} acked, edge "
          f"reloaded {st['devices_loaded']} device(s), map holds {d['n_kf']}, version "
          f"{d['version']}, resent {res['resent']}, duplicates received {st['duplicates']}")
    assert res["acked"] == sorted(ids) and d["n_kf"] == len(ids)
    assert st["devices_loaded"] == 1 and st["handler_errors"] == 0
