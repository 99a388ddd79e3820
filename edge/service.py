"""The edge service: receives keyframes, keeps each device's global map, closes loops,
optimises, persists, acknowledges and sends map updates back.

Transport-agnostic: it talks to a `wire.transport.Endpoint` (Zenoh or the in-process link).
`handle(key, data)` processes one message; `tick(now_s)` does the periodic work (optimise,
publish a new map version, downlink to devices behind, free devices silent for longer than
`device_timeout_s`). Both must be called from ONE thread (the Zenoh runner queues incoming
messages to its worker; the in-process link calls them synchronously). A bad message is
counted (by reason) and logged, never raised. IMU deltas of stored keyframes are counted as
imu_factors (in a device's VI graph), imu_rejected (refused by it, edge.vi_graph) or
imu_ignored (no camera–IMU calibration in the uploads).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from edge.global_map import DeviceMap, MapParams
from edge.store import EdgeStore
from wire import keys
from wire.schemas import (
    KeyframeUpload,
    KfAck,
    MapAck,
    MapDownlink,
    WireError,
    WireVersionError,
    decode,
    encode,
)
from wire.telemetry import NullSink, TelemetrySink
from wire.transport import Endpoint

log = logging.getLogger(__name__)

COUNTERS = ("rx_msgs", "rx_bytes", "rejected", "rejected_decode", "rejected_version",
            "rejected_key", "rejected_type", "duplicates", "stored", "loops", "versions",
            "downlinks", "acks", "map_acks", "devices_freed", "devices_loaded", "handler_errors",
            "imu_factors", "imu_rejected", "imu_ignored")


@dataclass
class EdgeParams:
    """Service timing (seconds of the service clock) and map parameters."""

    version_period_s: float = 1.0      # publish a new map version at most this often
    resend_s: float = 2.0              # resend a downlink the device has not acked: at least
    rto_rtts: float = 2.0              # … and this many measured send→ack round trips
    max_rto_s: float = 120.0
    device_timeout_s: float = 30.0     # free a device's in-memory state after silence
    loop_iters: int = 5                # extra iSAM2 iterations after a loop
    map: MapParams = field(default_factory=MapParams)


def load_device_map(store: EdgeStore, dev: str, params: EdgeParams | None = None
                    ) -> DeviceMap:
    """Rebuild device `dev`'s map from `store`: stored keyframes in arrival order (no loop
    search), the stored loops, one optimisation, then the stored versions replayed."""
    p = params or EdgeParams()
    m = DeviceMap(dev, p.map)
    msgs = store.keyframes(dev)
    for b in msgs:
        kf = decode(b, KeyframeUpload)
        assert isinstance(kf, KeyframeUpload)
        m.insert(kf, detect=False)
    for a, b, T, _ in store.loops(dev):
        m.add_loop(a, b, T)
    if msgs:
        m.optimise(p.loop_iters)
    for v, ids, poses in store.versions(dev):
        m.apply_version(v, ids, poses)
    return m


class EdgeService:
    """See module doc. `store` None = an in-memory SQLite store (no restart recovery, but a
    device freed after a timeout is still reloaded when it comes back)."""

    def __init__(self, endpoint: Endpoint, store: EdgeStore | None,
                 params: EdgeParams | None = None,
                 telemetry: TelemetrySink | Callable[[str], TelemetrySink] | None = None,
                 clock: Callable[[], float] = time.monotonic, log_every: int = 1000):
        self.ep = endpoint
        self.store = store if store is not None else EdgeStore(":memory:")
        self.p = params or EdgeParams()
        # telemetry per device: a factory device_id -> sink, or one sink for all devices
        if callable(telemetry) and not hasattr(telemetry, "emit"):
            self._tel_factory: Callable[[str], TelemetrySink] = telemetry
        else:
            one: TelemetrySink = telemetry if telemetry is not None else NullSink()  # type: ignore[assignment]
            self._tel_factory = lambda _dev: one
        self._tels: dict[str, TelemetrySink] = {}
        self._loop_emitted: dict[tuple[str, str], int] = {}   # last loop counter sent
        self.clock = clock
        self.maps: dict[str, DeviceMap] = {}
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._last_version_at = -1e18
        self._log_every = log_every
        self._snapshot: dict[str, object] = {}
        self._snap_lock = threading.Lock()

    def start(self) -> None:
        """Subscribe to every device's uploads and map acks."""
        self.ep.subscribe(keys.KF_UP_ALL, self.handle)
        self.ep.subscribe(keys.MAP_ACK_ALL, self.handle)

    def _tel(self, m: DeviceMap, kind: str, payload: dict) -> None:
        """Emit for device m at the device's sequence time (estimated from its heartbeats)."""
        sink = self._tels.get(m.device_id)
        if sink is None:
            sink = self._tels[m.device_id] = self._tel_factory(m.device_id)
        try:
            sink.emit(kind, m.seq_time(self.clock()), payload)
        except Exception as e:   # telemetry must never stop the service
            log.warning("telemetry %s failed: %s", kind, e)

    # ---------------------------------------------------------------- messages
    def _reject(self, reason: str, key: str, err: Exception | str) -> None:
        self.counters["rejected"] += 1
        self.counters[f"rejected_{reason}"] += 1
        n = self.counters["rejected"]
        if n <= 5 or n % self._log_every == 0:
            log.warning("rejected message #%d on %s (%s): %s", n, key, reason, err)

    def handle(self, key: str, data: bytes) -> None:
        """Process one incoming message (never raises)."""
        try:
            self._handle(key, data)
        finally:
            self._publish_snapshot()

    def _handle(self, key: str, data: bytes) -> None:
        self.counters["rx_msgs"] += 1
        self.counters["rx_bytes"] += len(data)
        try:
            dev = keys.device_of(key)
            msg = decode(data)
        except WireVersionError as e:
            return self._reject("version", key, e)
        except (WireError, ValueError) as e:
            return self._reject("decode", key, e)
        if getattr(msg, "device_id", None) != dev:
            return self._reject("key", key, f"device_id {getattr(msg, 'device_id', None)!r}")
        try:
            if isinstance(msg, KeyframeUpload) and key == keys.kf_up(dev):
                self._on_keyframe(msg, data)
            elif isinstance(msg, MapAck) and key == keys.map_ack(dev):
                self._on_map_ack(msg)
            else:
                self._reject("type", key, f"{type(msg).__name__} not expected here")
        except Exception as e:   # a bug in processing must not stop the service
            self.counters["handler_errors"] += 1
            log.exception("handling %s failed: %s", key, e)
        return None

    def _device(self, dev: str) -> DeviceMap:
        m = self.maps.get(dev)
        if m is None:
            m = self._load(dev)
            self.maps[dev] = m
        m.last_seen = self.clock()
        return m

    def _load(self, dev: str) -> DeviceMap:
        """A device's map from the store (empty if none): keyframes, loops, versions."""
        m = load_device_map(self.store, dev, self.p)
        if m.kfs:
            self.counters["devices_loaded"] += 1
            log.info("device %s: reloaded %d keyframes, %d loops, map version %d",
                     dev, len(m.kfs), len(m.loops), m.version)
        return m

    def global_map(self, dev: str) -> DeviceMap | None:
        """Device `dev`'s global map: the live one, else rebuilt from the store (as on a
        restart; not kept in memory); None if the edge never stored a keyframe of it."""
        m = self.maps.get(dev)
        if m is None and self.store.keyframe_ids(dev):
            m = load_device_map(self.store, dev, self.p)
        return m

    def _on_keyframe(self, kf: KeyframeUpload, raw: bytes) -> None:
        m = self._device(kf.device_id)
        if kf.kf_id in m:
            self.counters["duplicates"] += 1
        else:
            self.store.add_keyframe(kf.device_id, kf.kf_id, raw)   # durable before ack
            t0 = time.perf_counter()
            before = m.imu_counts()
            loops = m.insert(kf)
            self.counters["stored"] += 1
            self._tel(m, "kf_event", {"kf_id": kf.kf_id, "event": "received"})
            self._emit_loop_stats(m)
            for lc in loops:
                self.store.add_loop(kf.device_id, lc.cand_id, lc.query_id,
                                    lc.T_cand_query, lc.inliers)
                self.counters["loops"] += 1
                log.info("device %s: loop %d-%d (%d inliers)", kf.device_id, lc.cand_id,
                         lc.query_id, lc.inliers)
            m.optimise(self.p.loop_iters if loops else 1)
            # after the update: a batch the solver refuses turns its IMU factors into rejects
            for name, a, b in zip(("imu_factors", "imu_rejected", "imu_ignored"), before,
                                  m.imu_counts(), strict=True):
                self.counters[name] += b - a
            self._tel(m, "latency", {"stage": "edge_optimisation", "kf_id": kf.kf_id,
                                     "loops": len(loops),
                                     "ms": (time.perf_counter() - t0) * 1e3})
        ack = KfAck(kf.device_id, np.array([kf.kf_id]), m.version, len(m.kfs))
        self.ep.send(keys.ack(kf.device_id), encode(ack))
        self.counters["acks"] += 1

    def _emit_loop_stats(self, m: DeviceMap) -> None:
        """The loop funnel's cumulative counters (queries, retrieved, verified, accepted) as
        telemetry counters `loop_<name>`, each when it changed: a store replay detects no
        loops, so the evaluation of a compose run takes the funnel from these."""
        for name, value in m.loop_stats.items():
            key = (m.device_id, name)
            if self._loop_emitted.get(key) != value:
                self._loop_emitted[key] = value
                self._tel(m, "counter", {"name": f"loop_{name}", "value": value})

    def _on_map_ack(self, mack: MapAck) -> None:
        m = self._device(mack.device_id)
        m.last_seq_time, m.last_seq_at = mack.seq_time_s, self.clock()
        self.counters["map_acks"] += 1
        if mack.map_version > m.version:
            # the device is ahead of this edge's history (should not happen with the store):
            # send it everything as a full map at a fresh version.
            m.acked_version = 0
            m.last_sent_version = 0
        else:
            if mack.map_version > m.acked_version:
                if m.acked_version < m.last_sent_version <= mack.map_version \
                        and m.down_resends == 0:      # Karn: a resent version's ack is ambiguous
                    rtt = self.clock() - m.last_sent_at
                    m.down_rtt_s = rtt if m.down_rtt_s is None else \
                        0.75 * m.down_rtt_s + 0.25 * rtt
                m.acked_version = mack.map_version
                m.down_resends = 0
            elif mack.map_version < m.acked_version:   # device restarted or lost a map
                m.acked_version = mack.map_version
                m.last_sent_version = 0

    # ---------------------------------------------------------------- periodic
    def tick(self, now: float | None = None) -> None:
        """Periodic work: versions, downlinks, device timeouts (never raises)."""
        now = self.clock() if now is None else now
        try:
            if now - self._last_version_at >= self.p.version_period_s:
                self._last_version_at = now
                for m in self.maps.values():
                    self._version(m, now)
            for m in list(self.maps.values()):
                self._downlink(m, now)
            for dev, m in list(self.maps.items()):
                if now - m.last_seen > self.p.device_timeout_s:
                    del self.maps[dev]
                    self.counters["devices_freed"] += 1
                    self._tel(m, "fault", {"what": "device_freed", "device": dev})
                    self._tels.pop(dev, None)
                    log.info("device %s: silent %.1f s, state freed", dev, now - m.last_seen)
        except Exception as e:
            self.counters["handler_errors"] += 1
            log.exception("edge tick failed: %s", e)
        self._publish_snapshot()

    def _version(self, m: DeviceMap, now: float) -> None:
        new = m.new_version()
        if new is None:
            return
        v, ids, poses = new
        self.store.add_version(m.device_id, v, ids, poses)   # durable before sending
        self.counters["versions"] += 1
        for k in ids.tolist():
            self._tel(m, "kf_event", {"kf_id": k, "event": "in_map"})

    def _downlink(self, m: DeviceMap, now: float) -> None:
        if m.version <= m.acked_version:
            return
        # one downlink in flight: a newer version waits for the ack of the last one sent, or
        # its timeout. Each downlink carries every change since the acked version, so sending
        # a version a second on a slow downlink (Fig. 6: acks of maps queue behind keyframes on
        # the uplink) filled it with ever-growing copies, and keyframe acks queued behind them
        if m.last_sent_version > m.acked_version and now - m.last_sent_at < self._rto(m):
            return
        ids, poses = m.changes_since(m.acked_version)
        msg = MapDownlink(m.device_id, m.version, m.acked_version, ids, poses,
                          n_loops=len(m.loops), full=m.acked_version == 0)
        data = encode(msg)
        if self.ep.send(keys.map_down(m.device_id), data):
            m.down_resends = m.down_resends + 1 if m.last_sent_version > m.acked_version else 0
            m.last_sent_version, m.last_sent_at = m.version, now
            self.counters["downlinks"] += 1
            self._tel(m, "bytes", {"direction": "down", "bytes": len(data), "window_s": 0.0})

    def _rto(self, m: DeviceMap) -> float:
        """Downlink timeout, service seconds: max(resend_s, rto_rtts × RTT), doubled per
        resend of the unacked version (backoff), ≤ max_rto_s."""
        rtt = m.down_rtt_s or 0.0
        base = max(self.p.resend_s, self.p.rto_rtts * rtt)
        return min(self.p.max_rto_s, base * 2.0 ** min(m.down_resends, 16))

    # ---------------------------------------------------------------- introspection
    def _publish_snapshot(self) -> None:
        snap: dict[str, object] = dict(self.counters)
        snap["devices"] = {d: {"n_kf": len(m.kfs), "version": m.version,
                               "acked_version": m.acked_version, "loops": len(m.loops),
                               "stale_links": m.graph.n_stale_links,
                               "imu_rejected": dict(getattr(m.graph, "imu_rejected", {})),
                               "imu_split": getattr(m.graph, "n_split", 0),
                               **m.graph.solver_stats()}
                           for d, m in self.maps.items()}
        with self._snap_lock:
            self._snapshot = snap

    def snapshot(self) -> dict[str, object]:
        """Counters + per-device summary (safe to call from any thread)."""
        with self._snap_lock:
            return dict(self._snapshot)
