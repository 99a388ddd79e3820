"""Traffic endpoints for the fidelity benchmark and the namespace tests (run as subprocesses).

`python -m netem.probes <kind> ...`; every kind writes one JSON result line to stdout when it
ends (SIGTERM/SIGINT or its duration). Times are CLOCK_MONOTONIC seconds, shared by all
network namespaces of the host (so one-way delays are measured directly).

- tcp-sink --port P: accepts one connection, counts bytes; records (t, total) every 0.1 s.
- tcp-bulk --dst IP --port P [--duration S] [--bytes N] [--cc cubic]: sends as fast as
  TCP (default cubic: loss-based, keeps the bottleneck queue full) allows
  (or exactly N bytes, then reports how long they took); data is a counter pattern so the
  sink can check order (--check).
- udp-echo --port P: echoes datagrams, adding its receive time.
- udp-probe --dst IP --port P --count N --interval S: one-way and round-trip delays.
- udp-flood --dst IP --port P --count N --pps R --size B / udp-sink --port P: sequence-
  numbered datagrams; the sink reports whether they arrived in order.
- zquery --connect EP [--cmd start|stop|seek --t-s T] [--duration S]: the router's
  control/capacity API; counts netem telemetry (decoded) received during S seconds.
- zsub --listen EP --key K --out F: Zenoh subscriber: (arrival, seq, size) per message.
- zpub --connect EP --key K --size B --duration S: Zenoh BLOCK publisher, seq-numbered.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import signal
import socket
import struct
import sys
import time
from typing import Any

CHUNK = 64 * 1024
_stop = False


def _on_signal(_sig: int, _frm: Any) -> None:
    global _stop
    _stop = True


def _pattern(offset: int, n: int) -> bytes:
    """Bytes offset..offset+n of the stream: byte i is (i // 4) % 251 (order-checkable)."""
    idx = (offset + i for i in range(n))
    return bytes((i // 4) % 251 for i in idx)


_PATTERN = _pattern(0, 251 * 4 * 70)  # period 1004 bytes; slice it for speed


def _chunk_at(offset: int) -> bytes:
    start = offset % 1004
    return _PATTERN[start:start + CHUNK]


def tcp_sink(port: int, check: bool) -> dict[str, Any]:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("0.0.0.0", port))
    srv.listen(1)
    print("ready", flush=True)
    srv.settimeout(0.2)
    conn = None
    while conn is None and not _stop:
        try:
            conn, _ = srv.accept()
        except TimeoutError:
            continue
    total, samples, bad_at = 0, [], None
    t_first = t_last = None
    if conn is not None:
        conn.settimeout(0.2)
        next_sample = time.monotonic()
        while not _stop:
            try:
                data = conn.recv(1 << 20)
            except TimeoutError:
                data = None
            now = time.monotonic()
            if data == b"":
                break
            if data:
                if check and bad_at is None:
                    start = total % 1004
                    ref = (_PATTERN * (len(data) // len(_PATTERN) + 2))[start:start + len(data)]
                    if data != ref:
                        bad_at = total
                t_first = t_first or now
                t_last = now
                total += len(data)
            if now >= next_sample:
                samples.append((now, total))
                next_sample = now + 0.1
    return {"kind": "tcp-sink", "bytes": total, "t_first": t_first, "t_last": t_last,
            "samples": samples, "order_ok": bad_at is None if check else None,
            "first_bad_offset": bad_at}


def tcp_bulk(dst: str, port: int, duration: float | None, nbytes: int | None,
             cc: str) -> dict[str, Any]:
    s = socket.socket()
    if cc:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_CONGESTION, cc.encode())
    s.settimeout(10)
    s.connect((dst, port))
    s.settimeout(None)
    t0 = time.monotonic()
    sent = 0
    while not _stop:
        if duration is not None and time.monotonic() - t0 >= duration:
            break
        chunk = _chunk_at(sent)
        if nbytes is not None:
            if sent >= nbytes:
                break
            chunk = chunk[: nbytes - sent]
        try:
            s.sendall(chunk)
        except (BrokenPipeError, ConnectionResetError):
            break
        sent += len(chunk)
    s.shutdown(socket.SHUT_WR)
    t_sent = time.monotonic()
    s.settimeout(30)
    with contextlib.suppress(TimeoutError, OSError):
        s.recv(1)   # the sink closes after reading everything: wait for it
    s.close()
    return {"kind": "tcp-bulk", "bytes": sent, "t0": t0, "t_sent": t_sent, "cc": cc,
            "t_done": time.monotonic()}


def udp_echo(port: int) -> dict[str, Any]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    s.settimeout(0.2)
    print("ready", flush=True)
    n = 0
    while not _stop:
        try:
            data, addr = s.recvfrom(2048)
        except TimeoutError:
            continue
        s.sendto(data[:16] + struct.pack("!d", time.monotonic()) + data[24:], addr)
        n += 1
    return {"kind": "udp-echo", "echoed": n}


def udp_probe(dst: str, port: int, count: int, interval: float, size: int) -> dict[str, Any]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    fwd, rtt, back, lost = [], [], [], 0
    for i in range(count):
        t0 = time.monotonic()
        s.sendto(struct.pack("!qd", i, t0) + bytes(8) + bytes(max(0, size - 24)), (dst, port))
        try:
            while True:
                data, _ = s.recvfrom(2048)
                seq, ts, te = struct.unpack("!qdd", data[:24])
                if seq == i:
                    break
        except TimeoutError:
            lost += 1
            continue
        t1 = time.monotonic()
        fwd.append((te - ts) * 1e3)
        back.append((t1 - te) * 1e3)
        rtt.append((t1 - ts) * 1e3)
        time.sleep(max(0.0, interval - (time.monotonic() - t0)))
    return {"kind": "udp-probe", "one_way_up_ms": fwd, "one_way_down_ms": back,
            "rtt_ms": rtt, "lost": lost}


def udp_sink(port: int) -> dict[str, Any]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:   # root may exceed net.core.rmem_max: a stalled sink must not drop datagrams
        s.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 8 << 20)
    except OSError:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    s.bind(("0.0.0.0", port))
    s.settimeout(0.2)
    print("ready", flush=True)
    seqs: list[int] = []
    while not _stop:
        try:
            data, _ = s.recvfrom(4096)
        except TimeoutError:
            continue
        seqs.append(struct.unpack("!q", data[:8])[0])
    return {"kind": "udp-sink", "received": len(seqs),
            "in_order": all(a < b for a, b in itertools.pairwise(seqs)),
            "first": seqs[0] if seqs else None, "last": seqs[-1] if seqs else None}


def udp_flood(dst: str, port: int, count: int, pps: float, size: int) -> dict[str, Any]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    pad = bytes(max(0, size - 8))
    for i in range(count):
        wait = t0 + i / pps - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        s.sendto(struct.pack("!q", i) + pad, (dst, port))
    return {"kind": "udp-flood", "sent": count, "seconds": time.monotonic() - t0}


def zquery(connect: str, cmd: str | None, t_s: float | None,
           listen_s: float) -> dict[str, Any]:
    import msgpack

    from wire import keys
    from wire.schemas import decode_telemetry
    from wire.session import open_session, query_msgpack

    sess = open_session([], [connect])
    kinds: dict[str, int] = {}

    def on_tel(sample: Any) -> None:
        t = decode_telemetry(sample.payload.to_bytes())
        kinds[t.kind] = kinds.get(t.kind, 0) + 1

    tel = sess.declare_subscriber("telemetry/netem/**", on_tel)
    time.sleep(0.3)
    out: dict[str, Any] = {"kind": "zquery"}
    if cmd:
        payload = msgpack.packb({"cmd": cmd, **({"t_s": t_s} if t_s is not None else {})})
        for rep in sess.get(keys.control("netem", "cmd"), payload=payload, timeout=2.0):
            if rep.ok is not None:
                out["cmd_reply"] = msgpack.unpackb(rep.ok.payload.to_bytes())
        time.sleep(0.3)
    out["capacity"] = query_msgpack(sess, keys.NETEM_CAPACITY, 2.0)
    time.sleep(listen_s)
    tel.undeclare()
    out["telemetry_kinds"] = kinds
    sess.close()
    return out


def zsub(listen: str, key: str) -> dict[str, Any]:
    from wire.session import open_session

    arrivals: list[tuple[float, int, int]] = []
    sess = open_session([listen], [])

    def on(sample: Any) -> None:
        b = sample.payload.to_bytes()
        arrivals.append((time.monotonic(), struct.unpack("!q", b[:8])[0], len(b)))

    sub = sess.declare_subscriber(key, on)
    print("ready", flush=True)
    while not _stop:
        time.sleep(0.1)
    sub.undeclare()
    sess.close()
    seqs = [a[1] for a in arrivals]
    return {"kind": "zsub", "arrivals": arrivals, "received": len(seqs),
            "in_order": seqs == sorted(seqs),
            "missing_in_range": (seqs[-1] - seqs[0] + 1 - len(set(seqs))) if seqs else 0}


def zpub(connect: str, key: str, size: int, duration: float) -> dict[str, Any]:
    from wire.session import bulk_publisher, open_session

    sess = open_session([], [connect])
    pub = bulk_publisher(sess, key)
    t_wait = time.monotonic()
    while not pub.matching_status.matching and time.monotonic() - t_wait < 10:
        time.sleep(0.05)
    body = bytes(size - 8)
    t0 = time.monotonic()
    n = 0
    while not _stop and time.monotonic() - t0 < duration:
        pub.put(struct.pack("!q", n) + body)
        n += 1
    t1 = time.monotonic()
    time.sleep(0.5)
    pub.undeclare()
    sess.close()
    return {"kind": "zpub", "published": n, "t0": t0, "t1": t1}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m netem.probes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=["tcp-sink", "tcp-bulk", "udp-echo", "udp-probe", "zsub",
                                     "zpub", "udp-sink", "udp-flood", "zquery"])
    ap.add_argument("--dst")
    ap.add_argument("--port", type=int, default=5201)
    ap.add_argument("--duration", type=float)
    ap.add_argument("--bytes", type=int)
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--cc", default="cubic", help="TCP congestion control of tcp-bulk")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--interval", type=float, default=0.05)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--listen")
    ap.add_argument("--connect")
    ap.add_argument("--key", default="fidelity/blk")
    ap.add_argument("--pps", type=float, default=1000.0)
    ap.add_argument("--cmd", choices=["start", "stop", "seek"])
    ap.add_argument("--t-s", type=float)
    ap.add_argument("--rt", action="store_true",
                    help="SCHED_FIFO (prio 1) for this process and threads it starts, so a "
                    "loaded machine does not starve the traffic generator (benchmarks)")
    a = ap.parse_args(argv)
    if a.rt:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    if a.kind == "tcp-sink":
        res = tcp_sink(a.port, a.check)
    elif a.kind == "tcp-bulk":
        res = tcp_bulk(a.dst, a.port, a.duration, a.bytes, a.cc)
    elif a.kind == "udp-echo":
        res = udp_echo(a.port)
    elif a.kind == "udp-probe":
        res = udp_probe(a.dst, a.port, a.count, a.interval, a.size)
    elif a.kind == "udp-sink":
        res = udp_sink(a.port)
    elif a.kind == "udp-flood":
        res = udp_flood(a.dst, a.port, a.count, a.pps, a.size)
    elif a.kind == "zquery":
        res = zquery(a.connect, a.cmd, a.t_s, a.duration or 0.0)
    elif a.kind == "zsub":
        res = zsub(a.listen, a.key)
    else:
        res = zpub(a.connect, a.key, a.size, a.duration or 10.0)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
