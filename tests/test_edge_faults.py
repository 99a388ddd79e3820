"""Fault cases with REAL processes: `adaptslam edge` as a subprocess, the device's uploader in
this process, Zenoh sessions on loopback TCP.

(a) link outage: the edge process is frozen (SIGSTOP) for 4 s while the device keeps producing
    keyframes; after SIGCONT every keyframe is acked exactly once.
(b) the edge is SIGKILLed mid-run and restarted on the same store; it reloads, the device
    resynchronises from its acked map version.
(c) 10 000 malformed messages on every subscribed key: all rejected and counted, then a valid
    keyframe is still acked.
(d) a device that goes silent is freed after the timeout.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from edge_helpers import edge_stats, free_port, micro_camera, micro_keyframes, start_edge

from device.uploader import Uploader
from wire import keys
from wire.codec import pack
from wire.schemas import encode
from wire.session import open_session
from wire.transport import ZenohEndpoint

pytestmark = pytest.mark.integration
CAPACITY_BPS = 4e6     # the loopback "link" the oracle reports: 500 kB/s


class Device:
    """The device side: a data session to the edge, the endpoint and the uploader."""

    def __init__(self, port: int, device_id: str = "dev0"):
        self.session = open_session([], [f"tcp/127.0.0.1:{port}"])
        self.ep = ZenohEndpoint(self.session, max_queue_bytes=1 << 20,
                                oracle=lambda: CAPACITY_BPS)
        self.t0 = time.monotonic()
        self.up = Uploader(self.ep, micro_camera(), device_id=device_id, window_s=0.2,
                           share=1.0, budget="oracle", policy_name="adaptslam",
                           clock=self.now, retx_s=2.0)

    def now(self) -> float:
        return time.monotonic() - self.t0

    def run(self, kfs, period_s: float = 0.1, during=None) -> None:
        for i, k in enumerate(kfs):
            self.up.on_keyframe(k)
            if during is not None:
                during(i)
            end = time.monotonic() + period_s
            while time.monotonic() < end:
                self.up.tick(self.now())
                time.sleep(0.02)

    def wait_all_acked(self, n: int, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.up.tick(self.now())
            if len(self.up.acked) == n and not self.up.in_flight:
                return True
            time.sleep(0.02)
        return False

    def wait_map(self, version: int, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.up.tick(self.now())
            if self.up.map_version >= version:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.ep.close()
        self.session.close()


@pytest.fixture
def edge(tmp_path):
    port = free_port()
    procs = []

    def start(*extra: str):
        p = start_edge(port, tmp_path / "edge.sqlite", *extra)
        procs.append(p)
        return p

    yield port, start
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.terminate()
            try:
                p.wait(5)
            except Exception:
                p.kill()


def _final_check(dev: Device, n: int) -> dict:
    assert dev.wait_all_acked(n, 20.0), (sorted(dev.up.acked), dev.up.in_flight)
    assert sorted(dev.up.acked) == list(range(n))             # zero lost
    st = edge_stats(dev.session)
    d = st["devices"]["dev0"]
    assert d["n_kf"] == n                                       # each applied exactly once
    assert st["rejected"] == 0 and st["handler_errors"] == 0
    assert dev.wait_map(d["version"], 10.0)
    return st


def test_outage_edge_frozen_4s(edge) -> None:
    port, start = edge
    proc = start()
    dev = Device(port)
    kfs = micro_keyframes()
    t_stop: list[float] = []

    def during(i: int) -> None:
        if i == 5:
            os.kill(proc.pid, signal.SIGSTOP)
            t_stop.append(time.monotonic())

    dev.run(kfs[:6], during=during)
    acked_at_stop = len(dev.up.acked)
    dev.run(kfs[6:], period_s=0.1)             # device keeps working during the outage
    time.sleep(max(0.0, 4.0 - (time.monotonic() - t_stop[0])))
    during_outage = len(dev.up.acked)
    os.kill(proc.pid, signal.SIGCONT)
    st = _final_check(dev, len(kfs))
    print(f"\nfault (a) 4 s outage: acked at stop {acked_at_stop}, during outage "
          f"{during_outage}, after {len(dev.up.acked)}/{len(kfs)}, edge duplicates "
          f"{st['duplicates']}, resent {dev.up.stats.resent}")
    assert during_outage <= acked_at_stop + 2      # nothing got through the frozen edge
    dev.close()


def test_edge_sigkill_and_restart(edge) -> None:
    port, start = edge
    proc = start()
    dev = Device(port)
    kfs = micro_keyframes()
    dev.run(kfs[:10])
    assert dev.wait_all_acked(10, 10.0)
    st = edge_stats(dev.session)
    v_before = st["devices"]["dev0"]["version"]
    assert dev.wait_map(v_before, 5.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait(5)
    dev.run(kfs[10:14])                    # the device keeps going while the edge is down
    start()
    dev.run(kfs[14:])
    st = _final_check(dev, len(kfs))
    print(f"\nfault (b) SIGKILL: version before {v_before}, after restart "
          f"{st['devices']['dev0']['version']}, device map version {dev.up.map_version}, "
          f"reloaded devices {st['devices_loaded']}, duplicates {st['duplicates']}")
    assert st["devices_loaded"] == 1 and st["devices"]["dev0"]["version"] >= v_before
    dev.close()


def test_10000_malformed_messages(edge) -> None:
    port, start = edge
    start()
    rng = np.random.default_rng(1)
    good_kf = micro_keyframes()[0]
    dev = Device(port)
    from device.upload_message import keyframe_message

    msg = keyframe_message(good_kf, {}, micro_camera(), "dev0")
    good = encode(msg)
    wrong = msg.to_obj()
    wrong["T_w_c"] = [1, 2, 3]
    kinds = [lambda: rng.bytes(int(rng.integers(1, 200))),
             lambda: good[: int(rng.integers(1, 2000))],
             lambda: pack({**msg.to_obj(), "v": 9}),
             lambda: pack(wrong),
             lambda: b"\x82\xa1v\x01\xa1t\xc6\xff\xff\xff\xf0"]
    import zenoh

    pubs = [dev.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
            for k in (keys.kf_up("dev0"), keys.map_ack("dev0"))]
    time.sleep(0.5)
    t0 = time.monotonic()
    for i in range(10_000):
        pubs[i % 2].put(kinds[i % len(kinds)]())
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        st = edge_stats(dev.session)
        if st["rx_msgs"] >= 10_000:
            break
        time.sleep(0.2)
    dt = time.monotonic() - t0
    assert st["rejected"] == 10_000 and st["stored"] == 0 and st["handler_errors"] == 0, st
    print(f"\nfault (c): 10000 malformed rejected in {dt:.1f} s: decode "
          f"{st['rejected_decode']}, version {st['rejected_version']}")
    dev.run([good_kf])
    assert dev.wait_all_acked(1, 10.0)                    # still serving
    assert edge_stats(dev.session)["stored"] == 1
    dev.close()


def test_silent_device_is_freed(edge) -> None:
    """Also checks the edge's telemetry on its management session (separate endpoint)."""
    from wire.schemas import decode_telemetry

    port, start = edge
    mport = free_port()
    start("--device-timeout", "2", "--mgmt-listen", f"tcp/127.0.0.1:{mport}")
    mgmt = open_session([], [f"tcp/127.0.0.1:{mport}"])
    tel: list = []
    sub = mgmt.declare_subscriber("telemetry/edge/**",
                                  lambda s: tel.append(decode_telemetry(s.payload.to_bytes())))
    dev = Device(port, "gone")
    dev.run(micro_keyframes()[:3])
    assert dev.wait_all_acked(3, 10.0)
    dev.ep.close()                                   # the device disappears
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10:
        st = edge_stats(dev.session)
        if st["devices_freed"] >= 1:
            break
        time.sleep(0.2)
    print(f"\nfault (d): device freed after {time.monotonic() - t0:.1f} s of silence "
          f"(timeout 2 s)")
    assert st["devices_freed"] == 1 and "gone" not in st["devices"]
    kinds = {(t.device_id, t.kind, t.payload.get("event") or t.payload.get("what")) for t in tel}
    assert ("gone", "kf_event", "received") in kinds and ("gone", "fault", "device_freed") in kinds
    sub.undeclare()
    mgmt.close()
    dev.session.close()


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("ADAPTSLAM_SLOW_TESTS") != "1",
                    reason="42 s real-process 30 s outage; set ADAPTSLAM_SLOW_TESTS=1 (the 30 s "
                           "case also runs in-process in test_edge_inproc.py)")
def test_outage_edge_frozen_30s(edge) -> None:
    """30 s with the edge frozen: longer than Zenoh's lease, so the transport closes and the
    device's session reconnects; unacked keyframes are resent and deduplicated."""
    port, start = edge
    proc = start()
    dev = Device(port)
    kfs = micro_keyframes()
    dev.run(kfs[:6])
    os.kill(proc.pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    acked_at_stop = len(dev.up.acked)
    dev.run(kfs[6:], period_s=0.2)
    while time.monotonic() - t_stop < 30.0:
        dev.up.tick(dev.now())
        time.sleep(0.1)
    during_outage = len(dev.up.acked)
    os.kill(proc.pid, signal.SIGCONT)
    t_resume = time.monotonic()
    st = _final_check(dev, len(kfs))
    print(f"\nfault (a) 30 s outage: acked at stop {acked_at_stop}, during {during_outage}, "
          f"all {len(kfs)} acked {time.monotonic() - t_resume:.1f} s after recovery, edge "
          f"duplicates {st['duplicates']}, device resends {dev.up.stats.resent} "
          f"(timeouts {dev.up.stats.retx_timeouts})")
    assert during_outage <= acked_at_stop + 2
    dev.close()
