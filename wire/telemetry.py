"""Telemetry sinks: where the device/edge/netem report what they do (INTERFACES.md).

`TelemetrySink.emit(kind, seq_time_s, payload)`; kinds and payload keys in
`wire.schemas.TELEMETRY_KINDS`. Payload values are converted to plain msgpack types (numpy
arrays → lists, numpy scalars → Python numbers).
"""

from __future__ import annotations

import threading
import time
from typing import Any, Protocol

import numpy as np

from wire import keys
from wire.schemas import Telemetry, decode_telemetry, encode_telemetry

RELIABLE_KINDS = frozenset({"run"})   # published BLOCK + RELIABLE (all others DROP + express)
LINGER_S = 1.0                        # linger(): time for the last records to leave


class TelemetrySink(Protocol):
    """Anything telemetry can be emitted to."""

    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        """Record one telemetry item of `kind` at sequence time `seq_time_s` (seconds)."""
        ...


def plain(v: Any) -> Any:
    """Convert numpy values (recursively) to msgpack-serialisable Python values."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


class ListSink:
    """In-memory sink for in-process runs and tests; every record is validated by a wire
    round trip, so what is stored is exactly what a ZenohTelemetrySink would deliver."""

    def __init__(self, role: str = "device", device_id: str = "dev0"):
        self.role, self.device_id = role, keys.check_device_id(device_id)
        self.records: list[Telemetry] = []
        self._lock = threading.Lock()

    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        """Append one validated Telemetry record."""
        t = Telemetry(self.role, self.device_id, kind, float(seq_time_s), time.time(),
                      plain(payload))
        rec = decode_telemetry(encode_telemetry(t))
        with self._lock:
            self.records.append(rec)

    def of_kind(self, kind: str) -> list[Telemetry]:
        """Records of one kind, in emission order."""
        with self._lock:
            return [r for r in self.records if r.kind == kind]


class ZenohTelemetrySink:
    """Publishes telemetry on `telemetry/<role>/<dev>/<kind>` with DROP + express, except the
    RELIABLE_KINDS (a run's start/end), which are BLOCK + RELIABLE: a lost end left the
    evaluation waiting for a run that had finished (Fig. 6, 1 run of 3 at 0.25×)."""

    def __init__(self, session: Any, role: str, device_id: str):
        self._session, self.role = session, role
        self.device_id = keys.check_device_id(device_id)
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.emitted = 0

    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        """Encode and publish (never blocks on congestion: DROP)."""
        from wire.session import bulk_publisher, telemetry_publisher

        t = Telemetry(self.role, self.device_id, kind, float(seq_time_s), time.time(),
                      plain(payload))
        data = encode_telemetry(t)
        with self._lock:
            pub = self._pubs.get(kind)
            if pub is None:
                key = keys.telemetry(self.role, self.device_id, kind)
                # a run's start/end delimit it for the evaluation: never dropped
                pub = (bulk_publisher(self._session, key) if kind in RELIABLE_KINDS
                       else telemetry_publisher(self._session, key))
                self._pubs[kind] = pub
            pub.put(data)
            self.emitted += 1

    def linger(self, seconds: float = LINGER_S) -> None:
        """Give the records already put time to leave before the session is closed (a put
        only queues; closing the session right after it may discard the queue)."""
        if self.emitted:
            time.sleep(seconds)

    def close(self) -> None:
        """Undeclare the publishers (the session stays open; its owner closes it)."""
        with self._lock:
            for p in self._pubs.values():
                p.undeclare()
            self._pubs.clear()


class NullSink:
    """Discards everything."""

    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        """Do nothing."""
        return None
