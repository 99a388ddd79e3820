"""Message transport between device and edge: one interface, two implementations.

`Endpoint` is one side of a link: `send(key, data)` queues bulk bytes (False when the bounded
queue is full: the caller keeps the item and retries later), `subscribe(key, callback)` with
callback(key, data) on arrival, byte accounting, and `capacity_bps()` — the oracle: the raw
capacity of the outgoing direction right now (bit/s, before the SLAM share) or None when the
endpoint cannot know it.

Implementations: `ZenohEndpoint` (real Zenoh session, a dedicated sender thread draining a
bounded queue through BLOCK + RELIABLE publishers) and `wire.inproc.InProcLink` (a trace-driven
link model in sequence time, for tests and sweeps).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from wire.session import bulk_publisher

log = logging.getLogger(__name__)
Callback = Callable[[str, bytes], None]


class Endpoint(Protocol):
    """One side of a device↔edge link."""

    def send(self, key: str, data: bytes) -> bool:
        """Queue `data` for `key`; False (nothing queued) when the bounded queue is full."""
        ...

    def subscribe(self, key: str, callback: Callback) -> None:
        """Call callback(key, data) for each message arriving on `key` (wildcards allowed)."""
        ...

    def queued_bytes(self) -> int:
        """Bytes accepted by send() that have not left this endpoint yet."""
        ...

    def capacity_bps(self) -> float | None:
        """Oracle: raw capacity of the outgoing direction now (bit/s), None if unknown."""
        ...

    def stats(self) -> dict[str, float]:
        """Counters: sent_msgs, sent_bytes, rejected_full, received_msgs, received_bytes."""
        ...

    def close(self) -> None:
        """Stop sending/receiving and release resources."""
        ...


class ZenohEndpoint:
    """Endpoint on a real Zenoh session. A dedicated sender thread drains a bounded FIFO
    (max_queue_bytes) through one BLOCK + RELIABLE publisher per key, so a busy or stalled
    link never blocks the caller (the SLAM loop); put() blocking only stalls the sender."""

    def __init__(self, session: Any, max_queue_bytes: int = 4 << 20,
                 oracle: Callable[[], float | None] | None = None):
        self._session = session
        self._max = int(max_queue_bytes)
        self._oracle = oracle
        self._q: collections.deque[tuple[str, bytes]] = collections.deque()
        self._queued = 0
        self._in_put = 0
        self._cv = threading.Condition()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._closed = False
        self._stats = {"sent_msgs": 0, "sent_bytes": 0, "rejected_full": 0,
                       "received_msgs": 0, "received_bytes": 0, "send_errors": 0}
        self._thread = threading.Thread(target=self._run, name="zenoh-sender", daemon=True)
        self._thread.start()

    def send(self, key: str, data: bytes) -> bool:
        """Queue bytes; False if the queue would exceed max_queue_bytes (never blocks)."""
        with self._cv:
            if self._closed:
                return False
            if self._queued + self._in_put + len(data) > self._max and (self._q or self._in_put):
                self._stats["rejected_full"] += 1
                return False
            self._q.append((key, bytes(data)))
            self._queued += len(data)
            self._cv.notify()
        return True

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                key, data = self._q.popleft()
                self._queued -= len(data)
                self._in_put = len(data)
            try:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = bulk_publisher(self._session, key)
                    self._pubs[key] = pub
                pub.put(data)   # BLOCK: waits while the transport is congested
                ok = True
            except Exception as e:  # session closing or transport error: count, go on
                log.warning("zenoh put on %s failed: %s", key, e)
                ok = False
            with self._cv:
                self._in_put = 0
                if ok:
                    self._stats["sent_msgs"] += 1
                    self._stats["sent_bytes"] += len(data)
                else:
                    self._stats["send_errors"] += 1
                self._cv.notify_all()

    def subscribe(self, key: str, callback: Callback) -> None:
        """Declare a subscriber; the callback runs on a Zenoh thread and must not raise."""

        def on_sample(sample: Any) -> None:
            data = sample.payload.to_bytes()
            with self._cv:
                self._stats["received_msgs"] += 1
                self._stats["received_bytes"] += len(data)
            try:
                callback(str(sample.key_expr), data)
            except Exception:   # a handler bug must not kill the Zenoh thread
                log.exception("subscriber callback for %s failed", key)

        self._subs.append(self._session.declare_subscriber(key, on_sample))

    def queued_bytes(self) -> int:
        """Bytes waiting in the queue or inside the current put()."""
        with self._cv:
            return self._queued + self._in_put

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until the queue is empty (True) or the timeout passes (False)."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while self._q or self._in_put:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def capacity_bps(self) -> float | None:
        """Oracle from the configured source (e.g. NetemCapacityOracle), else None."""
        return self._oracle() if self._oracle else None

    def stats(self) -> dict[str, float]:
        """Copy of the counters."""
        with self._cv:
            return dict(self._stats)

    def close(self) -> None:
        """Stop the sender thread (pending messages are dropped) and undeclare everything."""
        with self._cv:
            self._closed = True
            self._q.clear()
            self._queued = 0
            self._cv.notify_all()
        self._thread.join(timeout=2.0)
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        self._subs.clear()
        self._pubs.clear()
