"""Collector on a real Zenoh session (loopback): malformed telemetry is counted and ignored,
valid telemetry becomes an evaluated run (store rows, report, run.rrd) on the run-end event."""

from __future__ import annotations

import time
from pathlib import Path

import msgpack
import pytest
from eval_fixtures import euroc_groundtruth, free_tcp_port

from evaluation.collector import Collector
from evaluation.store import ResultsStore
from evaluation.synthetic import synthetic_telemetry
from wire import keys
from wire.schemas import Telemetry, encode_telemetry
from wire.session import open_session

pytestmark = pytest.mark.integration


def _garbage() -> list[tuple[str, bytes]]:
    good = Telemetry("device", "dev0", "latency", 1.0, 1.7e9, {"stage": "tracking", "ms": 3.0})
    obj = good.to_obj()
    wrong_version = msgpack.packb({**obj, "v": 99})
    missing_key = msgpack.packb({**obj, "payload": {"stage": "tracking"}})
    bad_role = msgpack.packb({**obj, "role": "toaster"})
    k = keys.telemetry("device", "dev0", "latency")
    return [
        (k, b"\x00\x01garbage"),
        (k, b"\xc1"),                                     # reserved msgpack byte
        (k, msgpack.packb([1, 2, 3])),                    # not a map
        (k, wrong_version), (k, missing_key), (k, bad_role),
        (keys.telemetry("edge", "dev0", "latency"), encode_telemetry(good)),  # key mismatch
    ]


def test_collector_counts_malformed_and_evaluates_run(tmp_path: Path) -> None:
    import zenoh

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    sub_session = open_session([ep], [])
    pub_session = open_session([], [ep])
    gt = euroc_groundtruth("V1_01_easy")
    recs = synthetic_telemetry(gt, duration_s=8.0, seed=5, lost_frames=(40, 45))
    db = tmp_path / "results.sqlite"
    col = Collector(sub_session, tmp_path / "results", db=db, rrd=True).start()
    pubs: dict[str, object] = {}
    try:
        def pub(key: str):
            if key not in pubs:
                pubs[key] = pub_session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE)
            return pubs[key]

        probe = pub(keys.telemetry("device", "dev0", "run"))
        deadline = time.monotonic() + 10
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        assert probe.matching_status.matching, "subscriber never matched"
        garbage = _garbage()
        for i, r in enumerate(recs):
            if i % 50 == 0 and garbage:                    # interleave the bad messages
                key, data = garbage.pop()
                pub(key).put(data)
            pub(keys.telemetry(r.role, r.device_id, r.kind)).put(encode_telemetry(r))
        assert not garbage
        results = col.wait_runs(1, timeout_s=30)
    finally:
        col.close()
        for p in pubs.values():
            p.undeclare()
        pub_session.close()
        sub_session.close()
    assert col.malformed.count == len(_garbage())
    assert col.received == len(recs) + len(_garbage())
    assert len(results) == 1
    res = results[0]
    out = Path(res["out_dir"])
    assert res["status"] == "complete"
    for name in ("report.md", "run.rrd", "telemetry.jsonl", "summary.json", "link.png",
                 "trajectory.png"):
        assert (out / name).is_file(), name
    with ResultsStore(db) as st:
        m = st.metrics(res["run_id"])
        assert m["telemetry_malformed"][0] == len(_garbage())
        assert m["telemetry_records"][0] == len(recs)
        assert m["ate_rmse"][0] < 0.2 and m["tracking_loss_episodes"][0] == 1
        assert m["kf_latency.e2e.n"][0] > 0 and m["capacity_up_mean"][0] > 0   # edge, netem
        assert st.get_run(res["run_id"])["policy"] == "adaptslam"


def test_collector_incomplete_run_on_timeout(tmp_path: Path) -> None:
    col = Collector(session=None, out_root=tmp_path, db=None, rrd=False)
    gt = euroc_groundtruth("V1_01_easy")
    recs = [r for r in synthetic_telemetry(gt, duration_s=3.0, seed=1)
            if not (r.kind == "run" and r.payload.get("event") == "end")]
    for r in recs:
        col.on_bytes(keys.telemetry(r.role, r.device_id, r.kind), encode_telemetry(r))
    col.on_bytes("telemetry/device/dev0/pose", b"")
    done = col.wait_runs(1, timeout_s=0.3)
    assert len(done) == 1 and done[0]["status"] == "incomplete"
    assert col.malformed.count == 1


def test_evaluate_cli_exits_after_run_end(tmp_path: Path) -> None:
    import subprocess
    import sys

    from wire.telemetry import ZenohTelemetrySink

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    exe = Path(sys.executable).with_name("adaptslam")
    proc = subprocess.Popen([str(exe), "evaluate", "--listen", ep, "--out", str(tmp_path),
                             "--until-run-end", "--timeout", "60", "--no-rrd"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        session = open_session([], [ep])
        sink = ZenohTelemetrySink(session, "device", "dev0")
        gt = euroc_groundtruth("V1_01_easy")
        recs = [r for r in synthetic_telemetry(gt, duration_s=4.0, seed=2) if r.role == "device"]
        probe = session.declare_publisher(keys.telemetry("device", "dev0", "run"))
        deadline = time.monotonic() + 20
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        probe.put(b"not telemetry")
        for r in recs:
            sink.emit(r.kind, r.seq_time_s, r.payload)
            time.sleep(0.0005)
        out, _ = proc.communicate(timeout=60)
        session.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "1 malformed" in out
    runs = [d for d in tmp_path.iterdir() if d.is_dir()]
    assert len(runs) == 1 and (runs[0] / "report.md").is_file()
    assert (tmp_path / "results.sqlite").is_file()


def test_evaluate_cli_on_sigterm_evaluates_a_run_that_never_ended(tmp_path: Path) -> None:
    """The run's end record never arrives (the device's session died first): `docker stop`
    (SIGTERM) makes the evaluation write the run as incomplete from every record it got,
    instead of waiting out its timeout and being killed with nothing written."""
    import signal
    import subprocess
    import sys

    from wire.telemetry import ZenohTelemetrySink

    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    exe = Path(sys.executable).with_name("adaptslam")
    proc = subprocess.Popen([str(exe), "evaluate", "--listen", ep, "--out", str(tmp_path),
                             "--until-run-end", "--timeout", "600", "--no-rrd"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        session = open_session([], [ep])
        sink = ZenohTelemetrySink(session, "device", "dev0")
        probe = session.declare_publisher(keys.telemetry("device", "dev0", "run"))
        deadline = time.monotonic() + 20
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        gt = euroc_groundtruth("V1_01_easy")
        recs = [r for r in synthetic_telemetry(gt, duration_s=3.0, seed=3) if r.role == "device"
                and not (r.kind == "run" and r.payload.get("event") == "end")]
        for r in recs:
            sink.emit(r.kind, r.seq_time_s, r.payload)
            time.sleep(0.0005)
        sink.linger(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        session.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert time.monotonic() - t0 < 30, "SIGTERM did not end the wait"
    assert "incomplete" in out, out
    runs = [d for d in tmp_path.iterdir() if d.is_dir()]
    assert len(runs) == 1 and (runs[0] / "report.md").is_file(), out
    n_poses = sum(1 for r in recs if r.kind == "pose")
    lines = (runs[0] / "telemetry.jsonl").read_text().splitlines()
    # every pose that arrived is in the run (telemetry is DROP: loopback may lose a few)
    assert sum('"pose"' in ln for ln in lines) >= 0.95 * n_poses
