"""Run the edge service on real Zenoh sessions (`adaptslam edge`).

Zenoh subscriber callbacks only enqueue (bounded queue; overflow is counted); one worker thread
runs `EdgeService.handle` and `tick` every `tick_s`. `control/edge/stats` (queryable on the
data session and, if configured, the management session) replies with the counters as msgpack.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgpack

from edge.service import EdgeParams, EdgeService
from edge.store import EdgeStore
from wire import keys
from wire.session import open_session
from wire.telemetry import NullSink, TelemetrySink, ZenohTelemetrySink
from wire.transport import ZenohEndpoint

log = logging.getLogger(__name__)


@dataclass
class RunnerConfig:
    """Endpoints, store path (None = in memory) and service parameters."""

    listen: list[str] = field(default_factory=lambda: ["tcp/0.0.0.0:7447"])
    connect: list[str] = field(default_factory=list)
    mgmt_listen: list[str] = field(default_factory=list)
    mgmt_connect: list[str] = field(default_factory=list)
    store: str | None = None
    tick_s: float = 0.1
    max_inbox: int = 100_000
    params: EdgeParams = field(default_factory=EdgeParams)


class _QueuedEndpoint:
    """Wraps a ZenohEndpoint so subscriber callbacks enqueue instead of running the service."""

    def __init__(self, ep: ZenohEndpoint, inbox: queue.Queue, counters: dict[str, int]):
        self._ep, self._inbox, self._counters = ep, inbox, counters

    def subscribe(self, key: str, callback: Any) -> None:
        def enqueue(k: str, d: bytes) -> None:
            try:
                self._inbox.put_nowait((k, d))
            except queue.Full:
                self._counters["inbox_overflow"] = self._counters.get("inbox_overflow", 0) + 1

        self._ep.subscribe(key, enqueue)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ep, name)


def run_edge(cfg: RunnerConfig, stop: threading.Event | None = None) -> dict[str, object]:
    """Serve until `stop` is set (or SIGTERM/SIGINT in the main thread); returns the counters."""
    stop = stop or threading.Event()
    data = open_session(cfg.listen, cfg.connect)
    mgmt = open_session(cfg.mgmt_listen, cfg.mgmt_connect) if (
        cfg.mgmt_listen or cfg.mgmt_connect) else None
    def tel(dev: str) -> TelemetrySink:
        return ZenohTelemetrySink(mgmt, "edge", dev) if mgmt is not None else NullSink()
    store = EdgeStore(cfg.store) if cfg.store else None
    inbox: queue.Queue = queue.Queue(maxsize=cfg.max_inbox)
    extra: dict[str, int] = {}
    zep = ZenohEndpoint(data)
    service = EdgeService(_QueuedEndpoint(zep, inbox, extra), store, cfg.params, tel)  # type: ignore[arg-type]
    if store is not None:
        for dev in store.devices():
            service.maps[dev] = service._load(dev)
            service.maps[dev].last_seen = service.clock()
    service.start()

    def on_query(query: Any) -> None:
        snap = service.snapshot()
        snap.update(extra)
        snap["inbox"] = inbox.qsize()
        query.reply(keys.EDGE_STATS, msgpack.packb(snap, use_bin_type=True))

    # stats on both sessions: the management network (collector) and the data path (devices)
    queryables = [sess.declare_queryable(keys.EDGE_STATS, on_query)
                  for sess in (data, mgmt) if sess is not None]
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    log.info("edge listening on %s (store %s)", cfg.listen, cfg.store or "memory")
    print(f"edge ready listen={cfg.listen} store={cfg.store}", flush=True)
    next_tick = time.monotonic()
    try:
        while not stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            try:
                k, d = inbox.get(timeout=timeout)
                service.handle(k, d)
            except queue.Empty:
                pass
            if time.monotonic() >= next_tick:
                service.tick()
                next_tick = time.monotonic() + cfg.tick_s
    finally:
        for q in queryables:
            q.undeclare()
        zep.close()
        if store is not None:
            store.close()
        data.close()
        if mgmt is not None:
            mgmt.close()
    out = service.snapshot()
    out.update(extra)
    return out
