"""rerun (0.41) recording of a run: `run.rrd` plus a blueprint, optionally streamed live.

Entity layout (names the blueprint and the tests use, see `BLUEPRINT_ENTITIES`):
    world/groundtruth              LineStrips3D, ground-truth body trajectory (SE(3)-aligned
                                   onto the estimate; re-logged with every ATE update)
    world/estimate                 LineStrips3D, estimated body trajectory so far (every ~1 s)
    world/device                   Transform3D, current estimated body pose
    world/keyframes/<role>         Points3D, keyframe positions by latest role
                                   (local, anchor, uploaded, not_uploaded)
    world/map_points               Points3D, decimated map points (when given)
    camera/image                   Image, current left camera image (throttled, 2x downscaled)
    link/<up|down>/capacity        Scalars bit/s (netem capacity applied)
    link/<up|down>/throughput      Scalars bit/s, application bytes (device up, edge down)
    link/<up|down>/wire_throughput Scalars bit/s, bytes netem measured on the shaped link
    budget/D, budget/used          Scalars bytes per upload window
    latency/<stage>                Scalars ms
    ate/rmse                       Scalars m, ATE (SE(3)-aligned) of the estimate so far
Timelines: "frame" (sequence frame index) and "wall_time" (sender's Unix time).
World frame: the estimate's world, metres; ground truth is drawn SE(3)-aligned onto it when an
alignment is given.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, ate_rmse, quat_to_rot, rot_to_quat
from evaluation.metrics import KF_ROLES, LATENCY_STAGES

ROLE_COLOURS: dict[str, tuple[int, int, int]] = {
    "local": (66, 135, 245), "anchor": (245, 180, 40), "uploaded": (40, 200, 90),
    "not_uploaded": (200, 60, 60),
}
BLUEPRINT_ENTITIES: tuple[str, ...] = (
    "world/groundtruth", "world/estimate", "world/device",
    *(f"world/keyframes/{r}" for r in KF_ROLES),
    "camera/image", "link/up/capacity", "link/up/throughput", "budget/D", "budget/used",
    "latency/tracking", "ate/rmse",
)


def blueprint() -> Any:
    """3D view (trajectories, keyframes, map points), camera image, four time-series views."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="trajectory, keyframes, map"),
                rrb.Spatial2DView(origin="camera", name="camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="link", name="capacity vs throughput (bit/s)"),
                rrb.TimeSeriesView(origin="budget", name="budget D vs used (B/window)"),
                rrb.TimeSeriesView(origin="latency", name="per-stage latency (ms)"),
                rrb.TimeSeriesView(origin="ate", name="ATE so far (m)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RunRecorder:
    """Writes telemetry (and optional images / map points) of one run into `path` (.rrd).

    spawn=True also starts a local viewer; connect="rerun+http://host:9876/proxy" streams to
    a running one. Throttles: images every `image_period_s` sequence seconds, estimate strip
    and keyframes every `strip_period_s`, ATE every `ate_period_s`, map points capped at
    `max_map_points` per log."""

    def __init__(self, path: Path | None, *, gt: PoseArrays | None = None,
                 spawn: bool = False, connect: str | None = None,
                 application_id: str = "adaptslam", recording_id: str | None = None,
                 image_period_s: float = 1.0, strip_period_s: float = 1.0,
                 ate_period_s: float = 2.0, max_map_points: int = 5000) -> None:
        import rerun as rr

        self._rr = rr
        self.path = Path(path) if path is not None else None
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id,
                                      send_properties=False)
        sinks: list[Any] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path.with_name(f".{self.path.name}.tmp")
            sinks.append(rr.FileSink(str(self._tmp)))
        if spawn:
            rr.spawn(connect=False, recording=self.rec)
            sinks.append(rr.GrpcSink())
        elif connect:
            sinks.append(rr.GrpcSink(connect))
        if not sinks:
            raise ValueError("RunRecorder: nothing to write to (no path, spawn or connect)")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.image_period_s, self.strip_period_s = image_period_s, strip_period_s
        self.ate_period_s, self.max_map_points = ate_period_s, max_map_points
        self._frame = 0
        self._wall = 0.0
        self._est_t: list[float] = []
        self._est_p: list[np.ndarray] = []
        self._est_q: list[np.ndarray] = []
        self._kf_pos: dict[int, np.ndarray] = {}
        self._kf_role: dict[int, str] = {}
        self._last: dict[str, float] = {}
        self._gt = gt
        self._dirty_kf = False
        self._closed = False
        # batched mode (offline replays): scalars/transforms collected, sent as columns
        self._batch = False
        self._cols: dict[str, tuple[list[int], list[float], list[Any]]] = {}
        self._acc: dict[str, list[float]] = {}    # per-message byte counters: [t0, bytes]
        self._static_series()

    # -- time and throttling -------------------------------------------------------------
    def _at(self, frame: int | None, wall: float | None) -> None:
        if frame is not None:
            self._frame = int(frame)
        if wall is not None:
            self._wall = float(wall)
        self.rec.set_time("frame", sequence=self._frame)
        self.rec.set_time("wall_time", timestamp=self._wall)

    def _due(self, what: str, t: float, period: float) -> bool:
        last = self._last.get(what)
        if last is None or t - last >= period or t < last:
            self._last[what] = t
            return True
        return False

    def _scalar(self, entity: str, value: float) -> None:
        if self._batch:
            c = self._cols.setdefault(entity, ([], [], []))
            c[0].append(self._frame)
            c[1].append(self._wall)
            c[2].append(float(value))
        else:
            self.rec.log(entity, self._rr.Scalars(float(value)))

    def _transform(self, translation: np.ndarray, q_xyzw: np.ndarray) -> None:
        if self._batch:
            c = self._cols.setdefault("world/device", ([], [], []))
            c[0].append(self._frame)
            c[1].append(self._wall)
            c[2].append((translation, q_xyzw))
        else:
            self.rec.log("world/device", self._rr.Transform3D(translation=translation,
                                                              quaternion=q_xyzw))

    def _flush_columns(self) -> None:
        rr = self._rr
        for entity, (frames, walls, vals) in self._cols.items():
            if not frames:
                continue
            idx = [rr.TimeColumn("frame", sequence=np.asarray(frames, np.int64)),
                   rr.TimeColumn("wall_time", timestamp=np.asarray(walls, np.float64))]
            if entity == "world/device":
                cols = rr.Transform3D.columns(
                    translation=np.asarray([v[0] for v in vals], np.float64),
                    quaternion=np.asarray([v[1] for v in vals], np.float64))
            else:
                cols = rr.Scalars.columns(scalars=np.asarray(vals, np.float64))
            self.rec.send_columns(entity, indexes=idx, columns=cols)
        self._cols.clear()

    def _static_series(self) -> None:
        rr = self._rr
        for d in ("up", "down"):
            self.rec.log(f"link/{d}/capacity", rr.SeriesLines(names=f"capacity {d}",
                                                              widths=2.0), static=True)
            self.rec.log(f"link/{d}/throughput", rr.SeriesLines(names=f"throughput {d}"),
                         static=True)
            self.rec.log(f"link/{d}/wire_throughput",
                         rr.SeriesLines(names=f"on the wire {d} (netem)"), static=True)
        self.rec.log("budget/D", rr.SeriesLines(names="budget D", widths=2.0), static=True)
        self.rec.log("budget/used", rr.SeriesLines(names="uploaded"), static=True)
        self.rec.log("ate/rmse", rr.SeriesLines(names="ATE RMSE so far"), static=True)
        for s in LATENCY_STAGES:
            self.rec.log(f"latency/{s}", rr.SeriesLines(names=s), static=True)

    # -- geometry ------------------------------------------------------------------------
    def log_groundtruth(self, gt: PoseArrays, R: np.ndarray | None = None,
                        t: np.ndarray | None = None) -> None:
        """Ground truth as a strip at the current time, mapped into the estimate's world by
        p_est = R^T (p_gt - t) (inverse of the est→gt alignment) when R, t are given; the
        recorder re-logs it with each ATE update as the alignment improves."""
        p = gt.p
        if R is not None and t is not None:
            p = (R.T @ (p - t).T).T
        step = max(1, len(p) // 20000)
        self.rec.log("world/groundtruth", self._rr.LineStrips3D(
            [p[::step]], colors=[(160, 160, 160)], radii=0.005))

    def log_pose(self, frame: int, wall: float, t_s: float, T_w_b: np.ndarray,
                 tracked: bool = True) -> None:
        """Estimated body pose (4x4 world <- body) of `frame` at sequence time `t_s`."""
        self._at(frame, wall)
        T = np.asarray(T_w_b, np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)):          # lost frames carry NaN poses
            return
        q = rot_to_quat(T[None, :3, :3])[0]
        self._transform(T[:3, 3].copy(), np.array([q[1], q[2], q[3], q[0]]))
        if tracked:
            self._est_t.append(float(t_s))
            self._est_p.append(T[:3, 3].copy())
            self._est_q.append(q)
        if self._due("strip", t_s, self.strip_period_s) and len(self._est_p) > 1:
            self.rec.log("world/estimate", self._rr.LineStrips3D(
                [np.asarray(self._est_p)], colors=[(230, 80, 200)], radii=0.006))
        if self._dirty_kf and self._due("kf", t_s, self.strip_period_s):
            self._log_keyframes()
        if self._gt is not None and self._due("ate", t_s, self.ate_period_s):
            self._log_ate()

    def log_keyframe(self, frame: int | None, wall: float, kf_id: int, role: str,
                     T_w_b: np.ndarray) -> None:
        self._at(frame, wall)
        pos = np.asarray(T_w_b, np.float64).reshape(4, 4)[:3, 3].copy()
        if not np.all(np.isfinite(pos)):
            return
        self._kf_pos[kf_id] = pos
        self._kf_role[kf_id] = role
        self._dirty_kf = True

    def _log_keyframes(self) -> None:
        self._dirty_kf = False
        for role in KF_ROLES:
            pts = [self._kf_pos[k] for k, r in self._kf_role.items() if r == role]
            arr = np.asarray(pts, np.float64).reshape(-1, 3)
            self.rec.log(f"world/keyframes/{role}", self._rr.Points3D(
                arr, colors=[ROLE_COLOURS.get(role, (255, 255, 255))], radii=0.03))

    def _log_ate(self) -> None:
        if len(self._est_t) < 10 or self._gt is None:
            return
        est = PoseArrays(np.asarray(self._est_t), np.asarray(self._est_p),
                         np.asarray(self._est_q))
        try:
            r = ate_rmse(self._gt, est, align="se3")
        except ValueError:
            return
        self._scalar("ate/rmse", r["rmse_m"])
        self.log_groundtruth(self._gt, np.asarray(r["R"]), np.asarray(r["t"]))

    def log_map_points(self, frame: int | None, wall: float, points: np.ndarray,
                       seed: int = 0) -> None:
        """World map points (N,3) metres, randomly decimated to `max_map_points`."""
        self._at(frame, wall)
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        if len(pts) > self.max_map_points:
            idx = np.random.default_rng(seed).choice(len(pts), self.max_map_points,
                                                     replace=False)
            pts = pts[np.sort(idx)]
        self.rec.log("world/map_points", self._rr.Points3D(pts, colors=[(200, 200, 200)],
                                                           radii=0.01))

    def log_image(self, frame: int, wall: float, t_s: float, image: np.ndarray,
                  force: bool = False) -> bool:
        """Left camera image (uint8 HxW or HxWx3) if the throttle allows; returns logged."""
        if not force and not self._due("image", t_s, self.image_period_s):
            return False
        self._at(frame, wall)
        img = np.ascontiguousarray(np.asarray(image)[::2, ::2])
        self.rec.log("camera/image", self._rr.Image(img))
        return True

    def image_due(self, t_s: float) -> bool:
        """Whether an image at sequence time `t_s` would be logged (without consuming it)."""
        last = self._last.get("image")
        return last is None or t_s - last >= self.image_period_s or t_s < last

    # -- telemetry -----------------------------------------------------------------------
    def log_record(self, r: Any) -> None:
        """One telemetry record (wire.schemas.Telemetry); unknown kinds are ignored."""
        p = r.payload
        kind = r.kind
        rr = self._rr
        if kind == "pose":
            self.log_pose(int(p["frame"]), r.wall_time_s, float(p.get("t_s", r.seq_time_s)),
                          np.asarray(p["T_w_b"], np.float64), bool(p.get("tracked", True)))
            return
        if kind == "keyframe":
            self.log_keyframe(None, r.wall_time_s, int(p["kf_id"]), str(p["role"]),
                              np.asarray(p["T_w_b"], np.float64))
            return
        self._at(None, r.wall_time_s)
        if kind == "latency":
            self._scalar(f"latency/{_safe(p['stage'])}", float(p["ms"]))
        elif kind == "capacity":
            self._scalar(f"link/{_safe(p['direction'])}/capacity", float(p["bps"]))
        elif kind == "bytes":
            self._bytes(r.role, _safe(p["direction"]), float(p["bytes"]),
                        float(p["window_s"]), float(r.wall_time_s))
        elif kind == "budget":
            self._scalar("budget/D", float(p["D_bytes"]))
        elif kind == "fault":
            self.rec.log("events/faults", rr.TextLog(f"{r.role}: {p['what']}"))
        elif kind == "run":
            self.rec.log("events/run", rr.TextLog(f"run {p.get('event')}"))

    def _bytes(self, role: str, direction: str, n_bytes: float, window_s: float,
               wall: float) -> None:
        """Application bytes (device/edge) → link/<d>/throughput; netem's measured bytes →
        link/<d>/wire_throughput. Per-message records (window 0) are summed per second."""
        entity = f"link/{direction}/{'wire_throughput' if role == 'netem' else 'throughput'}"
        if window_s > 0:
            self._scalar(entity, 8.0 * n_bytes / window_s)
            if direction == "up" and role == "device":
                self._scalar("budget/used", n_bytes)
            return
        acc = self._acc.setdefault(entity, [wall, 0.0])
        if wall - acc[0] >= 1.0:
            self._scalar(entity, 8.0 * acc[1] / (wall - acc[0]))
            acc[0], acc[1] = wall, 0.0
        acc[1] += n_bytes

    def log_records(self, records: Iterable[Any], batched: bool = True,
                    on_pose: Any = None) -> int:
        """Log records in order (batched: time series and poses are sent as columns at the
        end, much faster for replays). `on_pose(record)` is called after each pose record
        (e.g. to add camera images). Returns how many records failed (bad values, skipped)."""
        bad = 0
        self._batch = batched
        try:
            for r in records:
                try:
                    self.log_record(r)
                except (KeyError, TypeError, ValueError):
                    bad += 1
                    continue
                if on_pose is not None and r.kind == "pose":
                    on_pose(r)
        finally:
            self._batch = False
            self._flush_columns()
        return bad

    def close(self) -> None:
        """Flush the final keyframes/ATE, close the file and move it into place."""
        if self._closed:
            return
        self._closed = True
        if self._kf_role:
            self._log_keyframes()
        if len(self._est_p) > 1:
            self.rec.log("world/estimate", self._rr.LineStrips3D(
                [np.asarray(self._est_p)], colors=[(230, 80, 200)], radii=0.006))
        if self._gt is not None:
            self._log_ate()
        self._flush_columns()
        self.rec.flush()
        self.rec.disconnect()
        if self.path is not None and self._tmp.exists():
            self._tmp.replace(self.path)

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _safe(name: Any) -> str:
    s = "".join(c if c.isalnum() or c in "_-" else "_" for c in str(name))
    return s or "unnamed"


def aligned_groundtruth_transform(gt: PoseArrays, est: PoseArrays
                                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) of the SE(3) alignment est → gt, or None when they do not overlap."""
    try:
        r = ate_rmse(gt, est, align="se3")
    except ValueError:
        return None
    return np.asarray(r["R"]), np.asarray(r["t"])


__all__ = ["BLUEPRINT_ENTITIES", "ROLE_COLOURS", "RunRecorder", "aligned_groundtruth_transform",
           "blueprint", "quat_to_rot"]
