"""`render_sequence`: render a catalogue sequence into ASL layout — cached, atomic, parallel.

Output (under cache_root()/renders/<name>-<seed>[-<profile>][-s<start>][-n<frames>] unless
--out; no profile part for the clean profile, sequences.render.profile):
mav0/cam0|cam1/{data/<t_ns>.png, data.csv, sensor.yaml}, mav0/imu0/{data.csv, sensor.yaml}
(the real IMU rows of the rendered span ±0.1 s, copied verbatim),
mav0/state_groundtruth_estimate0/data.csv (the real ground-truth rows, verbatim),
render.json (manifest with the hash of all inputs; deterministic) and render-stats.json
(timing). Rendering happens in a temp folder renamed into place at the end.
"""

from __future__ import annotations

import ast
import hashlib
import json
import multiprocessing
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

from adaptslam.paths import atomic_write_text, shared_root
from sequences.asl import RENDER_MANIFEST
from sequences.calibration import camera_sensor_yaml, imu_sensor_yaml
from sequences.loader import render_dir
from sequences.render.profile import RenderProfile, get_profile
from sequences.render.renderer import RENDERER_VERSION, Renderer, RenderPlan, plan_render

PNG_PARAMS = None     # set lazily (needs cv2)
SPAN_MARGIN_NS = 100_000_000
_STATE: dict[str, Any] = {}


def _png_params() -> list[int]:
    import cv2

    # zlib level 1, Huffman-only: fast and deterministic (same pixels → same bytes)
    return [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, 2]


def _source_hash() -> str:
    """Hash of the renderer's code (AST, so comments and formatting do not invalidate caches)."""
    h = hashlib.sha256()
    for f in sorted(Path(__file__).parent.glob("*.py")):
        h.update(f.name.encode() + b"\0" + ast.dump(ast.parse(f.read_text())).encode())
    return h.hexdigest()


def _init_worker() -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _raise_exit(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def _render_frame(i: int) -> float:
    """Render + write frame i; returns the CPU seconds this process spent on it."""
    import cv2

    cpu0 = time.process_time()
    r: Renderer = _STATE["renderer"]
    tmp: Path = _STATE["tmp"]
    left, right, _, _ = r.render(i)
    t = int(r.t_ns[i])
    for cam, img in (("cam0", left), ("cam1", right)):
        ok, buf = cv2.imencode(".png", img, _png_params())
        if not ok:
            raise RuntimeError(f"PNG encoding failed for frame {i}")
        (tmp / "mav0" / cam / "data" / f"{t}.png").write_bytes(buf.tobytes())
    return time.process_time() - cpu0


def _copy_rows(src: Path, dst: Path, t0: int, t1: int) -> int:
    """Copy header lines and the data lines with t0 <= t <= t1 verbatim; returns row count."""
    out, n = [], 0
    with src.open("r", encoding="utf-8") as f:
        for line in f:
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                out.append(s)
                continue
            t = int(s.split(",", 1)[0])
            if t0 <= t <= t1:
                out.append(s)
                n += 1
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text("\n".join(out) + "\n")
    return n


def _write_static(r: Renderer, tmp: Path, shared: Path) -> dict[str, int]:
    c = r.calib
    mav0 = tmp / "mav0"
    for k, (K, D, T) in enumerate(((c.K0, c.D0, c.T_B_C0), (c.K1, c.D1, c.T_B_C1))):
        d = mav0 / f"cam{k}"
        (d / "data").mkdir(parents=True, exist_ok=True)
        (d / "sensor.yaml").write_text(camera_sensor_yaml(
            f"cam{k}", K, D, c.distortion_model, T, c.width, c.height, c.camera_rate_hz))
        (d / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(
            f"{t},{t}.png\n" for t in r.t_ns))
    (mav0 / "imu0").mkdir(parents=True, exist_ok=True)
    (mav0 / "imu0" / "sensor.yaml").write_text(imu_sensor_yaml(c.imu))
    (mav0 / "body.yaml").write_text("%YAML:1.0\ncomment: rendered sequence (AdaptSLAM testbed)\n")
    t0, t1 = int(r.t_ns[0]) - SPAN_MARGIN_NS, int(r.t_ns[-1]) + SPAN_MARGIN_NS
    n_imu = _copy_rows(shared / r.entry.imu, mav0 / "imu0" / "data.csv", t0, t1)
    n_gt = _copy_rows(shared / r.entry.groundtruth,
                      mav0 / "state_groundtruth_estimate0" / "data.csv", t0, t1)
    return {"imu_rows": n_imu, "groundtruth_rows": n_gt}


def _inputs_hash(plan: RenderPlan, start: int, frames: int | None) -> str:
    """Hash of everything that determines the output bytes (inputs, code, seed, frames)."""
    key = json.dumps({
        "renderer_version": RENDERER_VERSION, "source": _source_hash(), "name": plan.entry.name,
        "seed": plan.seed, "start": start, "frames": frames, "inputs": plan.inputs,
        "profile": plan.profile.to_dict(),
        "t_ns": hashlib.sha256(plan.t_ns.tobytes()).hexdigest(),
    }, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()


def _manifest(r: Renderer, start: int, frames: int | None, inputs_hash: str) -> dict[str, Any]:
    s = r.scene
    return {
        "sequence": r.entry.name, "title": r.entry.title, "family": r.entry.family,
        "kind": "render", "seed": r.seed, "start": start, "frames": len(r),
        "t0_ns": int(r.t_ns[0]), "t1_ns": int(r.t_ns[-1]),
        "renderer_version": RENDERER_VERSION, "profile": r.profile.to_dict(),
        "inputs_hash": inputs_hash, "inputs": r.inputs,
        "room": r.entry.room, "room_lo_m": s.room_lo.tolist(), "room_hi_m": s.room_hi.tolist(),
        "boxes_m": [[lo.tolist(), hi.tolist()] for lo, hi in zip(s.box_lo, s.box_hi, strict=True)],
        "camera_model": "rendered through the real distortion model (per-pixel inverse rays)",
        "max_ray_reprojection_px": max(r.cam0.max_reprojection_px, r.cam1.max_reprojection_px),
    }


def render_sequence(name: str, frames: int | None = None, start: int = 0, seed: int = 0,
                    out: Path | None = None, workers: int | None = None, force: bool = False,
                    progress: bool = True, profile: str = "clean") -> dict[str, Any]:
    """Render (or reuse a cached render of) `name` with render profile `profile`
    (sequences.render.profile; ValueError if unknown); returns a summary dict with 'line'."""
    import cv2

    # OpenCV's thread pool does not survive fork(): keep cv2 single-threaded while rendering
    # (each worker process is one core's worth of rendering anyway); restore afterwards.
    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _render(name, frames, start, seed, out, workers, force, progress,
                       get_profile(profile))
    finally:
        cv2.setNumThreads(prev_threads)


def _render(name: str, frames: int | None, start: int, seed: int, out: Path | None,
            workers: int | None, force: bool, progress: bool, profile: RenderProfile
            ) -> dict[str, Any]:
    shared = shared_root()
    t_setup = time.perf_counter()
    plan = plan_render(name, seed, shared, start=start, frames=frames, profile=profile)
    out = Path(out) if out is not None else render_dir(
        plan.entry.name, seed, None if frames is None else frames, start, profile.name)
    inputs_hash = _inputs_hash(plan, start, frames)
    old = out / RENDER_MANIFEST
    if not force and old.is_file():
        try:
            prev = json.loads(old.read_text())
        except (OSError, json.JSONDecodeError):
            prev = {}
        if prev.get("inputs_hash") == inputs_hash:
            n = len(plan.t_ns)
            return {"cached": True, "out": str(out), "frames": n,
                    "line": f"{plan.entry.name}: cached render with identical inputs at {out} "
                            f"({n} frames); use --force to re-render"}
    r = Renderer.from_plan(plan)
    manifest = _manifest(r, start, frames, inputs_hash)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    workers = max(1, workers or os.cpu_count() or 1)
    main_thread = threading.current_thread() is threading.main_thread()
    # so `finally` cleans up when killed (signal handlers can only be set in the main thread)
    prev_term = signal.signal(signal.SIGTERM, _raise_exit) if main_thread else None
    try:
        rows = _write_static(r, tmp, shared)
        setup_s = time.perf_counter() - t_setup
        _STATE.update(renderer=r, tmp=tmp)
        t0 = time.perf_counter()
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(r), unit="frame", desc=f"render {r.entry.name}")
        cpu_s = 0.0
        if workers == 1:
            for i in range(len(r)):
                cpu_s += _render_frame(i)
                if bar:
                    bar.update()
        else:
            ctx = multiprocessing.get_context("fork")
            with ctx.Pool(workers, initializer=_init_worker) as pool:
                for c in pool.imap_unordered(_render_frame, range(len(r)), chunksize=4):
                    cpu_s += c
                    if bar:
                        bar.update()
        if bar:
            bar.close()
        dt = time.perf_counter() - t0
        (tmp / RENDER_MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        stats = {"frames": len(r), "render_s": dt, "frames_per_s": len(r) / dt,
                 "cpu_ms_per_frame": 1e3 * cpu_s / len(r),
                 "frames_per_s_per_core_cpu": len(r) / max(cpu_s, 1e-9),
                 "setup_s": setup_s, "workers": workers, **rows}
        (tmp / "render-stats.json").write_text(json.dumps(stats, indent=1) + "\n")
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, prev_term)
        _STATE.clear()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    line = (f"{r.entry.name}: rendered {len(r)} stereo frames in {dt:.1f} s "
            f"({len(r) / dt:.2f} frames/s wall, {workers} workers; CPU "
            f"{stats['cpu_ms_per_frame']:.0f} ms/stereo frame = "
            f"{stats['frames_per_s_per_core_cpu']:.1f} frames/s per busy core; "
            f"setup {setup_s:.1f} s) -> {out}")
    return {"cached": False, "out": str(out), **stats, "line": line}


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """Write a render summary as JSON (atomically)."""
    atomic_write_text(path, json.dumps(summary, indent=1, default=float) + "\n")

