"""`adaptslam` for the netem container, where /proc/sys is mounted read-only (docker default).

compose.yaml already turns forwarding on (`sysctls: net.ipv4.ip_forward=1`, which sets every
net.ipv4.conf.<if>.forwarding to 1), so the router's own write of an unchanged value is
skipped here; a write that would change the value still happens (and fails loudly). Remove
this shim once `netem.tc.set_forwarding` skips unchanged values itself (INTERFACES.md,
BOX → NET 05:00).
"""

from __future__ import annotations

import sys

import netem.tc as tc

_write_forwarding = tc.set_forwarding


def set_forwarding_if_changed(dev: str, on: bool) -> None:
    """net.ipv4.conf.<dev>.forwarding = on, writing only when it differs."""
    if tc.get_forwarding(dev) != on:
        _write_forwarding(dev, on)


tc.set_forwarding = set_forwarding_if_changed

if __name__ == "__main__":
    from adaptslam.cli import main

    sys.exit(main())
