"""The edge's global map as a trajectory: `global_map.txt` + its RMS ATE (paper Fig. 4).

Fig. 4 reports the error of the global map K_g,edge on the edge (the uploaded keyframes after
the edge's optimisation / loop closing), not of the device trajectory. At the end of a run the
keyframe poses of that map are written like the device's trajectory.txt: TUM, world ← body
(IMU) frame, seconds (T_w_b = T_w_c · T_C_B, T_B_C = StereoRectification.T_B_C0rect), one
line per keyframe on the edge, in time order. The ATE is `evaluation.ate.ate_rmse` with the
same association and alignment as the device ATE of the run report (SE(3); Sim(3) only for
monocular modes).

Sources of the map: the live edge service of `--edge inproc` (experiments.inproc_edge), or an
edge store file (`--edge zenoh` / compose: the edge is another process; its SQLite store is
replayed as on an edge restart, edge.service.load_device_map).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from adaptslam.paths import atomic_write_text

GLOBAL_MAP_FILE = "global_map.txt"
STORE_NAMES = ("edge-store.sqlite", "edge.sqlite")


def align_for(mode: str | None) -> str:
    """The ATE alignment of a run mode, as evaluation.report uses for the device ATE."""
    return "sim3" if str(mode or "").startswith("mono") else "se3"


def global_map_ate(groundtruth: Any, path: Path, mode: str | None = None) -> dict[str, Any]:
    """RMS ATE of a global_map.txt against ground truth (evaluation.ate.ate_rmse; see the
    module doc): {rmse_m, mean_m, median_m, max_m, n_matched, align}."""
    from evaluation.ate import ate_rmse

    a = ate_rmse(groundtruth, path, align=align_for(mode))  # type: ignore[arg-type]
    return {k: a[k] for k in ("rmse_m", "mean_m", "median_m", "max_m", "n_matched", "align")}


def write_global_map(out_dir: Path, device_map: Any, T_B_C: np.ndarray,
                     groundtruth: Any = None, mode: str | None = None,
                     source: str = "edge") -> dict[str, Any]:
    """Write out_dir/global_map.txt from an edge.global_map.DeviceMap and return the summary
    entry {file, keyframes, loops, version, source, ate | ate_error}."""
    from device.metrics import tum_text

    ids, t_ns, T_w_c = device_map.keyframe_poses()
    T_C_B = np.linalg.inv(np.asarray(T_B_C, np.float64))
    T_w_b = T_w_c @ T_C_B if len(ids) else np.zeros((0, 4, 4))
    path = Path(out_dir) / GLOBAL_MAP_FILE
    atomic_write_text(path, tum_text(t_ns, T_w_b))
    info: dict[str, Any] = {"file": GLOBAL_MAP_FILE, "keyframes": len(ids),
                            "loops": len(device_map.loops), "version": int(device_map.version),
                            "source": source,
                            "loop_stats": dict(getattr(device_map, "loop_stats", {})),
                            **_loop_records(device_map, T_B_C)}
    if groundtruth is None:
        info["ate_error"] = "no ground truth"
    elif len(ids) < 3:
        info["ate_error"] = f"{len(ids)} keyframes on the edge (alignment needs 3)"
    else:
        try:
            info["ate"] = global_map_ate(groundtruth, path, mode)
        except ValueError as e:
            info["ate_error"] = str(e)
    return info


def _loop_records(device_map: Any, T_B_C: np.ndarray) -> dict[str, list[list[float]]]:
    """{loop_t_s: [[t_cand_s, t_query_s]] (sequence seconds), loop_T_b: [T_cand_query in the
    body frame, 16 floats row-major (T_B_C · T_c · T_C_B)]} of the map's loops, for audits
    against ground truth (experiments.loop_audit)."""
    T_BC = np.asarray(T_B_C, np.float64)
    T_CB = np.linalg.inv(T_BC)
    poses = getattr(device_map, "loop_poses", [])
    times, rel = [], []
    for i, (a, b) in enumerate(device_map.loops):
        ka, kb = device_map.kfs.get(a), device_map.kfs.get(b)
        if ka is not None and kb is not None:
            times.append([ka.t_ns * 1e-9, kb.t_ns * 1e-9])
            if i < len(poses):
                rel.append([round(float(x), 7) for x in (T_BC @ poses[i] @ T_CB).ravel()])
    out = {"loop_t_s": times}
    if len(rel) == len(times):
        out["loop_T_b"] = rel
    return out


def add_to_summary(out_dir: Path, info: dict[str, Any]) -> None:
    """Set summary.json's "global_map" entry (the device wrote the file; rewritten atomically)."""
    p = Path(out_dir) / "summary.json"
    s = json.loads(p.read_text(encoding="utf-8")) if p.is_file() else {}
    s["global_map"] = info
    atomic_write_text(p, json.dumps(s, indent=2, default=float))


def find_edge_store(*dirs: Path) -> Path | None:
    """The first edge store file (STORE_NAMES) in `dirs` (compose: <results>/<run>/)."""
    for d in dirs:
        for n in STORE_NAMES:
            if (Path(d) / n).is_file():
                return Path(d) / n
    return None


def global_map_from_store(store_path: Path, out_dir: Path, T_B_C: np.ndarray,
                          groundtruth: Any = None, device_id: str | None = None,
                          mode: str | None = None) -> dict[str, Any]:
    """global_map.txt + summary entry from an edge store, replayed as on an edge restart
    (edge.service.load_device_map). `device_id` None: the store's only device. Raises
    ValueError when the store has no such device."""
    from edge.service import load_device_map
    from edge.store import EdgeStore

    store = EdgeStore(store_path)
    try:
        dev = store.device(device_id)
        m = load_device_map(store, dev)
    finally:
        store.close()
    info = write_global_map(out_dir, m, T_B_C, groundtruth, mode,
                            source=f"edge store {Path(store_path).name} (replayed)")
    live = edge_loop_stats(Path(store_path).parent / "telemetry.jsonl", dev)
    if live is not None:        # the replay detects no loops: the live edge's funnel
        info["loop_stats"], info["loop_stats_source"] = live, "telemetry.jsonl"
    return info


def edge_loop_stats(telemetry: Path, device_id: str) -> dict[str, int] | None:
    """The edge's last `loop_<name>` counters for `device_id` in a telemetry.jsonl (written
    by edge.service at each keyframe), as {queries, retrieved, verified, accepted}; None when
    the file or the counters are absent. Malformed lines are skipped (metrics.read_jsonl)."""
    from evaluation.metrics import counters, read_jsonl

    if not telemetry.is_file():
        return None
    mine = [r for r in read_jsonl(telemetry) if r.device_id == device_id]
    out = {k[len("edge.loop_"):]: int(v) for k, v in counters(mine).items()
           if k.startswith("edge.loop_")}
    return out or None


def ensure_global_map(device_dir: Path, sequence: Any, mode: str | None = None,
                      store_dirs: tuple[Path, ...] = ()) -> dict[str, Any] | None:
    """summary.json's global_map entry; when absent and an edge store is found in
    device_dir or `store_dirs` (an `--edge zenoh` / compose run), built from that store and
    added to summary.json. `sequence`: a catalogue name or a loaded sequence (T_B_C, ground
    truth). None when there is neither entry nor store."""
    p = Path(device_dir) / "summary.json"
    s = json.loads(p.read_text(encoding="utf-8")) if p.is_file() else {}
    if isinstance(s.get("global_map"), dict):
        return s["global_map"]
    store = find_edge_store(Path(device_dir), *store_dirs)
    if store is None:
        return None
    try:
        from device.run import camera_of
        from sequences import load_sequence

        seq = load_sequence(sequence) if isinstance(sequence, str | Path) else sequence
        _, rect = camera_of(seq)
        info = global_map_from_store(store, Path(device_dir), rect.T_B_C0rect, seq.groundtruth,
                                     mode=mode)
    except Exception as e:  # evaluation goes on without the global map

        info = {"keyframes": 0, "source": str(store), "ate_error": f"{type(e).__name__}: {e}"}
    add_to_summary(Path(device_dir), info)
    return info
