"""The device's side of the offload loop: upload selection under a byte budget, acks, map merge.

`Uploader` implements the `EdgeLink` protocol the device loop calls:
    on_keyframe(kf, covis=None)   a keyframe was inserted (slam.map.KeyFrame; covis = {other
                                  keyframe id: shared map points}, default kf.extra["covis"])
    on_keyframe_removed(kf_id)    the device culled a keyframe (it stops being a candidate)
    on_covisibility(rows)         local mapping changed covisibility ({kf id: {other: shared
                                  points}}, e.g. after point fusion): graph + messages follow
    tick(seq_time_s)              called once per frame; every `upload.window_s` it uploads
    poll_map() -> [(kf_id, T_w_c)] optimised poses merged since the last poll (K_g,user)
    close()

Every window Δt: D = capacity × Δt × share (bytes). With `kf_fraction` f (Fig. 4: "half of
all keyframes uploaded") the budget is instead cumulative: D = f × (bytes of every keyframe
created so far) − (bytes uploaded so far, first sends only), the link not being the limit.
Δt is sequence time; with a wall-clock link (netem) and a time-scale s, the window lasts Δt / s
wall seconds, and D uses that.
  --budget oracle:    capacity = the link's current raw capacity (`Endpoint.capacity_bps()`:
                      the in-process link's trace, or netem's `control/netem/capacity`).
  --budget estimated: D = r̂ × Δt with r̂ the device's own delivery-rate estimate (what it
                      gets, share already included): per acked keyframe, B / (t_ack −
                      max(t_sent, t_previous_ack)), EWMA α = 0.25 (BBR-style: back-to-back
                      acks measure the bottleneck rate). Before the first ack, one keyframe
                      per window is sent as a probe.
The budget is a token bucket (unused budget carries over, capped at D + the largest message)
and nothing is sent while more than one window of bytes (plus one message) is still queued
at the sender or sent and not yet acked (in TCP buffers, at the bottleneck). The
upload policy picks K' ⊆ K \\ K_g,edge with d(K') ≤ tokens (`select_upload`); d = the
encoded message size (its reference poses as of registration; the tokens are charged the bytes
actually sent). Sent-but-unacked keyframes are excluded; without an ack by their deadline
they become candidates again (the edge dedupes by id, so a resend is never applied twice).
Deadline = max(sent, last ack) + `retx_s` + 2 × size / the slowest link rate of the last 10
windows (oracle capacity × share, else the delivery estimate): on a slow, fluctuating link a
keyframe's ack legitimately takes longer than `retx_s`, and resending it then only queues the
same bytes again (Fig. 6 at foot1 × 0.003 × 0.25: 22 of 36 messages were such resends with a
fixed 5 s, 13 of 35 with a deadline from the rate at send time). Acked ids form
K_g,edge. A message carries, besides the keyframe's pose, the
device's current poses of the sent keyframes the edge will link it to (`_ref_ids`; schema v3),
read together under the device map's lock (`attach_pose_lock`): the edge's between-factors
then stay right although merging the edge's map moves the device's world frame.
Map downlinks newer than the merged version are merged (poses → K_g,user, anchor candidates)
and acked with a MapAck, which is also sent every window as a heartbeat so a restarted edge
resends what the device lacks.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from device.upload_message import CameraInfo, imu_delta_of, keyframe_message
from wire import keys
from wire.imu import compose
from wire.schemas import (
    ImuDelta,
    KeyframeUpload,
    KfAck,
    MapAck,
    MapDownlink,
    WireError,
    decode,
    encode,
)
from wire.telemetry import NullSink, TelemetrySink
from wire.transport import Endpoint

log = logging.getLogger(__name__)


class EdgeLink(Protocol):
    """What the device loop needs from its connection to the edge."""

    def on_keyframe(self, kf: Any, covis: Mapping[int, int] | None = None) -> None: ...
    def on_keyframe_removed(self, kf_id: int) -> None: ...
    def on_covisibility(self, rows: Mapping[int, Mapping[int, int]]) -> None: ...
    def tick(self, seq_time_s: float) -> None: ...
    def poll_map(self) -> list[tuple[int, np.ndarray]]: ...
    def close(self) -> None: ...


@dataclass
class UploadStats:
    """Per-window records (seq time s, D bytes, sent bytes, candidate bytes) and counters."""

    windows: list[tuple[float, float, int, int]] = field(default_factory=list)
    sent_msgs: int = 0
    sent_bytes: int = 0
    resent: int = 0            # messages for keyframes that had been sent before
    retx_timeouts: int = 0     # unacked keyframes returned to the candidates after retx_s
    queue_full: int = 0
    acks: int = 0
    maps_merged: int = 0
    maps_rejected: int = 0
    bad_messages: int = 0

    def link_use(self) -> float | None:
        """Σ sent / Σ D over windows where the budget binds (candidate bytes > D)."""
        b = [(d, s) for _, d, s, c in self.windows if c > d and d > 0]
        tot = sum(d for d, _ in b)
        return sum(s for _, s in b) / tot if tot > 0 else None


class Uploader:
    """EdgeLink over a wire Endpoint (see module doc)."""

    def __init__(self, endpoint: Endpoint, camera: CameraInfo, *, device_id: str = "dev0",
                 window_s: float = 1.0, share: float = 1.0, budget: str = "oracle",
                 policy: Any = None, policy_name: str = "adaptslam", selection_cfg: Any = None,
                 inertial: bool = False, telemetry: TelemetrySink | None = None,
                 clock: Callable[[], float] | None = None, retx_s: float | None = None,
                 ewma_alpha: float = 0.25, time_scale: float = 1.0,
                 kf_fraction: float | None = None, n_refs: int = 8,
                 pose_lock: Any = None, candidate_horizon_s: float | None = None):
        from slam.uncertainty import PoseGraph

        if budget not in ("oracle", "estimated"):
            raise ValueError(f"budget {budget!r}: expected oracle or estimated")
        if window_s <= 0 or not 0 < share <= 1:
            raise ValueError("window_s must be > 0 and share in (0, 1]")
        if time_scale <= 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        if kf_fraction is not None and not 0 < kf_fraction <= 1:
            raise ValueError(f"kf_fraction must be in (0, 1], got {kf_fraction}")
        if candidate_horizon_s is not None and not candidate_horizon_s > 0:
            raise ValueError(f"candidate_horizon_s must be > 0, got {candidate_horizon_s}")
        self.kf_fraction = kf_fraction
        # ablation (not the paper): keyframes registered more than this many sequence seconds
        # ago stop being candidates (None: every keyframe not on the edge, Problem 2 as written)
        self.horizon_s = candidate_horizon_s
        self._registered_at: dict[int, float] = {}
        self._created_bytes = 0        # Σ sizes of every keyframe registered (kf_fraction)
        self._first_sent_bytes = 0     # Σ sizes of keyframes sent at least once
        if policy is None:
            from slam.selection.base import get_policy
            policy = get_policy(policy_name, selection_cfg)
        self.ep, self.cam, self.dev = endpoint, camera, keys.check_device_id(device_id)
        self.window_s, self.share, self.budget = window_s, share, budget
        # Windows run in sequence time; the oracle capacity (netem) and the estimated rate (wall
        # clock) are per wall second. A window of Δt sequence seconds lasts Δt / time_scale
        # wall seconds (link.time_scale; 1 where the link itself runs in sequence time).
        self.wall_window_s = window_s / time_scale
        self.policy, self.inertial = policy, inertial
        self.tel = telemetry or NullSink()
        if clock is None:   # wall clock since construction (acks arrive between ticks)
            t_origin = time.monotonic()
            clock = lambda: time.monotonic() - t_origin  # noqa: E731
        self._clock = clock
        self.retx_s = retx_s if retx_s is not None else max(5.0, 5 * window_s)
        self.alpha = ewma_alpha
        min_w = getattr(selection_cfg, "min_covis_weight", 1) if selection_cfg else 1
        imu_w = getattr(selection_cfg, "imu_weight", 500.0) if selection_cfg else 500.0
        self.graph = PoseGraph(imu_weight=imu_w, min_covis_weight=min_w)
        self._lock = threading.RLock()
        self._kfs: dict[int, Any] = {}
        self._covis: dict[int, dict[int, int]] = {}
        self._sizes: dict[int, int] = {}
        self._imu: dict[int, ImuDelta] = {}
        self._ever_sent: set[int] = set()
        self._removed: set[int] = set()                    # culled on the device
        self.n_refs = int(n_refs)
        self._pose_lock: Any = pose_lock if pose_lock is not None else threading.RLock()
        self.acked: set[int] = set()                       # K_g,edge
        self.in_flight: dict[int, tuple[float, int]] = {}  # id -> (sent at, bytes)
        self._recent_rates: deque[float] = deque(maxlen=10)   # link B/s of recent windows
        self.edge_poses: dict[int, np.ndarray] = {}        # K_g,user
        self.map_version = 0
        self._updates: list[tuple[int, np.ndarray]] = []
        self._now = 0.0
        self._next_window: float | None = None
        self._tokens = 0.0
        self._rate: float | None = None                    # bytes/s estimate
        self._last_ack_t: float | None = None
        self.stats = UploadStats()
        self.ep.subscribe(keys.ack(self.dev), self._on_message)
        self.ep.subscribe(keys.map_down(self.dev), self._on_message)

    # ---------------------------------------------------------------- device → uploader
    def attach_pose_lock(self, lock: Any) -> None:
        """Read keyframe poses for a message under `lock` (the device map's, slam.map.Map.lock),
        so T_w_c and the reference poses come from one state of the map."""
        self._pose_lock = lock

    def _ref_ids(self, kid: int, sent: set[int]) -> list[int]:
        """Keyframes whose current pose goes with kid's message (schema v3 reference poses):
        the `n_refs` strongest covisible sent keyframes and the nearest earlier sent one (none
        earlier: the first) — the edge links kid to keyframes among these
        (slam.global_pose_graph.link_choice)."""
        cv = self._covis.get(kid, {})
        pool = [k for k in sent if k != kid and k in self._kfs and k not in self._removed]
        strong = sorted((k for k in pool if cv.get(k, 0) > 0), key=lambda k: (-cv[k], k))
        ids = set(strong[:self.n_refs])
        earlier = [k for k in pool if k < kid]
        if earlier:
            ids.add(max(earlier))
        elif pool:
            ids.add(min(pool))
        return sorted(ids)

    def _message(self, kid: int, sent: set[int],
                 imu: ImuDelta | bool | None = True) -> KeyframeUpload:
        """kid's upload with its reference poses, all poses read under the pose lock."""
        with self._pose_lock:
            refs = {k: np.array(self._kfs[k].T_w_c, np.float64)
                    for k in self._ref_ids(kid, sent)}
            return keyframe_message(self._kfs[kid], self._covis[kid], self.cam, self.dev, imu,
                                    refs)

    def now(self) -> float:
        """The clock for ack timing and resend timeouts (the link's time, or wall time)."""
        return self._clock()

    def on_keyframe(self, kf: Any, covis: Mapping[int, int] | None = None) -> None:
        """Register a new keyframe as an upload candidate (size = its encoded message)."""
        cv = dict(covis if covis is not None else getattr(kf, "extra", {}).get("covis", {}))
        with self._lock:
            kid = int(kf.id)
            if kid in self._kfs:
                return
            self.graph.add_keyframe(kid, imu_to_previous=self.inertial and len(self.graph) > 0)
            for other, w in cv.items():
                if other in self.graph and other != kid:
                    self.graph.set_covisibility(kid, int(other), int(w))
            self._kfs[kid], self._covis[kid] = kf, {int(a): int(w) for a, w in cv.items()}
            self._registered_at[kid] = self._now
            delta = imu_delta_of(kf)
            if delta is not None:
                self._imu[kid] = delta
            # size with the reference poses it would carry now (the sent set grows a little)
            self._sizes[kid] = len(encode(self._message(kid, self.acked | set(self.in_flight))))
            self._created_bytes += self._sizes[kid]

    def on_covisibility(self, rows: Mapping[int, Mapping[int, int]]) -> None:
        """Replace the covisibility rows of known keyframes (unknown ids are ignored): the
        upload graph and the messages not yet acked use the new counts (sizes re-measured)."""
        with self._lock:
            for kid, row in rows.items():
                kid = int(kid)
                if kid not in self._kfs:
                    continue
                cv = {int(a): int(w) for a, w in row.items() if int(a) != kid}
                self._covis[kid] = cv
                if kid in self.graph:
                    self.graph.set_covisibility_row(kid, cv)
                if kid not in self.acked:
                    size = len(encode(self._message(kid, self.acked | set(self.in_flight))))
                    self._created_bytes += size - self._sizes.get(kid, size)
                    self._sizes[kid] = size

    def on_keyframe_removed(self, kf_id: int) -> None:
        """The device culled a keyframe: it is no longer a candidate (graph node removed)."""
        with self._lock:
            self._removed.add(int(kf_id))     # its pose no longer follows the device's map
            if kf_id in self._kfs and kf_id not in self.acked and kf_id not in self.in_flight:
                self._kfs.pop(kf_id)
                self._sizes.pop(kf_id, None)
                if kf_id in self.graph:
                    self.graph.remove_keyframe(kf_id)

    def candidates(self) -> list[int]:
        """K \\ K_g,edge minus keyframes in flight (and, with a horizon, older ones)."""
        with self._lock:
            oldest = -np.inf if self.horizon_s is None else self._now - self.horizon_s
            return [k for k in self._kfs if k not in self.acked and k not in self.in_flight
                    and self._registered_at.get(k, self._now) >= oldest]

    # ---------------------------------------------------------------- windows
    def tick(self, seq_time_s: float) -> None:
        """Advance to seq_time_s; run an upload window when one is due."""
        self._now = float(seq_time_s)
        if self._next_window is None:
            self._next_window = self._now
        while self._now >= self._next_window:
            self._window(self._next_window)
            self._next_window += self.window_s

    def _budget(self) -> tuple[float, float | None]:
        cap = self.ep.capacity_bps()
        if self.kf_fraction is not None:
            return max(0.0, self.kf_fraction * self._created_bytes
                       - self._first_sent_bytes), cap
        if self.budget == "oracle":
            return (cap or 0.0) * self.wall_window_s * self.share / 8.0, cap
        if self._rate is None:
            return 0.0, cap
        return self._rate * self.wall_window_s, cap

    def _window(self, t: float) -> None:
        with self._lock:
            now = self.now()
            D, cap = self._budget()
            rate = cap * self.share / 8.0 if cap else self._rate   # B/s on self.now()'s clock
            if rate:
                self._recent_rates.append(rate)
            for k, (sent_at, size) in list(self.in_flight.items()):
                if now > self._resend_after(sent_at, size):
                    del self.in_flight[k]            # back to candidates
                    self.stats.retx_timeouts += 1
            max_msg = max(self._sizes.values(), default=0)
            if self.kf_fraction is None:
                self._tokens = min(self._tokens + D, D + max_msg)
            else:                                  # D is already the cumulative allowance
                self._tokens = D
            cands = self.candidates()
            cand_bytes = sum(self._sizes[c] for c in cands)
            queued = self.ep.queued_bytes()
            budget = self._tokens
            probe = self.budget == "estimated" and self._rate is None and not self.in_flight
            if probe and cands:
                budget = max(budget, min(self._sizes[c] for c in cands))
            if getattr(self.policy, "ignores_budget", False):
                # ORB-SLAM3's global map holds every keyframe: no allowance gates it (Fig. 4's
                # kf_fraction gate made the baseline send 56-75 %); the link still paces it
                budget = max(budget, float(cand_bytes))
            sent = 0
            # bytes sent but not acked sit in the kernel's TCP buffer or the bottleneck queue,
            # where the endpoint's queue does not see them: counting only that queue let Fig. 6's
            # 2.8 kB/s link build minutes of backlog (ack p50 57-194 s, 2-16 keyframes acked)
            unacked = sum(b for _, b in self.in_flight.values())
            window_bytes = (rate or 0.0) * self.wall_window_s   # what the link carries a window
            if cands and budget > 0 and max(queued, unacked) <= window_bytes + max_msg:
                t0 = time.perf_counter()
                on_edge = [k for k in self.acked if k in self.graph]
                chosen = self.policy.select_upload(self.graph, cands, on_edge,
                                                   {c: self._sizes[c] for c in cands}, budget)
                self.tel.emit("latency", t, {"stage": "upload_selection",
                                             "ms": (time.perf_counter() - t0) * 1e3})
                sent_ids = set(self.acked) | set(self.in_flight)
                for c in sorted(chosen):
                    kf = self._kfs[c]
                    data = encode(self._message(c, sent_ids,
                                                self._imu_to_uploaded(c, sent_ids)))
                    if not self.ep.send(keys.kf_up(self.dev), data):
                        self.stats.queue_full += 1
                        break
                    self.in_flight[c] = (now, len(data))
                    sent_ids.add(c)
                    if c in self._ever_sent:
                        self.stats.resent += 1
                    else:
                        self._first_sent_bytes += self._sizes[c]
                    self._ever_sent.add(c)
                    sent += len(data)
                    self.stats.sent_msgs += 1
                    self.stats.sent_bytes += len(data)
                    self.tel.emit("keyframe", t, {"kf_id": c, "t_s": kf.t_ns * 1e-9,
                                                  "role": "uploaded",
                                                  "T_w_b": np.ravel(kf.T_w_c)})
            self._tokens = max(0.0, self._tokens - sent)
            self.stats.windows.append((t, D, sent, cand_bytes))
            self.tel.emit("budget", t, {"D_bytes": D, "window_s": self.window_s,
                                        "source": self.budget, "candidate_bytes": cand_bytes,
                                        "tokens_bytes": budget})
            self.tel.emit("bytes", t, {"direction": "up", "bytes": sent,
                                       "window_s": self.window_s})
            if cap is not None:
                self.tel.emit("capacity", t, {"direction": "up", "bps": cap})
            self._heartbeat(t)

    def _resend_after(self, sent_at: float, size: int) -> float:
        """When an unacked message becomes a candidate again: `retx_s` plus twice its
        transfer time at the slowest link rate of the last windows, counted from its send or
        from the last ack, whichever is later. The transport is reliable and in order, so
        while acks keep arriving the messages ahead of it are still crossing the link, and a
        resend would only queue the same bytes again."""
        slow = min(self._recent_rates) if self._recent_rates else None
        ref = max(sent_at, self._last_ack_t) if self._last_ack_t is not None else sent_at
        return ref + self.retx_s + (2.0 * size / slow if slow else 0.0)

    def _imu_to_uploaded(self, kf_id: int, uploaded: set[int]) -> ImuDelta | None:
        """kf_id's IMU delta re-based on the previous uploaded keyframe (composing the deltas
        of the keyframes in between; stops where a delta is missing)."""
        d = self._imu.get(kf_id)
        seen = {kf_id}
        while d is not None and d.prev_kf_id not in uploaded and d.prev_kf_id in self._imu \
                and d.prev_kf_id not in seen:
            seen.add(d.prev_kf_id)
            d = compose(self._imu[d.prev_kf_id], d)
        return d

    def _heartbeat(self, t: float) -> None:
        self.ep.send(keys.map_ack(self.dev), encode(MapAck(self.dev, self.map_version, t)))

    # ---------------------------------------------------------------- edge → device
    def _on_message(self, key: str, data: bytes) -> None:
        try:
            msg = decode(data)
        except WireError as e:
            self.stats.bad_messages += 1
            log.warning("bad message on %s: %s", key, e)
            return
        if getattr(msg, "device_id", None) != self.dev:
            self.stats.bad_messages += 1
            return
        if isinstance(msg, KfAck) and key == keys.ack(self.dev):
            self._on_ack(msg)
        elif isinstance(msg, MapDownlink) and key == keys.map_down(self.dev):
            self._on_map(msg)
        else:
            self.stats.bad_messages += 1

    def _on_ack(self, ack: KfAck) -> None:
        with self._lock:
            now = self.now()
            for k in ack.kf_ids.tolist():
                if k in self.acked:
                    continue
                self.acked.add(k)
                self.stats.acks += 1
                sent = self.in_flight.pop(k, None)
                if sent is not None:
                    self.tel.emit("latency", self._now, {"stage": "link_transfer", "kf_id": k,
                                                         "ms": (now - sent[0]) * 1e3})
                    start = max(sent[0], self._last_ack_t if self._last_ack_t is not None
                                else sent[0])
                    dt = now - start
                    if dt > 1e-6:
                        r = sent[1] / dt
                        self._rate = r if self._rate is None else (
                            self.alpha * r + (1 - self.alpha) * self._rate)
            self._last_ack_t = now

    def _on_map(self, m: MapDownlink) -> None:
        t0 = time.perf_counter()
        with self._lock:
            if m.version <= self.map_version and not (m.full and m.version != self.map_version):
                self.stats.maps_rejected += 1
                return
            if m.base_version > self.map_version:   # a delta on a version we never merged
                self.stats.maps_rejected += 1
                self._heartbeat(self._now)
                return
            for k, T in zip(m.kf_ids.tolist(), m.T_w_c, strict=True):
                self.edge_poses[k] = T
                self._updates.append((k, T))   # the device loop emits kf_event on_device
            self.map_version = m.version
            self.stats.maps_merged += 1
            self.tel.emit("latency", self._now, {"stage": "map_merge", "version": m.version,
                                                 "ms": (time.perf_counter() - t0) * 1e3})
            self._heartbeat(self._now)

    def poll_map(self) -> list[tuple[int, np.ndarray]]:
        """Optimised poses (kf_id, T_w_c) merged since the last call."""
        with self._lock:
            out, self._updates = self._updates, []
            return out

    def summary(self) -> dict[str, Any]:
        """Counters for the run summary."""
        with self._lock:
            s = self.stats
            return {"uploaded": len(self.acked), "keyframes": len(self._kfs),
                    "in_flight": len(self.in_flight), "sent_msgs": s.sent_msgs,
                    "endpoint_sent_bytes": self.ep.stats().get("sent_bytes"),
                    "sent_bytes": s.sent_bytes, "resent": s.resent,
                    "retx_timeouts": s.retx_timeouts, "acks": s.acks,
                    "maps_merged": s.maps_merged, "map_version": self.map_version,
                    "link_use": s.link_use(), "budget": self.budget,
                    "rate_estimate_Bps": self._rate, "sizes": sorted(self._sizes.values())}

    def close(self) -> None:
        """Nothing to release here (the endpoint's owner closes it)."""
        return None
