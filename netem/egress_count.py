"""TCP payload accounting on an interface's egress: first-time bytes vs retransmitted bytes.

A shaped, queued link drops packets (HTB tail drop, outage droptail) and TCP retransmits them,
so the bytes leaving the shaped interface exceed what the application sent. This module tells
the two apart the way a capture would: an AF_PACKET socket on the interface sees every
outgoing frame after the qdisc (`PACKET_OUTGOING`), and per TCP flow a scoreboard of the
sequence ranges already seen splits each segment's payload into new bytes (a range not seen
before — including a retransmission that fills a hole left by a drop upstream) and duplicate
bytes (a range that already left once). `unique_payload_bytes` is therefore the TCP stream the
receiver got, independent of drops and retransmissions.

Pure part: `parse_ipv4_tcp(frame)` and `FlowScoreboard`. I/O part: `EgressCounter` (a daemon
thread, Linux only, needs CAP_NET_RAW). Units: bytes; sequence numbers modulo 2³².
"""

from __future__ import annotations

import socket
import struct
import threading
from dataclasses import dataclass, field

ETH_P_ALL = 0x0003
ETH_P_IP = 0x0800
PACKET_OUTGOING = 4
_MOD = 1 << 32
_REBASE = 1 << 30


def parse_ipv4_tcp(frame: bytes, has_ethernet: bool = True
                   ) -> tuple[tuple[bytes, bytes, int, int], int, int] | None:
    """(flow key (src, dst, sport, dport), seq, payload length) of an IPv4/TCP frame, or None.

    Only the headers are needed: the payload length comes from the IP total length, so a
    truncated capture still counts correctly."""
    off = 0
    if has_ethernet:
        if len(frame) < 14 or struct.unpack_from("!H", frame, 12)[0] != ETH_P_IP:
            return None
        off = 14
    if len(frame) < off + 20 or frame[off] >> 4 != 4 or frame[off + 9] != 6:
        return None
    ihl = (frame[off] & 0x0F) * 4
    total = struct.unpack_from("!H", frame, off + 2)[0]
    t = off + ihl
    if len(frame) < t + 20:
        return None
    sport, dport, seq = struct.unpack_from("!HHI", frame, t)
    doff = (frame[t + 12] >> 4) * 4
    plen = total - ihl - doff
    if plen < 0:
        return None
    key = (bytes(frame[off + 12:off + 16]), bytes(frame[off + 16:off + 20]), sport, dport)
    return key, seq, plen


@dataclass
class FlowScoreboard:
    """Sequence ranges of one TCP flow already seen, relative to the first seq observed.

    `contig` is the end of the contiguous prefix; `ranges` the disjoint ranges beyond it
    (holes between them are bytes dropped upstream and not yet retransmitted)."""

    base: int
    contig: int = 0
    ranges: list[list[int]] = field(default_factory=list)

    def add(self, seq: int, length: int) -> int:
        """Record [seq, seq + length); return how many of those bytes are new."""
        if length <= 0:
            return 0
        start = (seq - self.base) % _MOD
        if start >= _MOD // 2:          # before the first byte seen: count as new, clip
            start, length = 0, max(0, length - (_MOD - start))
            if length == 0:
                return 0
        end = start + length
        new = 0
        cur = max(start, self.contig)
        merged: list[list[int]] = []
        for a, b in self.ranges:        # ranges beyond contig, sorted, disjoint
            if b <= cur or a >= end:
                merged.append([a, b])
                continue
            if a > cur:
                new += a - cur
            cur = max(cur, b)
            merged.append([a, b])
        if end > cur:
            new += end - cur
        merged.append([max(start, self.contig), end])
        merged.sort()
        out: list[list[int]] = []
        for a, b in merged:
            if a >= b:
                continue
            if out and a <= out[-1][1]:
                out[-1][1] = max(out[-1][1], b)
            else:
                out.append([a, b])
        while out and out[0][0] <= self.contig:
            self.contig = max(self.contig, out.pop(0)[1])
        if self.contig > _REBASE:       # keep relative offsets far from the 2³¹ wrap test
            shift = self.contig
            self.base = (self.base + shift) % _MOD
            self.contig = 0
            out = [[a - shift, b - shift] for a, b in out]
        self.ranges = out
        return new


@dataclass
class EgressTotals:
    """What left the interface: TCP payload bytes split into new and duplicate."""

    packets: int = 0
    payload_bytes: int = 0
    unique_payload_bytes: int = 0
    flows: int = 0

    @property
    def dup_payload_bytes(self) -> int:
        return self.payload_bytes - self.unique_payload_bytes

    def as_dict(self) -> dict[str, int]:
        return {"tcp_packets": self.packets, "tcp_payload_bytes": self.payload_bytes,
                "unique_payload_bytes": self.unique_payload_bytes,
                "dup_payload_bytes": self.dup_payload_bytes, "tcp_flows": self.flows}


class EgressAccountant:
    """Feeds parsed segments into per-flow scoreboards (pure; the thread below drives it)."""

    def __init__(self) -> None:
        self.flows: dict[tuple[bytes, bytes, int, int], FlowScoreboard] = {}
        self.totals = EgressTotals()

    def segment(self, key: tuple[bytes, bytes, int, int], seq: int, plen: int) -> None:
        t = self.totals
        t.packets += 1
        if plen <= 0:
            return
        fl = self.flows.get(key)
        if fl is None:
            fl = self.flows[key] = FlowScoreboard(base=seq)
            t.flows += 1
        t.payload_bytes += plen
        t.unique_payload_bytes += fl.add(seq, plen)


class EgressCounter:
    """Counts TCP egress of `ifname` in a daemon thread until `stop()` (Linux AF_PACKET)."""

    def __init__(self, ifname: str) -> None:
        self.ifname = ifname
        self.acct = EgressAccountant()
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self.sock.bind((ifname, ETH_P_ALL))
        self.sock.settimeout(0.2)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"egress-{ifname}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(128)
            except TimeoutError:            # buffer empty: stop only now (drained)
                if self._stop.is_set():
                    break
                continue
            except OSError:
                break
            if addr[2] != PACKET_OUTGOING:
                continue
            p = parse_ipv4_tcp(data)
            if p is not None:
                with self._lock:
                    self.acct.segment(*p)

    def totals(self) -> dict[str, int]:
        with self._lock:
            return self.acct.totals.as_dict()

    def stop(self) -> dict[str, int]:
        """Stop the thread (draining what is already captured) and return the totals."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()
        return self.totals()
