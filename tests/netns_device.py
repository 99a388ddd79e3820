"""Device side of the network-namespace fault tests (run inside the sender namespace).

    python tests/netns_device.py --connect tcp/10.77.2.2:7447 --period 1.0 --wait 90

Registers real euroc-micro keyframes (edge_helpers.micro_keyframes) with a real Uploader on a
Zenoh data session to the edge, one every `--period` s, ticking the uploader every 20 ms; then
keeps ticking until every keyframe is acknowledged (or `--wait` s pass). Prints one JSON line:
ids, per-keyframe registration and ack times (CLOCK_MONOTONIC, shared by all namespaces), the
uploader's counters and the edge's stats (control/edge/stats over the same session).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from edge_helpers import edge_stats, micro_camera, micro_keyframes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--connect", required=True)
    ap.add_argument("--period", type=float, default=1.0)
    ap.add_argument("--wait", type=float, default=90.0)
    ap.add_argument("--start-at", type=float, default=None,
                    help="CLOCK_MONOTONIC time to register the first keyframe at")
    ap.add_argument("--capacity-bps", type=float, default=2e6,
                    help="the oracle the uploader budgets with (constant)")
    a = ap.parse_args()

    from device.uploader import Uploader
    from wire.session import open_session
    from wire.transport import ZenohEndpoint

    kfs = micro_keyframes()
    session = open_session([], [a.connect])
    ep = ZenohEndpoint(session, max_queue_bytes=1 << 20, oracle=lambda: a.capacity_bps)
    t0 = time.monotonic()
    up = Uploader(ep, micro_camera(), window_s=0.2, share=1.0, budget="oracle",
                  policy_name="adaptslam", clock=lambda: time.monotonic() - t0, retx_s=3.0)
    registered: dict[int, float] = {}
    acked_at: dict[int, float] = {}

    def tick() -> None:
        up.tick(time.monotonic() - t0)
        for k in up.acked:
            acked_at.setdefault(k, time.monotonic())
        time.sleep(0.02)

    if a.start_at is not None:
        while time.monotonic() < a.start_at:
            tick()
    for kf in kfs:
        up.on_keyframe(kf)
        registered[kf.id] = time.monotonic()
        end = time.monotonic() + a.period
        while time.monotonic() < end:
            tick()
    deadline = time.monotonic() + a.wait
    while time.monotonic() < deadline and (len(up.acked) < len(kfs) or up.in_flight):
        tick()
    try:
        st = edge_stats(session, 10.0)
    except TimeoutError as e:
        st = {"error": str(e)}
    s = up.stats
    print(json.dumps({
        "ids": [kf.id for kf in kfs], "acked": sorted(up.acked),
        "registered_at": registered, "acked_at": acked_at,
        "resent": s.resent, "retx_timeouts": s.retx_timeouts, "queue_full": s.queue_full,
        "sent_msgs": s.sent_msgs, "edge": st}), flush=True)
    ep.close()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
