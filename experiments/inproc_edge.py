"""`--edge inproc`: the edge service in the same process, behind the trace-driven link model.

Composes wire.inproc.InProcLink (uplink/downlink traces × share, base delay) + edge.EdgeService
(clocked by the link's sequence time) + device.uploader.Uploader into one EdgeLink, so the
device loop and sweeps run the full offload path without containers. (device and edge never
import each other; this module is the meeting point.)

`threaded=True` (paced runs, `from_config` with run.realtime): the link and the edge advance in
a worker thread to the newest time the device's `tick` announced, so the edge's work (iSAM2,
loop verification) runs beside tracking as on the edge's own machine instead of inside the
tracking loop — there it took 16–22 s of an 85 s V102 run (p99 0.26–0.45 s, max 1.9 s per
frame) and made the player drop frames. The thread still shares this machine's 2 cores and
the GIL (GTSAM holds it), which a separate edge host would not: `summary()["edge_thread"]`
reports the worker's busy time and its largest lag behind the device.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from device.upload_message import CameraInfo
from device.uploader import Uploader
from edge.global_map import MapParams
from edge.service import EdgeParams, EdgeService
from edge.store import EdgeStore
from wire.inproc import InProcLink
from wire.telemetry import NullSink, TelemetrySink

log = logging.getLogger(__name__)


def load_link_traces(cfg: Any) -> tuple[Any, Any]:
    """(up, down) traces of cfg.link, offset and looping, on the sequence clock.

    link.time_scale is NOT applied: this link (and the uploader's windows) run in sequence
    time, so a sequence second carries one trace second's bytes whatever the playback speed —
    what the compose testbed's netem gives by stretching the trace by 1/s in wall time and
    multiplying its capacity by s (DESIGN §5). Scaling here as well gave an in-process run at
    s = 0.25 a quarter of the compose run's bytes per sequence second, varying 4× slower."""
    from traces import load_trace

    lk = cfg.link
    up = load_trace(lk.up_trace).scaled(offset_s=lk.offset_s, loop=True)
    down = load_trace(lk.down_trace).scaled(offset_s=lk.offset_s, loop=True)
    return up, down


class InProcEdgeLink:
    """EdgeLink running link + edge in-process; `tick(t)` advances everything to time t."""

    def __init__(self, camera: CameraInfo, *, up: Any, down: Any | None = None,
                 share: float = 1.0, delay_s: float = 0.02, window_s: float = 1.0,
                 budget: str = "oracle", policy_name: str = "adaptslam",
                 selection_cfg: Any = None, inertial: bool = False, device_id: str = "dev0",
                 store_path: str | Path | None = None, edge_params: EdgeParams | None = None,
                 telemetry: TelemetrySink | None = None,
                 edge_telemetry: TelemetrySink | None = None, t0_s: float = 0.0,
                 kf_fraction: float | None = None, threaded: bool = False,
                 candidate_horizon_s: float | None = None):
        self._lock = threading.Lock()          # link + edge + uploader windows, one at a time
        self._cv = threading.Condition()
        self._threaded, self._worker = threaded, None
        self._target: float | None = None      # newest time tick() announced (threaded)
        self._done: float | None = None        # time the worker has advanced to
        self._stopped = False
        self._busy_s, self._ticks, self._max_lag_s, self._errors = 0.0, 0, 0.0, 0
        self.link = InProcLink(up, down, share=share, delay_s=delay_s, t0_s=t0_s)
        self.store = EdgeStore(store_path) if store_path else None
        self.edge = EdgeService(self.link.edge, self.store, edge_params,
                                edge_telemetry or NullSink(), clock=lambda: self.link.now)
        self.edge.start()
        self.uploader = Uploader(
            self.link.device, camera, device_id=device_id, window_s=window_s, share=share,
            budget=budget, policy_name=policy_name, selection_cfg=selection_cfg,
            inertial=inertial, telemetry=telemetry, clock=lambda: self.link.now,
            kf_fraction=kf_fraction, candidate_horizon_s=candidate_horizon_s)

    @classmethod
    def from_config(cls, cfg: Any, camera: CameraInfo, telemetry: TelemetrySink | None = None,
                    store_path: str | Path | None = None) -> InProcEdgeLink:
        """From adaptslam.config.Config (link, upload, selection, run, zenoh, edge_map sections)."""
        up, down = load_link_traces(cfg)
        edge_params = EdgeParams(map=replace(MapParams(), **cfg.edge_map.overrides()))
        return cls(camera, up=up, down=down, share=cfg.link.share,
                   delay_s=cfg.link.delay_ms / 1e3, window_s=cfg.upload.window_s,
                   budget=cfg.upload.budget, policy_name=cfg.upload.policy,
                   selection_cfg=cfg.selection, inertial=cfg.run.mode == "stereo-inertial",
                   device_id=cfg.zenoh.device_id, store_path=store_path, telemetry=telemetry,
                   kf_fraction=cfg.upload.kf_fraction, threaded=bool(cfg.run.realtime),
                   candidate_horizon_s=cfg.upload.candidate_horizon_s,
                   edge_params=edge_params)

    def attach_pose_lock(self, lock: Any) -> None:
        """See device.uploader.Uploader.attach_pose_lock."""
        self.uploader.attach_pose_lock(lock)

    def on_keyframe(self, kf: Any, covis: Any = None) -> None:
        """See device.uploader.Uploader.on_keyframe."""
        self.uploader.on_keyframe(kf, covis)

    def on_covisibility(self, rows: Any) -> None:
        """See device.uploader.Uploader.on_covisibility."""
        self.uploader.on_covisibility(rows)

    def on_keyframe_removed(self, kf_id: int) -> None:
        """See device.uploader.Uploader.on_keyframe_removed."""
        self.uploader.on_keyframe_removed(kf_id)

    def tick(self, seq_time_s: float) -> None:
        """Deliver due messages, run the edge's periodic work, then the upload window (now,
        or — threaded — in the worker, which coalesces ticks it has not reached yet)."""
        if not self._threaded or self._stopped:
            self._advance(seq_time_s)
            return
        with self._cv:
            if self._worker is None:
                self._worker = threading.Thread(target=self._run, name="inproc-edge",
                                                daemon=True)
                self._worker.start()
            self._target = max(seq_time_s, self._target or seq_time_s)
            if self._done is not None:
                self._max_lag_s = max(self._max_lag_s, self._target - self._done)
            self._cv.notify()

    def _advance(self, t: float) -> None:
        with self._lock:
            t0 = time.perf_counter()
            self.link.advance(t)
            self.edge.tick(t)
            self.uploader.tick(t)
            self._busy_s += time.perf_counter() - t0
            self._ticks += 1

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._stopped and (self._target is None or self._target == self._done):
                    self._cv.wait()
                t = self._target
                if t is None or t == self._done:      # stopped with nothing left
                    return
            try:
                self._advance(t)
            except Exception as e:  # the edge must not die silently: log, count, go on
                self._errors += 1
                log.warning("in-process edge tick at %.3f s failed: %s", t, e)
            with self._cv:
                self._done = t

    def stop_worker(self) -> None:
        """Threaded: let the worker reach the last announced time, then stop it; ticks run
        inline from here on (drain, settle, the end-of-run global map)."""
        with self._cv:
            self._stopped = True
            self._cv.notify()
            w = self._worker
        if w is not None:
            w.join()

    def poll_map(self) -> list[tuple[int, np.ndarray]]:
        """Merged optimised poses since the last poll."""
        return self.uploader.poll_map()

    def drain(self, until_s: float, step_s: float = 0.1) -> None:
        """Keep ticking (no new keyframes) until `until_s`, e.g. after the sequence ends."""
        self.stop_worker()
        t = self.link.now
        while t < until_s:
            t = min(until_s, t + step_s)
            self.tick(t)

    def settle(self, max_s: float = 10.0, step_s: float = 0.1) -> float:
        """After the sequence: tick (no new keyframes) through one more upload window (the
        keyframes created since the last window get their turn under the budget), then until
        no upload is in flight, at most `max_s` seconds of link time; returns the time spent."""
        self.stop_worker()
        t0 = t = self.link.now
        first = min(max_s, self.uploader.window_s + step_s)
        while t < t0 + first or (self.uploader.in_flight and t < t0 + max_s):
            t = min(t0 + max_s, t + step_s)
            self.tick(t)
        return t - t0

    def write_global_map(self, out_dir: str | Path, T_B_C: np.ndarray, groundtruth: Any = None,
                         mode: str | None = None, settle_s: float = 10.0) -> dict[str, Any]:
        """End of run: settle the uploads in flight, then write the edge's global map as
        out_dir/global_map.txt (experiments.global_map_eval: TUM, body frame) and return its
        summary entry (keyframes, loops, ATE vs `groundtruth`, settle time)."""
        from experiments.global_map_eval import write_global_map

        waited = self.settle(settle_s)
        dev = self.uploader.dev
        m = self.edge.global_map(dev)
        if m is None:
            return {"keyframes": 0, "source": "inproc edge", "settle_s": waited,
                    "ate_error": f"no keyframe of {dev} reached the edge"}
        info = write_global_map(Path(out_dir), m, T_B_C, groundtruth, mode,
                                source="inproc edge (live map)")
        info.update(settle_s=waited, uploaded=len(self.uploader.acked),
                    in_flight=len(self.uploader.in_flight))
        return info

    def summary(self) -> dict[str, Any]:
        """Uploader summary + edge counters (+ the worker's busy time and largest lag, s)."""
        with self._lock:
            out = {"uploader": self.uploader.summary(), "edge": self.edge.snapshot()}
            out["edge_thread"] = {"threaded": self._threaded, "ticks": self._ticks,
                                  "busy_s": round(self._busy_s, 3),
                                  "max_lag_s": round(self._max_lag_s, 3),
                                  "errors": self._errors}
            return out

    def close(self) -> None:
        """Stop the worker, close the store."""
        self.stop_worker()
        if self.store is not None:
            self.store.close()
