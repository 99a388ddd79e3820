"""Three-namespace topology for the fidelity benchmark and tests: sender — router — receiver.

    <p>-s  s0 10.77.1.2/24 ── rdev 10.77.1.1 [<p>-r] redge 10.77.2.1 ── r0 10.77.2.2/24  <p>-c

The sender/receiver routes use cubic (loss-based: a bulk flow keeps the bottleneck queue full; the
host default here is bbr, which leaves capacity unused after rate steps).
Names carry the creating pid (`asn<pid>x<k>-s|r|c`) so `cleanup_stale()` can delete what
dead runs left behind without touching live ones. Offloads are turned off on every veth.
"""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from netem.tc import offloads_off, run

PREFIX = "asn"
_counter = itertools.count()
SENDER_IP, ROUTER_DEV_IP, ROUTER_EDGE_IP, RECEIVER_IP = (
    "10.77.1.2", "10.77.1.1", "10.77.2.1", "10.77.2.2")


def netns_available() -> str | None:
    """None if we can create namespaces here, else the reason why not."""
    if os.geteuid() != 0:
        return "needs root (ip netns, tc, iptables)"
    name = f"{PREFIX}{os.getpid()}probe"
    p = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if p.returncode != 0:
        return f"ip netns add failed: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    for tool in ("tc", "iptables", "ethtool"):
        if subprocess.run(["which", tool], capture_output=True).returncode != 0:
            return f"{tool} is not installed"
    return None


def cleanup_stale() -> list[str]:
    """Delete namespaces of this project whose creating process no longer exists."""
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    gone = []
    for line in out.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.match(rf"^{PREFIX}(\d+)", name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            gone.append(name)
    return gone


def ns_cmd(ns: str, *cmd: str) -> list[str]:
    """argv that runs `cmd` inside namespace `ns`."""
    return ["ip", "netns", "exec", ns, *cmd]


def py_cmd(ns: str, module: str, *args: str) -> list[str]:
    """argv that runs `python -m module args` (this interpreter) inside `ns`."""
    return ns_cmd(ns, sys.executable, "-m", module, *args)


@dataclass
class Topology:
    """The three namespaces; `create()` then always `destroy()`."""

    sender: str
    router: str
    receiver: str
    dev_if: str = "rdev"
    edge_if: str = "redge"

    @classmethod
    def new(cls) -> Topology:
        base = f"{PREFIX}{os.getpid()}x{next(_counter)}"
        return cls(f"{base}-s", f"{base}-r", f"{base}-c")

    def create(self) -> Topology:
        """Make namespaces, veths, addresses, routes; offloads off on every veth."""
        try:
            for ns in (self.sender, self.router, self.receiver):
                run(["ip", "netns", "add", ns])
                run(["ip", "-n", ns, "link", "set", "lo", "up"])
            run(["ip", "link", "add", "s0", "netns", self.sender, "type", "veth", "peer",
                 "name", self.dev_if, "netns", self.router])
            run(["ip", "link", "add", "r0", "netns", self.receiver, "type", "veth", "peer",
                 "name", self.edge_if, "netns", self.router])
            for ns, dev, addr in ((self.sender, "s0", SENDER_IP),
                                  (self.router, self.dev_if, ROUTER_DEV_IP),
                                  (self.router, self.edge_if, ROUTER_EDGE_IP),
                                  (self.receiver, "r0", RECEIVER_IP)):
                run(["ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev])
                run(["ip", "-n", ns, "link", "set", dev, "up"])
                offloads_off(dev, ns)
            # per-route cubic (the per-netns default cannot be changed here)
            run(["ip", "-n", self.sender, "route", "add", "default", "via", ROUTER_DEV_IP,
                 "congctl", "cubic"])
            run(["ip", "-n", self.receiver, "route", "add", "default", "via", ROUTER_EDGE_IP,
                 "congctl", "cubic"])
        except BaseException:
            self.destroy()
            raise
        return self

    def destroy(self) -> None:
        """Delete the namespaces (their veths go with them). Idempotent."""
        for ns in (self.sender, self.router, self.receiver):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def __enter__(self) -> Topology:
        return self.create()

    def __exit__(self, *exc: object) -> None:
        self.destroy()
