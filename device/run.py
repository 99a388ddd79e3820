"""The device loop: play a sequence → track → keyframes → local mapping (policy + local BA)
→ edge link hooks → trajectory.txt (TUM, body frame in world, seconds) + summary.json.

World frame: stereo mode — the body frame at the first frame; stereo-inertial — gravity
aligned (z up) at the first body position, yaw 0. Frame poses are stored relative to their
reference keyframe and re-anchored on the final keyframe poses when the trajectory is written
(so local-BA corrections reach the trajectory, as ORB-SLAM does); the poses as tracked go to
trajectory_tracking.txt.

Edge link (`--edge inproc|zenoh`, built by device.cli or passed in): the loop calls
`on_keyframe(kf)` (kf.extra["covis"] set) per inserted keyframe, `tick(seq_time_s)` per frame
and `poll_map()` → [(kf_id, T_w_c)]: those keyframes get the edge's pose and join the anchor
pool K_g,user used by the local-map policy. Telemetry kinds: run, pose, keyframe, latency,
counter, kf_event, map_merge (one per merged downlink: how far it moved the listed and the
newest keyframe).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from adaptslam.config import Config
from adaptslam.paths import atomic_write_text
from device.metrics import ate_se3, percentiles, tum_text
from device.player import Player
from slam.camera import StereoCamera, pose_delta, se3_inv
from slam.features import OrbExtractor
from slam.imu import ImuFrontend, ImuNoiseParams
from slam.local_mapping import LocalMapper, LocalMapStats
from slam.map import Map
from slam.tracking import Tracker, TrackerConfig, TrackState

log = logging.getLogger(__name__)


class _NullSink:
    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        return None


def camera_of(seq: Any) -> tuple[StereoCamera, Any]:
    """(rectified StereoCamera, StereoRectification) of a sequences.Sequence."""
    c = seq.calib
    rect = c.rectify()
    cam = StereoCamera(float(rect.fx), float(rect.fy), float(rect.cx), float(rect.cy),
                       float(rect.baseline_m), int(c.width), int(c.height))
    return cam, rect


def merge_edge_poses(mp: Map, merged: dict[int, np.ndarray], anchors: set[int],
                     seq_t: float) -> dict[str, Any]:
    """Merge the edge's keyframe poses (T_w_c, listed keyframes ⊆ mp) into the device map
    (Map.apply_corrections with the edge's keyframes = anchors ∪ listed) and return what it
    did: keyframes listed / moved, the largest move of a listed keyframe and the jump of the
    device's newest keyframe (metres, degrees) at sequence time seq_t [s]."""
    newest = max(mp.keyframes)
    T_before = mp.keyframes[newest].T_w_c.copy()
    shifts = [pose_delta(mp.keyframes[k].T_w_c, np.asarray(T, np.float64))
              for k, T in merged.items()]
    moved = mp.apply_corrections(merged, on_edge=anchors | set(merged))
    jump_m, jump_rad = pose_delta(T_before, mp.keyframes[newest].T_w_c)
    return {"t_s": float(seq_t), "listed": len(merged), "moved": moved,
            "listed_max_m": max(d for d, _ in shifts),
            "listed_max_deg": float(np.degrees(max(r for _, r in shifts))),
            "newest_kf": int(newest), "newest_jump_m": jump_m,
            "newest_jump_deg": float(np.degrees(jump_rad))}


def merge_summary(merges: list[dict[str, Any]]) -> dict[str, Any]:
    """summary.json's `map_merges`: how many edge downlinks were merged, how far they moved
    the listed keyframes and the device's newest keyframe (metres, degrees; world frame), and
    the five largest jumps of the newest keyframe (sequence time, m, deg) — where a merge
    shows up as a step in the device trajectory."""
    jumps = sorted(merges, key=lambda r: r["newest_jump_m"], reverse=True)
    return {"n": len(merges), "keyframes_moved": sum(r["moved"] for r in merges),
            "listed_max_m": max((r["listed_max_m"] for r in merges), default=0.0),
            "newest_jump_max_m": max((r["newest_jump_m"] for r in merges), default=0.0),
            "newest_jump_sum_m": float(sum(r["newest_jump_m"] for r in merges)),
            "newest_jump_max_deg": max((r["newest_jump_deg"] for r in merges), default=0.0),
            "largest": [[round(r["t_s"], 2), round(r["newest_jump_m"], 4),
                         round(r["newest_jump_deg"], 3)] for r in jumps[:5]]}


def graph_json(graph: Any, kf_log: list[dict[str, Any]], mode: str, imu_weight: float,
               min_covis_weight: int) -> dict[str, Any]:
    """The pose graph as an edge list + the keyframe insertion stream (for --record-graph)."""
    return {"version": 1, "mode": mode, "imu_weight": imu_weight,
            "min_covis_weight": min_covis_weight, "keyframes": kf_log,
            "nodes": list(graph.ids()),
            "edges": [[int(a), int(b), float(w)] for a, b, w in graph.edges()]}


def _fusion_summary(lm_stats: list[LocalMapStats], graph: Any, min_w: int) -> dict[str, Any]:
    """Point-fusion counts and the covisibility the policies see: covisible neighbours per
    keyframe with ≥ min_w shared points (final graph; mean, p50, p90)."""
    fz = [s.fusion for s in lm_stats if s.fusion is not None]
    with_nb = [sum(1 for w in graph.covisibility_row(k).values() if w >= min_w)
               for k in graph.ids()]
    return {"fusion": {"keyframes": len(fz), "added": int(sum(f.added for f in fz)),
                       "merged": int(sum(f.merged for f in fz)),
                       "targets_mean": float(np.mean([f.targets for f in fz])) if fz else 0.0,
                       "ms": percentiles(f.ms for f in fz)},
            "covisible_neighbours": {"min_shared": min_w,
                                     "mean": float(np.mean(with_nb)) if with_nb else 0.0,
                                     "p50": float(np.median(with_nb)) if with_nb else 0.0,
                                     "p90": float(np.percentile(with_nb, 90)) if with_nb
                                     else 0.0}}


def _ba_parts(lm_stats: list[LocalMapStats]) -> dict[str, Any]:
    """Percentiles of the local-BA parts (extract, solve, transfer, apply; ms)."""
    ok = [s.ba.extra for s in lm_stats if not s.error and s.ba is not None and s.ba.extra
          and not s.ba.skipped]
    keys = ("extract_ms", "solve_ms", "solve_cpu_ms", "transfer_ms", "apply_ms")
    return {"ba_process": any("transfer_ms" in e for e in ok),
            "ba_parts_ms": {k: percentiles(e[k] for e in ok if k in e) for k in keys}}


def local_mapping_lines(lm_stats: list[LocalMapStats]) -> str:
    """One JSON line per processed keyframe, in processing order: its K_loc (`local`, the
    new keyframe first) and K_fixed ids, the policy's uncertainty (−log det, None when the
    policy has none), the fixed rule, what the BA did (points, observations, iterations,
    GTSAM error before/after, outliers removed) and why it was skipped or failed. Written to
    <out>/local_mapping.jsonl so windows of two policies can be compared keyframe by
    keyframe."""
    out = []
    for s in lm_stats:
        rec: dict[str, Any] = {"kf_id": s.kf_id, "local": s.local, "fixed": s.fixed,
                               "unc": s.unc, "fixed_rule": s.fixed_rule,
                               "selection_ms": round(s.selection_ms, 3),
                               "ba_ms": round(s.ba_ms, 3), "skipped": s.skipped,
                               "error": s.error}
        if s.ba is not None:
            b = s.ba
            rec["ba"] = {"n_points": b.n_points, "n_observations": b.n_observations,
                         "iterations": b.iterations, "initial_error": b.initial_error,
                         "final_error": b.final_error, "outliers_removed": b.n_outliers_removed,
                         "skipped": b.skipped,
                         "rejected": str(b.extra.get("rejected", "")),
                         "aborted": bool(b.extra.get("aborted", False))}
        out.append(json.dumps(rec, default=float))
    return "".join(line + "\n" for line in out)


def frontend_cache_for(seq: Any, cam: Any, ex: Any, tracker: Any) -> Any:
    """device.frontend_cache.FrontEndCache keyed on everything the front end depends on."""
    from adaptslam.paths import cache_root
    from device.frontend_cache import FrontEndCache, frontend_key

    def stamp(p: Path) -> list[float]:
        st = p.stat()
        return [st.st_size, st.st_mtime]

    camera = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "b": cam.baseline,
              "files": [stamp(seq.left_files[0]), stamp(seq.right_files[-1])],
              "meta": json.dumps(seq.meta, sort_keys=True, default=str)}
    orb = {"n": ex.n_features, "scale": ex.scale_factor, "levels": ex.n_levels}
    key = frontend_key(seq.root, len(seq), orb, camera, tracker.cfg.subpixel_stereo)
    return FrontEndCache(cache_root(), key)


def run_device(cfg: Config, out_dir: Path, edge_link: Any | None = None,
               telemetry: Any | None = None, *, sequence: Any | None = None,
               record_graph: Path | None = None) -> dict[str, Any]:
    """Run one device session (see module doc); returns the summary dict (also written)."""
    from sequences import load_sequence
    from slam.selection import get_policy
    from slam.uncertainty import PoseGraph

    run = cfg.run
    tel = telemetry or _NullSink()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seq = sequence if sequence is not None else load_sequence(run.sequence)
    inertial = run.mode == "stereo-inertial"
    cam, rect = camera_of(seq)
    T_B_C = np.asarray(rect.T_B_C0rect, np.float64)
    T_C_B = se3_inv(T_B_C)
    orb = seq.calib.orb
    ex = OrbExtractor(run.n_features, orb.scale_factor, orb.n_levels, orb.ini_th_fast,
                      orb.min_th_fast)
    mp = Map(orb.scale_factor, orb.n_levels)
    if edge_link is not None and hasattr(edge_link, "attach_pose_lock"):
        edge_link.attach_pose_lock(mp.lock)     # uploads read poses in one map state
    tracker = Tracker(cam, ex, mp, TrackerConfig(camera_rate_hz=seq.calib.camera_rate_hz),
                      inertial=inertial)
    graph = PoseGraph(cfg.selection.imu_weight, cfg.selection.min_covis_weight)
    policy = get_policy(run.policy, cfg.selection)
    l_loc, l_f = cfg.local_map_sizes(run.mode)
    anchors: set[int] = set()
    merges: list[dict[str, Any]] = []     # one record per merged edge downlink
    lm_stats: list[LocalMapStats] = []

    kf_log_by_id: dict[int, dict[str, Any]] = {}

    def on_lm(st: LocalMapStats) -> None:
        lm_stats.append(st)
        if st.kf_id in kf_log_by_id and st.kf_id in st.covis_rows:   # after point fusion
            kf_log_by_id[st.kf_id]["covis"] = {str(a): int(w)
                                               for a, w in st.covis_rows[st.kf_id].items()}
        if st.covis_rows and edge_link is not None and hasattr(edge_link, "on_covisibility"):
            edge_link.on_covisibility(st.covis_rows)
        if st.skipped:
            return
        kf = mp.keyframes.get(st.kf_id)
        t_s = kf.t_ns * 1e-9 if kf is not None else 0.0
        tel.emit("latency", t_s, {"stage": "local_map_selection", "ms": st.selection_ms,
                                  "kf_id": st.kf_id, "policy": run.policy,
                                  "fixed_rule": st.fixed_rule})
        tel.emit("latency", t_s, {"stage": "local_ba", "ms": st.ba_ms, "kf_id": st.kf_id})

    mapper = LocalMapper(mp, cam, T_B_C, policy, graph, l_loc, l_f, False,
                         orb.scale_factor, run.ba_iterations,
                         anchor_pool=lambda: sorted(anchors), on_done=on_lm,
                         imu_edges=inertial,
                         ba_process=run.local_mapping_thread and run.local_ba_process,
                         fusion=run.point_fusion,
                         candidate_rule=cfg.selection.local_candidates,
                         fixed_fallback=cfg.selection.fixed_fallback,
                         anchor_pool_rule=cfg.selection.anchor_pool)
    if run.paced_mapping and run.realtime and 0.0 < cfg.link.time_scale < 1.0:
        mapper.busy_stretch = 1.0 / cfg.link.time_scale
    if run.local_mapping_thread:
        mapper.start()
    imu: ImuFrontend | None = None
    T_w_c0: np.ndarray = T_B_C.copy()          # world = body at t0 (stereo)
    if inertial:
        n = seq.calib.imu
        imu = ImuFrontend(seq.imu_t_ns, seq.imu_gyro, seq.imu_acc,
                          ImuNoiseParams(n.gyro_noise * run.imu_noise_scale,
                                         n.acc_noise * run.imu_noise_scale, n.gyro_walk,
                                         n.acc_walk),
                          T_B_C, run.imu_max_gap_s)
        init = imu.initialise(int(seq.cam_t_ns[0]))
        T_w_b0 = np.eye(4)
        T_w_b0[:3, :3] = init.R_w_b
        T_w_c0 = T_w_b0 @ T_B_C
    fcache = frontend_cache_for(seq, cam, ex, tracker) if run.frontend_cache else None
    # the selection kernels (numba) load or compile now, not on the first keyframe: a first
    # compile took 6.6 s inside local mapping (V102 VI inproc, selection_ms max)
    from slam.selection import kernels as selection_kernels
    jit_s = selection_kernels.warm_up()
    player = Player(seq, rect, run.max_frames, run.realtime, cfg.link.time_scale,
                    skip_images=fcache.has if fcache is not None else None)
    tel.emit("run", 0.0, {"event": "start", "config": cfg.to_dict(), "sequence": seq.name,
                          "policy": run.policy, "mode": run.mode, "trace": cfg.link.up_trace,
                          "scale": cfg.link.time_scale, "out_dir": str(out_dir)})
    rel_poses: list[tuple[int, int, np.ndarray]] = []     # (t_ns, ref kf, T_ref_c)
    raw_poses: list[np.ndarray] = []                      # T_w_b as tracked (not re-anchored)
    events: dict[str, int] = {}
    lat: dict[str, list[float]] = {"orb": [], "stereo": [], "track": [], "tracking": [],
                                   "tracking_cpu": [], "edge_link": []}
    kf_log: list[dict[str, Any]] = []
    last_t_ns: int | None = None
    vi_init_t: float | None = None
    prev_kf = None
    processed = tracked = 0
    t_start = time.perf_counter()
    t0_ns = int(seq.cam_t_ns[0])
    for i, t_ns, left, right in player.frames():
        processed += 1
        seq_t = (t_ns - t0_ns) * 1e-9
        R_prior = None
        if imu is not None and last_t_ns is not None and tracker.state == TrackState.OK:
            R_prior = imu.rotation_prior(last_t_ns, t_ns)
        front = None
        if fcache is not None and left is None:
            hit = fcache.get(i)
            if hit is None:                      # unreadable cache file: load and recompute
                left, right = player.load_now(i)
            else:
                front = (hit.features, hit.stereo)
        if left is None and front is None:      # a bad frame (counted by the player)
            processed -= 1
            continue
        res = tracker.track(i, t_ns, left, right, T_w_c_init=T_w_c0, R_cur_last=R_prior,
                            local_mapping_idle=mapper.idle,
                            local_mapping_queue=mapper.queue_size, front=front)
        if fcache is not None and front is None:
            fcache.put(i, *tracker.last_front)
        events[res.event] = events.get(res.event, 0) + 1
        for k, v in res.timings_ms.items():
            lat[{"orb_ms": "orb", "stereo_ms": "stereo", "track_ms": "track",
                 "total_ms": "tracking", "cpu_ms": "tracking_cpu"}[k]].append(v)
        tel.emit("latency", seq_t, {"stage": "tracking", "ms": res.timings_ms["total_ms"]})
        if res.T_w_c is not None:
            tracked += 1
            last_t_ns = t_ns
            if res.ref_kf_id is not None and res.T_ref_c is not None:
                # relative to the reference pose the frame was tracked against (a concurrent
                # local BA may have moved the keyframe since)
                rel_poses.append((t_ns, res.ref_kf_id, res.T_ref_c))
            else:
                ref = tracker.ref_kf_id if tracker.ref_kf_id is not None else 0
                rel_poses.append((t_ns, ref, se3_inv(mp.keyframes[ref].T_w_c) @ res.T_w_c))
            raw_poses.append(res.T_w_c @ T_C_B)
            tel.emit("pose", seq_t, {"frame": i, "t_s": t_ns * 1e-9, "tracked": True,
                                     "T_w_b": (res.T_w_c @ T_C_B).ravel()})
        else:
            tel.emit("pose", seq_t, {"frame": i, "t_s": t_ns * 1e-9, "tracked": False,
                                     "T_w_b": np.full(16, np.nan)})
        kf = res.keyframe
        edge_ms = 0.0
        if kf is not None:
            if imu is not None:
                if prev_kf is None or res.event == "reinit":
                    imu.attach_keyframe(kf, None)
                else:
                    imu.attach_keyframe(kf, prev_kf)
            prev_kf = kf
            if (imu is not None and not mapper.inertial and len(mp.keyframes) >= 5
                    and (kf.t_ns - min(k.t_ns for k in mp.keyframes.values())) * 1e-9
                    >= run.vi_init_s):
                with mp.lock:
                    T_corr = imu.initialise_velocities(list(mp.keyframes.values()))
                    mp.transform_world(T_corr)
                    tracker.transform_world(T_corr)
                mapper.inertial = True      # IMU factors from now on
                vi_init_t = seq_t
            covis = mp.covisibility(kf.id)
            kf.extra["covis"] = covis
            kf_log.append({"id": kf.id, "t_s": kf.t_ns * 1e-9, "event": res.event,
                           "imu_to_previous": bool(inertial and kf.preint is not None),
                           "covis": {str(a): int(w) for a, w in covis.items()}})
            kf_log_by_id[kf.id] = kf_log[-1]
            if edge_link is not None:       # before local mapping can update its covisibility
                t_e = time.perf_counter()
                edge_link.on_keyframe(kf)
                edge_ms += (time.perf_counter() - t_e) * 1e3
            mapper.submit(kf.id)
            tel.emit("keyframe", seq_t, {"kf_id": kf.id, "t_s": kf.t_ns * 1e-9,
                                         "role": "local", "T_w_b": (kf.T_w_c @ T_C_B).ravel()})
            tel.emit("kf_event", seq_t, {"kf_id": kf.id, "event": "created"})
        if edge_link is not None:
            t_e = time.perf_counter()
            edge_link.tick(seq_t)
            merged = {int(k): T for k, T in edge_link.poll_map() if k in mp.keyframes}
            if merged:      # poses, device-only keyframes and points move together
                rec = merge_edge_poses(mp, merged, anchors, seq_t)
                merges.append(rec)
                tel.emit("map_merge", seq_t, rec)
            # time the edge path takes from the tracking loop (an in-process edge: all of it)
            lat["edge_link"].append(edge_ms + (time.perf_counter() - t_e) * 1e3)
            for kf_id in merged:
                anchors.add(kf_id)
                tel.emit("kf_event", seq_t, {"kf_id": kf_id, "event": "on_device"})
    mapper.stop()
    wall = time.perf_counter() - t_start
    # trajectory: re-anchor frame poses on the final keyframe poses
    t_arr = np.array([t for t, _, _ in rel_poses], np.int64)
    T_w_b = np.array([mp.keyframes[r].T_w_c @ T_rc @ T_C_B for _, r, T_rc in rel_poses]) \
        if rel_poses else np.zeros((0, 4, 4))
    atomic_write_text(out_dir / "trajectory.txt", tum_text(t_arr, T_w_b))
    T_raw = np.array(raw_poses) if raw_poses else np.zeros((0, 4, 4))
    atomic_write_text(out_dir / "trajectory_tracking.txt", tum_text(t_arr, T_raw))
    ran = [s for s in lm_stats if not s.error and not s.skipped]
    summary: dict[str, Any] = {
        "sequence": seq.name, "mode": run.mode, "policy": run.policy, "edge": run.edge,
        # what uploaded (the local-map policy above need not be it: compose runs once
        # uploaded with the default whatever --policy said) and over which link
        "upload_policy": cfg.upload.policy if edge_link is not None else None,
        "link": {"up_trace": cfg.link.up_trace, "share": cfg.link.share,
                 "time_scale": cfg.link.time_scale} if edge_link is not None else None,
        "frames": int(player.n), "processed": processed, "tracked": tracked,
        "lost": processed - tracked,
        "dropped": int(player.n - processed - player.bad_frames),
        "bad_frames": player.bad_frames, "bad_frame_messages": player.bad_messages[:20],
        "tracked_ratio": tracked / max(player.n, 1),
        "keyframes": len(mp.keyframes), "map_points": mp.n_points,
        "wall_s": wall, "fps": processed / wall if wall > 0 else 0.0,
        "tracking_fps": 1e3 / float(np.mean(lat["tracking"])) if lat["tracking"] else 0.0,
        "events": events, "tracker_counters": dict(tracker.counters),
        "latency_ms": {k: percentiles(v) for k, v in lat.items()},
        "local_mapping": {
            "processed": len(lm_stats), "errors": mapper.errors,
            "busy_stretch": mapper.busy_stretch,
            "skipped_queued": mapper.n_skipped, "ba_aborted": mapper.n_aborted,
            "ba_rejected": mapper.n_rejected,
            "selection_ms": percentiles(s.selection_ms for s in ran),
            "selection_jit_warm_up_s": jit_s,
            "ba_ms": percentiles(s.ba_ms for s in ran),
            **_ba_parts(lm_stats),
            "mean_local": float(np.mean([len(s.local) for s in ran])) if ran else 0,
            "mean_fixed": float(np.mean([len(s.fixed) for s in ran])) if ran else 0,
            # local BAs whose policy fixed no keyframe (held by its oldest local one alone)
            "no_fixed": sum(1 for s in ran if not s.fixed),
            "fixed_rules": sorted({s.fixed_rule for s in lm_stats if s.fixed_rule}),
            "error_messages": [s.error for s in lm_stats if s.error][:10],
            **_fusion_summary(lm_stats, graph, cfg.selection.min_covis_weight)},
        "anchors": len(anchors),
        "map_merges": merge_summary(merges),
    }
    if fcache is not None:       # ORB/stereo timings of this run are the cache's
        summary["frontend_cache"] = fcache.stats()
    if imu is not None:
        summary["imu"] = {"gaps": imu.gaps, "prior_gaps": imu.prior_gaps,
                          "gap_messages": imu.gap_messages[:10], "vi_init_s": vi_init_t,
                          "stationary_init": bool(imu.init.stationary) if imu.init else None,
                          "noise_scale": run.imu_noise_scale}
    gt = seq.groundtruth
    if gt is not None and len(t_arr) >= 3:
        summary["ate"] = ate_se3(np.asarray(gt.t_ns), np.asarray(gt.p), t_arr, T_w_b[:, :3, 3])
        summary["ate_tracking_poses"] = ate_se3(np.asarray(gt.t_ns), np.asarray(gt.p), t_arr,
                                                T_raw[:, :3, 3])
    if edge_link is not None and hasattr(edge_link, "summary"):
        try:
            summary["edge_link"] = edge_link.summary()
        except Exception as e:  # a summary must never lose the run
            summary["edge_link"] = {"error": str(e)}
    if record_graph is not None:
        atomic_write_text(Path(record_graph), json.dumps(graph_json(
            graph, kf_log, run.mode, cfg.selection.imu_weight, cfg.selection.min_covis_weight)))
    atomic_write_text(out_dir / "local_mapping.jsonl", local_mapping_lines(lm_stats))
    atomic_write_text(out_dir / "summary.json", json.dumps(summary, indent=2, default=float))
    for name in ("relocalised", "rejected_jump", "reinit"):
        tel.emit("counter", seq_t if processed else 0.0,
                 {"name": name, "value": tracker.counters[name]})
    tel.emit("run", seq_t if processed else 0.0,
             {"event": "end", "config": {}, "sequence": seq.name, "policy": run.policy,
              "mode": run.mode, "trace": cfg.link.up_trace, "scale": cfg.link.time_scale,
              "status": "complete", "out_dir": str(out_dir)})
    return summary
