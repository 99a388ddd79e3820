"""Kernel plumbing: HTB shaping through one persistent `tc -force -batch -`, counters, offloads.

Shaper on an egress interface IF (DESIGN §5 pitfalls applied):
    qdisc root 1: htb default 10
    class 1:10 htb rate R ceil R burst B cburst B quantum 1514   (always all five: `class
        change` resets what it is not given)
    qdisc 10: (leaf) bfifo limit L bytes  (droptail), or netem where the kernel has it
    filter u32 match-all → 1:10  (`matchall` is absent on this kernel)
Bytes are L2 frame bytes (HTB and the interface tx counters both count skb->len, no FCS).
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

MTU_FRAME = 1514
MIN_QUEUE_BYTES = 10 * MTU_FRAME


def burst_bytes(rate_bps: float) -> int:
    """HTB burst/cburst for `rate_bps`: 1 ms of traffic, at least two full frames."""
    return max(2 * MTU_FRAME, int(rate_bps / 8.0 * 0.001))


def queue_limit_bytes(rate_bps: float, queue_ms: float) -> int:
    """Droptail limit holding `queue_ms` of traffic at `rate_bps` (≥ MIN_QUEUE_BYTES)."""
    return max(MIN_QUEUE_BYTES, int(rate_bps / 8.0 * queue_ms / 1000.0))


def class_args(rate_bps: float) -> str:
    """The five HTB class parameters, always together."""
    r = max(round(rate_bps), 8)
    b = burst_bytes(rate_bps)
    return f"rate {r}bit ceil {r}bit burst {b} cburst {b} quantum {MTU_FRAME}"


def htb_setup_cmds(dev: str, rate_bps: float, limit_bytes: int,
                   netem_leaf: str | None = None) -> list[str]:
    """Batch lines (no leading `tc`) that install the shaper on `dev`."""
    leaf = netem_leaf if netem_leaf else f"bfifo limit {int(limit_bytes)}"
    return [
        f"qdisc replace dev {dev} root handle 1: htb default 10",
        f"class replace dev {dev} parent 1: classid 1:10 htb {class_args(rate_bps)}",
        f"qdisc replace dev {dev} parent 1:10 handle 10: {leaf}",
        f"filter replace dev {dev} parent 1: protocol all prio 1 handle 800::800 u32 "
        f"match u32 0 0 flowid 1:10",
    ]


def htb_change_cmd(dev: str, rate_bps: float) -> str:
    """Batch line changing the class rate (all five parameters)."""
    return f"class change dev {dev} parent 1: classid 1:10 htb {class_args(rate_bps)}"


def bfifo_change_cmd(dev: str, limit_bytes: int, handle: int = 10) -> str:
    """Batch line changing the droptail limit of the leaf `handle`."""
    return f"qdisc change dev {dev} parent 1:10 handle {handle}: bfifo limit {int(limit_bytes)}"


def leaf_replace_cmd(dev: str, handle: int, leaf: str) -> str:
    """Batch line grafting a new leaf qdisc (a new handle: the old leaf and its packets go)."""
    return f"qdisc replace dev {dev} parent 1:10 handle {handle}: {leaf}"


def run(cmd: list[str], check: bool = True, timeout: float = 10.0) -> subprocess.CompletedProcess:
    """Run a command; raise RuntimeError with its stderr if it fails (and `check`)."""
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()}")
    return p


class TcBatch:
    """One persistent `tc -force -batch -` process; lines are written and flushed at once.

    tc reports errors on stderr ("Command failed -:N"); a reader thread collects them in
    `errors` (the router counts/logs them and keeps going).
    """

    def __init__(self, tc: str = "tc") -> None:
        self.proc = subprocess.Popen(
            [tc, "-force", "-batch", "-"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True, bufsize=1)
        self.errors: list[str] = []
        self.lines_sent = 0
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read_errors, daemon=True)
        self._reader.start()

    def _read_errors(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._lock:
                self.errors.append(line.rstrip())
                del self.errors[:-100]

    def send(self, *lines: str) -> None:
        """Write batch lines (raises RuntimeError if tc has exited)."""
        if self.proc.poll() is not None:
            raise RuntimeError(f"tc -batch exited ({self.proc.returncode}): {self.errors[-3:]}")
        assert self.proc.stdin is not None
        self.proc.stdin.write("".join(line + "\n" for line in lines))
        self.proc.stdin.flush()
        self.lines_sent += len(lines)

    def take_errors(self) -> list[str]:
        """Error lines collected since the last call."""
        with self._lock:
            out, self.errors = self.errors, []
        return out

    def close(self) -> None:
        """End the tc process."""
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()


def kernel_has_netem(dev: str) -> bool:
    """Try to install a netem root qdisc on `dev` (replaced by the shaper right after)."""
    p = run(["tc", "qdisc", "replace", "dev", dev, "root", "handle", "1:", "netem",
             "delay", "1ms"], check=False)
    if p.returncode == 0:
        run(["tc", "qdisc", "del", "dev", dev, "root"], check=False)
        return True
    return False


def offloads_off(dev: str, netns: str | None = None) -> None:
    """`ethtool -K dev tso off gso off gro off` (DESIGN §5 pitfall 1)."""
    pre = ["ip", "netns", "exec", netns] if netns else []
    run([*pre, "ethtool", "-K", dev, "tso", "off", "gso", "off", "gro", "off"])


def remove_shaper(dev: str) -> None:
    """Delete the root qdisc of `dev` (ignore 'no qdisc')."""
    run(["tc", "qdisc", "del", "dev", dev, "root"], check=False)


@dataclass
class Counters:
    """Egress counters of one interface at one instant."""

    t_wall: float
    tx_bytes: int
    tx_packets: int


def read_counters(dev: str, sys_net: Path = Path("/sys/class/net")) -> Counters | None:
    """tx_bytes/tx_packets from sysfs (None if the interface is missing)."""
    base = sys_net / dev / "statistics"
    try:
        b = int((base / "tx_bytes").read_text())
        p = int((base / "tx_packets").read_text())
    except (OSError, ValueError):
        return None
    return Counters(time.monotonic(), b, p)


def qdisc_stats(dev: str) -> dict[str, int] | None:
    """Root-qdisc stats of `dev` (bytes, packets, drops, backlog, qlen, kind), None if absent.

    HTB's root counts the drops of its leaf, so `drops` is the root's count.
    """
    p = run(["tc", "-s", "-j", "qdisc", "show", "dev", dev], check=False)
    if p.returncode != 0:
        return None
    try:
        items = json.loads(p.stdout or "[]")
    except json.JSONDecodeError:
        return None
    for q in items:
        if q.get("root"):
            return {"kind": q.get("kind"), "bytes": int(q.get("bytes", 0)),
                    "packets": int(q.get("packets", 0)), "drops": int(q.get("drops", 0)),
                    "backlog": int(q.get("backlog", 0)), "qlen": int(q.get("qlen", 0))}
    return None


def set_forwarding(dev: str, on: bool) -> None:
    """net.ipv4.conf.<dev>.forwarding (in the current network namespace)."""
    Path(f"/proc/sys/net/ipv4/conf/{dev}/forwarding").write_text("1" if on else "0")


def get_forwarding(dev: str) -> bool:
    """Current net.ipv4.conf.<dev>.forwarding."""
    return Path(f"/proc/sys/net/ipv4/conf/{dev}/forwarding").read_text().strip() == "1"
