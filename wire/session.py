"""Zenoh sessions and publishers configured as DESIGN §5–§6 require.

Every session: peer mode, explicit listen/connect endpoints, multicast scouting off, gossip
off, shared-memory transport off (so bytes only ever take the shaped network path). Bulk
publishers (keyframes, maps, acks): CongestionControl.BLOCK + RELIABLE, never express.
Telemetry publishers: CongestionControl.DROP + express.

Batch size: a Zenoh peer reads whole batches, and a transport that delivers no complete batch
within the lease (10 s) is closed as dead, the message in transfer lost. With Zenoh's default
64 KB batches a 39 KB keyframe crossing a link slower than ~4 kB/s never arrives (Fig. 6's
foot traces at share 0.003 and 0.25x give ~2.8 kB/s: 4 of 18 keyframe messages reached the
edge, the rest died with the closed transport and were resent). BATCH_BYTES keeps a batch
within the lease down to MIN_LINK_BYTES_PER_S.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack

from wire import keys

LEASE_S = 10.0                  # Zenoh's default transport lease (kept: dead-peer detection)
MIN_LINK_BYTES_PER_S = 1000.0    # slowest link a batch must cross within half the lease
BATCH_BYTES = 4096               # ≤ MIN_LINK_BYTES_PER_S × LEASE_S / 2


def session_config(listen: list[str], connect: list[str]) -> Any:
    """A zenoh.Config with the testbed's fixed settings and the given endpoints."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("transport/link/tx/lease", str(int(LEASE_S * 1000)))
    c.insert_json5("transport/link/tx/batch_size", str(BATCH_BYTES))
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("transport/shared_memory/enabled", "false")
    return c


def open_session(listen: list[str], connect: list[str]) -> Any:
    """Open a zenoh.Session (shm off, multicast scouting off, gossip off, explicit endpoints)."""
    import zenoh

    if not listen and not connect:
        raise ValueError("open_session: give at least one listen or connect endpoint")
    for ep in [*listen, *connect]:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
    try:
        return zenoh.open(session_config(listen, connect))
    except Exception as e:  # zenoh.ZError (port in use, bad locator, ...): one clear line
        raise ValueError(f"cannot open a Zenoh session (listen={list(listen)}, "
                         f"connect={list(connect)}): {e}") from None


def bulk_publisher(session: Any, key: str) -> Any:
    """Publisher for bulk data: BLOCK + RELIABLE (blocks the caller while the link is busy)."""
    import zenoh

    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE, express=False)


def telemetry_publisher(session: Any, key: str) -> Any:
    """Publisher for telemetry: DROP + express (never holds back the caller)."""
    import zenoh

    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, express=True)


def query_msgpack(session: Any, key: str, timeout_s: float = 1.0) -> dict[str, Any] | None:
    """GET `key` and return the first reply decoded as a msgpack map (None if none/invalid)."""
    replies = session.get(key, timeout=timeout_s)
    for reply in replies:
        ok = reply.ok
        if ok is None:
            continue
        try:
            obj = msgpack.unpackb(ok.payload.to_bytes(), raw=False)
        except Exception:
            return None
        return obj if isinstance(obj, dict) else None
    return None


class NetemCapacityOracle:
    """The capacity netem applies right now, from the queryable `control/netem/capacity`
    on the management session. Reply (msgpack map): {"up_bps": float, "down_bps": float,
    "share": float, "t_s": float}; up_bps/down_bps are the RAW trace capacities (before
    share), so D = up_bps × Δt × share as for the in-process link."""

    def __init__(self, mgmt_session: Any, direction: str = "up", timeout_s: float = 0.5):
        if direction not in ("up", "down"):
            raise ValueError(f"direction {direction!r}: expected up or down")
        self._session, self._dir, self._timeout = mgmt_session, direction, timeout_s
        self.last_bps: float | None = None

    def capacity_bps(self) -> float | None:
        """Raw trace capacity of the direction (bit/s), or the last value if no reply."""
        rep = query_msgpack(self._session, keys.NETEM_CAPACITY, self._timeout)
        if rep is not None:
            v = rep.get(f"{self._dir}_bps")
            if isinstance(v, int | float) and not isinstance(v, bool) and v >= 0:
                self.last_bps = float(v)
        return self.last_bps
