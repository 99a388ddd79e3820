"""Data-path probe for the compose stack: Zenoh BLOCK publishing device → netem → edge.

Used by docker/compose.probe.yaml (mounted at /probe) to prove the routing and shaping work
without the SLAM programs:
  python /probe/path_probe.py recv --listen tcp/EDGE_IP:7447 --count N --out FILE
  python /probe/path_probe.py send --connect tcp/EDGE_IP:7447 --count N --size BYTES --out FILE
The receiver stays up until SIGTERM (like the edge). Each side writes a JSON summary
(messages, payload bytes, wall time, interface counters of the interface holding the route to
the peer) atomically to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

KEY = "probe/data"


def _write(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _iface_to(ip: str) -> str:
    out = subprocess.run(["ip", "-o", "route", "get", ip], capture_output=True, text=True,
                         check=True).stdout.split()
    return out[out.index("dev") + 1]


def _counters(dev: str) -> dict[str, int]:
    base = Path(f"/sys/class/net/{dev}/statistics")
    return {n: int((base / n).read_text()) for n in ("tx_bytes", "tx_packets", "rx_bytes",
                                                      "rx_packets")}


def _peer_ip(endpoint: str) -> str:
    return endpoint.split("/", 1)[1].rsplit(":", 1)[0]


def recv(args: argparse.Namespace) -> int:
    from wire.session import open_session

    s = open_session([args.listen], [])
    got = {"n": 0, "bytes": 0, "first": None, "last": None}
    done = threading.Event()

    def on_sample(sample: Any) -> None:  # zenoh.Sample
        now = time.time()
        got["n"] += 1
        got["bytes"] += len(sample.payload.to_bytes())
        got["first"] = got["first"] or now
        got["last"] = now
        if got["n"] >= args.count:
            done.set()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sub = s.declare_subscriber(KEY, on_sample)
    ok = done.wait(args.timeout)
    _write(args.out, {"role": "recv", "complete": ok, "messages": got["n"],
                      "payload_bytes": got["bytes"], "first_wall_s": got["first"],
                      "last_wall_s": got["last"]})
    stop.wait()            # a server: stay up until stopped, like the edge
    sub.undeclare()
    s.close()
    return 0 if ok else 1


def send(args: argparse.Namespace) -> int:
    from wire.session import bulk_publisher, open_session

    peer = _peer_ip(args.connect)
    dev = _iface_to(peer)
    s = open_session([], [args.connect])
    pub = bulk_publisher(s, KEY)
    t_end = time.time() + args.timeout
    while not pub.matching_status.matching:
        if time.time() > t_end:
            raise SystemExit("path_probe send: no subscriber matched (is the route up?)")
        time.sleep(0.05)
    c0 = _counters(dev)
    t0 = time.time()
    payload = os.urandom(args.size)
    for _ in range(args.count):
        pub.put(payload)
    t1 = time.time()
    # put() returns once Zenoh has the data, not once it crossed the shaped link: wait until
    # the interface has been quiet for --linger seconds (queues drained), at most --timeout
    deadline = time.time() + args.timeout
    quiet_since, last = time.time(), _counters(dev)["tx_bytes"]
    while time.time() - quiet_since < args.linger and time.time() < deadline:
        time.sleep(0.25)
        now = _counters(dev)["tx_bytes"]
        if now - last > 1000:          # more than keep-alives
            quiet_since = time.time()
        last = now
    c1 = _counters(dev)
    pub.undeclare()
    s.close()
    _write(args.out, {"role": "send", "interface": dev, "messages": args.count,
                      "payload_bytes": args.count * args.size, "start_wall_s": t0,
                      "end_wall_s": t1, "counters_before": c0, "counters_after": c1})
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("recv")
    r.add_argument("--listen", required=True)
    r.add_argument("--count", type=int, required=True)
    r.add_argument("--timeout", type=float, default=120.0)
    r.add_argument("--out", type=Path, required=True)
    r.set_defaults(func=recv)
    w = sub.add_parser("send")
    w.add_argument("--connect", required=True)
    w.add_argument("--count", type=int, required=True)
    w.add_argument("--size", type=int, default=40_000)
    w.add_argument("--timeout", type=float, default=300.0)
    w.add_argument("--linger", type=float, default=2.0)
    w.add_argument("--out", type=Path, required=True)
    w.set_defaults(func=send)
    args = p.parse_args()
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
