"""User-space delay stage (NFQUEUE) for kernels without the `netem` qdisc, and its iptables rules.

`python -m netem.delay --queue N:DELAY_MS [--queue M:DELAY_MS ...]` binds each NFQUEUE
number (COPY_META: payloads are not copied), holds every packet for its queue's delay in
arrival order (one FIFO per queue, released oldest first, so order is kept), then accepts
it. It prints "ready" once bound; the router inserts its iptables rules only after that and
removes them before stopping the stage. On SIGTERM/SIGINT it keeps releasing on schedule
until the FIFOs are empty, then exits 0. The kernel queue holds up to `--max-len` packets
(default 20000, ≫ the bandwidth-delay product at 100 Mbit/s × 20 ms ≈ 170 packets); without
`--queue-bypass` the kernel drops what it cannot queue, so a dead stage never passes
undelayed traffic (it stalls the link, and the router, which watches the stage, fails).
Outages: the router writes `hold QUEUE LIMIT` / `release QUEUE` lines to the stage's stdin;
while held, the queue keeps (in order) up to LIMIT packets and drops later arrivals (droptail),
and releases them when capacity returns. stdin EOF (router gone) stops the stage.

Rules (mangle table, own chain): `-o IF -m statistic --mode random --probability P -j DROP`
(loss), then `-o IF -j NFQUEUE --queue-num N` (delay; `-o` so only that direction).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import select
import signal
import sys
import time
from typing import Any

from netem.tc import run

CHAIN = "ADAPTSLAM_NETEM"


# ---------------------------------------------------------------------------- iptables
def ipt(*args: str, check: bool = True) -> bool:
    """Run `iptables -w -t mangle ARGS`; True on success."""
    return run(["iptables", "-w", "-t", "mangle", *args], check=check).returncode == 0


def install_chain() -> None:
    """Create (or flush) the router's chain and jump to it from FORWARD."""
    if not ipt("-N", CHAIN, check=False):
        ipt("-F", CHAIN)
    if not ipt("-C", "FORWARD", "-j", CHAIN, check=False):
        ipt("-A", "FORWARD", "-j", CHAIN)


def add_loss_rule(dev: str, loss: float) -> None:
    """Random loss with probability `loss` on packets leaving through `dev`."""
    ipt("-A", CHAIN, "-o", dev, "-m", "statistic", "--mode", "random",
        "--probability", f"{loss:.6f}", "-j", "DROP")


def add_queue_rule(dev: str, queue_num: int) -> None:
    """Send packets leaving through `dev` to NFQUEUE `queue_num` (no bypass: fail closed)."""
    ipt("-A", CHAIN, "-o", dev, "-j", "NFQUEUE", "--queue-num", str(queue_num))


def remove_queue_rules() -> None:
    """Delete the NFQUEUE rules (before the stage stops: no listener = everything dropped)."""
    p = run(["iptables", "-w", "-t", "mangle", "-S", CHAIN], check=False)
    for line in p.stdout.splitlines():
        if "NFQUEUE" in line and line.startswith("-A "):
            ipt("-D", *line.split()[1:], check=False)


def remove_chain() -> None:
    """Remove the jump, flush and delete the chain (idempotent)."""
    while ipt("-D", "FORWARD", "-j", CHAIN, check=False):
        pass
    ipt("-F", CHAIN, check=False)
    ipt("-X", CHAIN, check=False)


# ---------------------------------------------------------------------------- the stage
class DelayQueue:
    """One NFQUEUE number with a constant delay, FIFO release."""

    def __init__(self, queue_num: int, delay_s: float, max_len: int) -> None:
        from netfilterqueue import COPY_META, NetfilterQueue

        self.queue_num, self.delay_s = queue_num, delay_s
        self.held: collections.deque[tuple[float, Any]] = collections.deque()
        self.nfq = NetfilterQueue()
        self.nfq.bind(queue_num, self._on_packet, max_len=max_len, mode=COPY_META,
                      sock_len=16 * 1024 * 1024)
        self.fd = self.nfq.get_fd()
        self.released = 0
        self.max_held = 0
        self.dropped = 0
        self.hold_limit: int | None = None   # outage: hold everything, up to this many packets

    def _on_packet(self, pkt: Any) -> None:
        if self.hold_limit is not None and len(self.held) >= self.hold_limit:
            pkt.drop()   # droptail while the link is out
            self.dropped += 1
            return
        self.held.append((time.monotonic() + self.delay_s, pkt))

    def pump(self) -> None:
        """Take every packet waiting on the socket (non-blocking)."""
        self.nfq.run(block=False)
        self.max_held = max(self.max_held, len(self.held))

    def release_due(self, now: float) -> float | None:
        """Accept every packet whose time has come; release time of the next one (or None).

        While holding (outage) nothing is released and no wake-up is needed.
        """
        held = self.held
        if self.hold_limit is not None:
            return None
        while held and held[0][0] <= now:
            held.popleft()[1].accept()
            self.released += 1
        return held[0][0] if held else None


def run_stage(queues: list[tuple[int, float]], max_len: int = 20000) -> int:
    """Serve the queues until SIGTERM/SIGINT, then drain and return 0."""
    stopping = False

    def _stop(_sig: int, _frm: Any) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with contextlib.suppress(OSError, AttributeError):  # on time on a loaded machine
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
    dqs = [DelayQueue(n, d, max_len) for n, d in queues]
    by_fd = {q.fd: q for q in dqs}
    by_num = {q.queue_num: q for q in dqs}
    ctl = sys.stdin.fileno()
    pending = b""
    print("ready", flush=True)
    while True:
        now = time.monotonic()
        nxt = [t for q in dqs if (t := q.release_due(now)) is not None]
        if stopping and not nxt:
            if any(q.held for q in dqs):   # stopping during an outage: let them go
                for q in dqs:
                    q.hold_limit = None
                continue
            break
        timeout = max(0.0, min(nxt) - time.monotonic()) if nxt else 0.2
        try:
            readable, _, _ = select.select([*by_fd, ctl] if ctl >= 0 else list(by_fd), [], [],
                                           timeout)
        except InterruptedError:
            continue
        for fd in readable:
            if fd == ctl:
                data = os.read(ctl, 65536)   # raw read: no hidden buffered lines
                if not data:          # the router is gone: stop (rules without us drop)
                    stopping, ctl = True, -1
                    continue
                pending += data
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    _control(line.decode(errors="replace"), by_num)
            else:
                by_fd[fd].pump()
    stats = " ".join(f"q{q.queue_num}:released={q.released},max_held={q.max_held},"
                     f"outage_dropped={q.dropped}" for q in dqs)
    print(f"stopped {stats}", flush=True)
    for q in dqs:
        q.nfq.unbind()
    return 0


def _control(line: str, by_num: dict[int, DelayQueue]) -> None:
    """Router commands on stdin: `hold QUEUE LIMIT_PACKETS` (outage) / `release QUEUE`."""
    parts = line.split()
    try:
        q = by_num[int(parts[1])]
        if parts[0] == "hold":
            q.hold_limit = max(0, int(parts[2]))
        elif parts[0] == "release":
            q.hold_limit = None
        else:
            raise ValueError(parts[0])
    except (IndexError, KeyError, ValueError):
        print(f"delay stage: bad control line {line.strip()!r}", file=sys.stderr, flush=True)


def _queue_arg(s: str) -> tuple[int, float]:
    try:
        n, d = s.split(":")
        return int(n), float(d) / 1000.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected QUEUE_NUM:DELAY_MS, got {s!r}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m netem.delay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queue", type=_queue_arg, action="append", required=True,
                    help="QUEUE_NUM:DELAY_MS (repeatable)")
    ap.add_argument("--max-len", type=int, default=20000, help="kernel queue length, packets")
    a = ap.parse_args(argv)
    return run_stage(a.queue, a.max_len)


if __name__ == "__main__":
    sys.exit(main())
