"""Router integration in real network namespaces (root + `ip netns`; skipped otherwise).

Each test builds its own sender/router/receiver namespaces (unique names, always deleted)
and runs the real router (`adaptslam netem run`) with small CSV traces.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from netem.fidelity import _finish, _spawn, read_records
from netem.nsutil import RECEIVER_IP, Topology, netns_available, ns_cmd, py_cmd
from traces import read_csv

pytestmark = [pytest.mark.netns, pytest.mark.integration]
_reason = netns_available()
if _reason:
    pytestmark.append(pytest.mark.skip(reason=f"network namespaces unavailable: {_reason}"))



def csv_trace(tmp_path: Path, rows: list[tuple[float, float]], name: str = "t.csv") -> Path:
    p = tmp_path / name
    p.write_text("t_s,mbps\n" + "".join(f"{t},{m}\n" for t, m in rows))
    return p


def router(topo: Topology, trace: Path | str, log: Path, *extra: str) -> subprocess.Popen:
    return _spawn(py_cmd(topo.router, "adaptslam.cli", "netem", "run", "--up", str(trace),
                         "--down", str(trace), "--dev-if", topo.dev_if, "--edge-if",
                         topo.edge_if, "--interval-log", str(log), *extra))


def probe(topo_ns: str, *args: str, timeout: float = 60) -> dict:
    p = subprocess.run(py_cmd(topo_ns, "netem.probes", *args), capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, p.stderr[-1000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_shaped_transfer_takes_trace_time_and_outage_stalls(topo: Topology,
                                                            tmp_path: Path) -> None:
    # 8 Mbit/s for 2 s, outage 1.5 s, then 16 Mbit/s
    rows = [(0, 8.0), (2.0, 0.0), (3.5, 16.0), (13.5, 16.0)]
    tr = read_csv(csv_trace(tmp_path, rows))
    log = tmp_path / "il.jsonl"
    sink = _spawn(py_cmd(topo.receiver, "netem.probes", "tcp-sink", "--check"))
    r = router(topo, tmp_path / "t.csv", log, "--delay-ms", "5", "--no-loop")
    t_start = time.monotonic()    # router's trace clock started just before "ready"
    nbytes = 5_000_000
    bulk = probe(topo.sender, "tcp-bulk", "--dst", RECEIVER_IP, "--bytes", str(nbytes))
    s = _finish(sink, term=False)
    _finish(r)
    assert s["bytes"] == nbytes and s["order_ok"]
    # time the trace implies for the payload (frames carry 1448 of 1514 bytes)
    t0 = bulk["t0"] - t_start
    need = nbytes / (1448 / 1514)
    t = t0
    while tr.bytes_between(t0, t) < need:
        t += 0.01
    implied = t - t0
    took = s["t_last"] - bulk["t0"]
    assert implied > 3.5                       # the transfer spans the outage
    assert took == pytest.approx(implied, abs=0.4), (took, implied)
    # outage: (almost) nothing crosses; afterwards the transfer resumes
    samples = [(ts - t_start, b) for ts, b in s["samples"]]
    during = [b for ts, b in samples if 2.3 <= ts <= 3.4]
    assert during and during[-1] - during[0] <= 3 * 1514
    assert samples[-1][1] - during[-1] > 1_000_000
    out = [x for x in read_records(log) if x["trace_bps"] == 0]
    # the router's own count for the outage interval may include the frames HTB dequeued
    # while the rate change was landing: ≤ 10 ms at the previous 8 Mbit/s + one frame
    # (4 frames were counted once in a clean-clone CI run, 3 before); the receiver-side
    # check above stays strict
    assert out and out[0]["bytes"] <= 8e6 / 8 * 0.010 + 1514, out[0]


def test_order_preserved_through_delay_stage(topo: Topology, tmp_path: Path) -> None:
    log = tmp_path / "il.jsonl"
    sink = _spawn(py_cmd(topo.receiver, "netem.probes", "udp-sink", "--port", "5300"))
    r = router(topo, csv_trace(tmp_path, [(0, 30.0)]), log, "--delay-ms", "10")
    flood = probe(topo.sender, "udp-flood", "--dst", RECEIVER_IP, "--port", "5300",
                  "--count", "3000", "--pps", "2000", "--size", "1000")
    time.sleep(0.3)
    res = _finish(sink)
    _finish(r)
    assert flood["sent"] == 3000
    assert res["received"] == 3000 and res["in_order"]


def test_random_loss(topo: Topology, tmp_path: Path) -> None:
    sink = _spawn(py_cmd(topo.receiver, "netem.probes", "udp-sink", "--port", "5301"))
    r = router(topo, csv_trace(tmp_path, [(0, 30.0)]), tmp_path / "il.jsonl",
               "--delay-ms", "2", "--loss", "0.3")
    probe(topo.sender, "udp-flood", "--dst", RECEIVER_IP, "--port", "5301", "--count", "1500",
          "--pps", "3000", "--size", "500")
    time.sleep(0.2)
    res = _finish(sink)
    _finish(r)
    assert 0.62 * 1500 <= res["received"] <= 0.78 * 1500 and res["in_order"]


def test_garbage_trace_rejected_at_load(topo: Topology, tmp_path: Path) -> None:
    bad = tmp_path / "bad.log"
    bad.write_text("1453112088291 710 51.04 3.72 994124 710\n1453112089290 1709 51.04 x 33 999\n")
    p = subprocess.run(py_cmd(topo.router, "adaptslam.cli", "netem", "run", "--up", str(bad),
                              "--down", "foot1", "--dev-if", topo.dev_if, "--edge-if",
                              topo.edge_if), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert f"{bad}:2:" in p.stderr and "field 4" in p.stderr
    qd = subprocess.run(ns_cmd(topo.router, "tc", "qdisc", "show", "dev", topo.edge_if),
                        capture_output=True, text=True).stdout
    assert "htb" not in qd   # nothing was installed


def test_survives_interface_down_and_fails_closed_when_stage_dies(topo: Topology,
                                                                   tmp_path: Path) -> None:
    log = tmp_path / "il.jsonl"
    r = router(topo, csv_trace(tmp_path, [(0, 20.0), (1, 10.0)]), log, "--delay-ms", "15")
    subprocess.run(ns_cmd(topo.router, "ip", "link", "set", topo.edge_if, "down"), check=True)
    time.sleep(1.5)
    subprocess.run(ns_cmd(topo.router, "ip", "link", "set", topo.edge_if, "up"), check=True)
    time.sleep(1.0)
    assert r.poll() is None, "router died when an interface went down"
    # the edge-side veth vanishes and comes back (e.g. a container restarted): re-installed
    subprocess.run(ns_cmd(topo.router, "ip", "link", "del", topo.edge_if), check=True)
    time.sleep(1.2)
    subprocess.run(["ip", "link", "add", "r0", "netns", topo.receiver, "type", "veth", "peer",
                    "name", topo.edge_if, "netns", topo.router], check=True)
    for ns, dev, addr in ((topo.router, topo.edge_if, "10.77.2.1/24"),
                          (topo.receiver, "r0", "10.77.2.2/24")):
        subprocess.run(["ip", "-n", ns, "addr", "add", addr, "dev", dev], check=True)
        subprocess.run(["ip", "-n", ns, "link", "set", dev, "up"], check=True)
    subprocess.run(["ip", "-n", topo.receiver, "route", "add", "default", "via", "10.77.2.1"],
                   check=True)
    time.sleep(2.0)
    assert r.poll() is None, "router died when an interface was re-created"
    qd = subprocess.run(ns_cmd(topo.router, "tc", "qdisc", "show", "dev", topo.edge_if),
                        capture_output=True, text=True).stdout
    assert "htb" in qd, qd
    echo = _spawn(py_cmd(topo.receiver, "netem.probes", "udp-echo", "--port", "5202"))
    d = probe(topo.sender, "udp-probe", "--dst", RECEIVER_IP, "--port", "5202", "--count", "5")
    _finish(echo)
    assert len(d["one_way_up_ms"]) >= 4
    ow = sorted(d["one_way_up_ms"])
    assert ow[0] >= 14.9 and ow[len(ow) // 2] <= 17.0   # still delayed (never less than set)
    # kill the delay stage: the router must fail loudly and stop forwarding
    ps = subprocess.run(["pgrep", "-f", "-P", str(_child_pid(r)), "netem.delay"],
                        capture_output=True, text=True).stdout.split()
    assert ps, "delay stage not found"
    subprocess.run(["kill", "-9", ps[0]], check=True)
    out = _finish(r, term=False, timeout=10)
    assert r.returncode == 3 and "FATAL" in out["_stderr"]
    fwd = subprocess.run(ns_cmd(topo.router, "cat",
                                f"/proc/sys/net/ipv4/conf/{topo.edge_if}/forwarding"),
                         capture_output=True, text=True).stdout.strip()
    assert fwd == "0"


def _child_pid(p: subprocess.Popen) -> int:
    """pid of the router python (the Popen is `ip netns exec`, which execs it: same pid)."""
    return p.pid


def test_zenoh_capacity_query_and_seek(topo: Topology, tmp_path: Path) -> None:
    log = tmp_path / "il.jsonl"
    r = router(topo, csv_trace(tmp_path, [(0, 10.0), (5, 30.0), (10, 30.0)]), log,
               "--delay-ms", "5", "--link-scale", "0.5", "--mgmt-listen", "tcp/127.0.0.1:7448")
    q = probe(topo.router, "zquery", "--connect", "tcp/127.0.0.1:7448")
    assert q["capacity"]["up_bps"] == pytest.approx(10e6)
    assert q["capacity"]["applied_up_bps"] == pytest.approx(5e6)
    assert q["capacity"]["share"] == 0.5 and q["capacity"]["path"] in ("nfqueue", "kernel-netem")
    q2 = probe(topo.router, "zquery", "--connect", "tcp/127.0.0.1:7448", "--cmd", "seek",
               "--t-s", "4", "--duration", "1.5")
    assert q2["cmd_reply"]["ok"] and q2["capacity"]["up_bps"] == pytest.approx(10e6)
    # trace time 5 s (30 Mbit/s) is reached during the 1.5 s listen: capacity + bytes records
    assert q2["telemetry_kinds"].get("capacity", 0) >= 2
    assert q2["telemetry_kinds"].get("bytes", 0) >= 2
    q3 = probe(topo.router, "zquery", "--connect", "tcp/127.0.0.1:7448")
    assert q3["capacity"]["up_bps"] == pytest.approx(30e6)
    _finish(r)
    cls = subprocess.run(ns_cmd(topo.router, "tc", "qdisc", "show", "dev", topo.edge_if),
                         capture_output=True, text=True).stdout
    assert "htb" not in cls    # teardown removed the shaper


def test_zenoh_block_bytes_cross_the_router(topo: Topology, tmp_path: Path) -> None:
    """Zenoh (shm off) BLOCK publishing: rate = trace rate, no loss, in order, and the
    router's egress counters carry the application's bytes (+ TCP/IP/Ethernet headers)."""
    from netem.fidelity import measure_zenoh

    res = measure_zenoh(topo, str(csv_trace(tmp_path, [(0, 4.0)])), 1.0, 5.0, 6.0, 10_000,
                        tmp_path, drain_s=1.0)
    assert "zenoh_error" not in res, res
    assert res["zenoh_lost"] == 0 and res["zenoh_in_order"]
    assert abs(res["zenoh_rate_err_pct"]) < 3.0
    assert 0.94 <= res["zenoh_app_over_egress_bytes"] <= 0.965
    # the stream the receiver got (TCP payload first seen after the shaper) is the app's
    # bytes plus Zenoh's framing (< 1 % at 10 kB messages)
    assert 0.99 <= res["zenoh_app_over_unique_tcp_payload"] <= 1.0, res
