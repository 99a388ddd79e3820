"""`adaptslam bench device`: tracking fps, pose-only optimiser cost, and local-map latency per
policy on ONE recorded keyframe stream (the paper's Table I: mean ± std ms of local-map
construction (selection) + optimisation (local BA)).

The keyframe stream is recorded once (tracking + inline local mapping with DropOldest), each
keyframe snapshotted as inserted (features, map-point links, new points, pose); it is then
replayed into a fresh map per policy, policies in lock-step keyframe by keyframe, so every
policy sees identical keyframes and the same machine load.
Sources: the V102/V101 render when present (first N frames), else the synthetic room.
The 1-minute load average is reported: this 2-core machine is shared, so absolute times vary.
`concurrent`: the device loop with local mapping beside tracking, local BA in the worker
process vs in the tracking process's mapping thread (tracking-latency tails = GIL stalls).
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from adaptslam.config import LOCAL_POLICIES, Config, load_config
from device.metrics import percentiles

TABLE_ORDER = ("random", "drop_oldest", "orbbuf", "bruteforce", "orbslam3", "adaptslam")


@dataclass
class KfSnapshot:
    """One keyframe as tracking inserted it + the map points it created."""

    kf: Any
    new_idx: np.ndarray
    new_ids: np.ndarray
    new_pos: np.ndarray


def _sequence(name: str) -> tuple[Any, str]:
    """(sequence, name) or (None, "synthetic") when it is not available here."""
    from adaptslam.paths import DataNotFoundError
    from sequences import load_sequence

    try:
        return load_sequence(name), name
    except (DataNotFoundError, FileNotFoundError, ValueError):
        return None, "synthetic"


def tracking_fps(seq: Any, frames: int, cfg: Config) -> dict[str, Any]:
    """Run the device loop on `frames` frames (inline mapping) and report tracking cost:
    wall time per frame and CPU time per frame (process time of all threads during tracking,
    i.e. both ORB threads: 1000/cpu_ms is the fps one core would sustain — independent of
    other processes competing for the CPU)."""
    import tempfile
    from pathlib import Path

    from device.run import run_device

    c = copy.deepcopy(cfg)
    c.run.max_frames = frames
    c.run.local_mapping_thread = False     # tracking CPU time then excludes local mapping
    with tempfile.TemporaryDirectory() as d:
        s = run_device(c, Path(d), sequence=seq)
    lat = s["latency_ms"]
    return {"frames": s["processed"], "tracked": s["tracked"], "keyframes": s["keyframes"],
            "tracking_fps": s["tracking_fps"], "loop_fps": s["fps"],
            "tracking_ms": lat["tracking"], "tracking_cpu_ms": lat["tracking_cpu"],
            "tracking_fps_cpu": 1e3 / lat["tracking_cpu"]["mean"],
            "orb_ms_p50": lat["orb"].get("p50"),
            "stereo_ms_p50": lat["stereo"].get("p50"), "track_ms_p50": lat["track"].get("p50"),
            "ate_rmse_m": s.get("ate", {}).get("rmse_m")}


def concurrent_mapping(seq: Any, frames: int, cfg: Config) -> dict[str, Any]:
    """The device loop with local mapping running beside tracking (as fast as possible):
    GTSAM local BA in the worker process vs in the mapping thread of the tracking process
    (where GTSAM holds the GIL). Tracking latency percentiles show the stalls; the BA parts
    (problem extraction, worker solve, transfer overhead, write-back) come from the process
    run."""
    import tempfile
    from pathlib import Path

    from device.run import run_device

    out: dict[str, Any] = {}
    for name, process in (("process", True), ("thread", False)):
        c = copy.deepcopy(cfg)
        c.run.max_frames = frames
        c.run.local_mapping_thread = True
        c.run.local_ba_process = process
        c0 = time.process_time()
        with tempfile.TemporaryDirectory() as d:
            s = run_device(c, Path(d), sequence=seq)
        lm = s["local_mapping"]
        out[name] = {"frames": s["processed"], "tracked": s["tracked"],
                     "keyframes": s["keyframes"], "loop_fps": s["fps"],
                     "tracking_fps": s["tracking_fps"], "wall_s": s["wall_s"],
                     "main_process_cpu_s": time.process_time() - c0,
                     "tracking_ms": s["latency_ms"]["tracking"],
                     "selection_ms": lm["selection_ms"], "ba_ms": lm["ba_ms"],
                     "ba_parts_ms": lm["ba_parts_ms"], "ba_aborted": lm["ba_aborted"],
                     "skipped_queued": lm["skipped_queued"],
                     "ate_rmse_m": s.get("ate", {}).get("rmse_m")}
    p99 = [out[k]["tracking_ms"].get("p99") for k in ("thread", "process")]
    out["tracking_p99_thread_over_process"] = p99[0] / p99[1] if all(p99) else None
    return out


def record_stream(seq: Any, cfg: Config, frames: int, start: int = 0
                  ) -> tuple[list[KfSnapshot], Any, Any]:
    """Track frames [start, start+frames) with inline DropOldest local mapping; snapshot
    each keyframe as inserted."""
    from device.run import camera_of
    from slam.features import OrbExtractor
    from slam.local_mapping import LocalMapper
    from slam.map import Map
    from slam.selection import get_policy
    from slam.tracking import Tracker, TrackerConfig
    from slam.uncertainty import PoseGraph

    cam, rect = camera_of(seq)
    orb = seq.calib.orb
    ex = OrbExtractor(cfg.run.n_features, orb.scale_factor, orb.n_levels, orb.ini_th_fast,
                      orb.min_th_fast)
    mp = Map(orb.scale_factor, orb.n_levels)
    tr = Tracker(cam, ex, mp, TrackerConfig(camera_rate_hz=seq.calib.camera_rate_hz))
    l_loc, l_f = cfg.local_map_sizes("stereo")
    graph = PoseGraph(cfg.selection.imu_weight, cfg.selection.min_covis_weight)
    lm = LocalMapper(mp, cam, rect.T_B_C0rect, get_policy("drop_oldest", cfg.selection), graph,
                     l_loc, l_f, False, orb.scale_factor, cfg.run.ba_iterations)
    stream: list[KfSnapshot] = []
    T_w_c0 = np.asarray(rect.T_B_C0rect, np.float64)
    for i in range(start, min(start + frames, len(seq.cam_t_ns))):
        left, right = rect.remap(*seq.load_stereo(i))
        res = tr.track(i, int(seq.cam_t_ns[i]), left, right, T_w_c_init=T_w_c0)
        kf = res.keyframe
        if kf is None:
            continue
        new = np.flatnonzero((kf.point_ids >= 0)
                             & (mp.first_keyframe(np.maximum(kf.point_ids, 0)) == kf.id))
        new = new[np.argsort(kf.point_ids[new], kind="stable")]   # creation (= id) order
        snap = copy.deepcopy(kf)
        stream.append(KfSnapshot(snap, new, kf.point_ids[new].copy(),
                                 mp.points(kf.point_ids[new])))
        lm.process(kf.id)
    return stream, cam, rect


def replay(stream: list[KfSnapshot], policies: list[str], cfg: Config, cam: Any,
           rect: Any) -> dict[str, dict[str, Any]]:
    """Insert the recorded keyframes into one fresh map per policy and run local mapping,
    all policies in lock-step (keyframe by keyframe), so load changes of this shared machine
    hit every policy alike."""
    from slam.local_mapping import LocalMapper
    from slam.map import Map
    from slam.selection import get_policy
    from slam.uncertainty import PoseGraph

    l_loc, l_f = cfg.local_map_sizes("stereo")
    maps, mappers = {}, {}
    rec: dict[str, dict[str, list]] = {}
    for name in policies:
        maps[name] = Map()
        graph = PoseGraph(cfg.selection.imu_weight, cfg.selection.min_covis_weight)
        mappers[name] = LocalMapper(maps[name], cam, rect.T_B_C0rect,
                                    get_policy(name, cfg.selection), graph, l_loc, l_f, False,
                                    1.2, cfg.run.ba_iterations)
        rec[name] = {"sel": [], "ba": [], "loc": [], "fix": [], "err": [], "sets": {}}
    for snap in stream:
        for name in policies:
            mp, r = maps[name], rec[name]
            kf = copy.deepcopy(snap.kf)
            kf.point_ids[snap.new_idx] = -1
            mp.add_keyframe(kf)
            ids = mp.create_points(kf, snap.new_idx, snap.new_pos)
            if not np.array_equal(ids, snap.new_ids):
                raise RuntimeError("replay: map point ids diverged from the recording")
            try:
                st = mappers[name].process(kf.id)
            except Exception as e:  # e.g. brute force above its cap: reported, not fatal
                r["err"].append(f"kf {kf.id}: {type(e).__name__}: {e}")
                continue
            r["sel"].append(st.selection_ms)
            r["ba"].append(st.ba_ms)
            r["loc"].append(len(st.local))
            r["fix"].append(len(st.fixed))
            r["sets"][kf.id] = frozenset(st.local)
    out: dict[str, dict[str, Any]] = {}
    for name, r in rec.items():
        tot = [a + b for a, b in zip(r["sel"], r["ba"], strict=True)]
        out[name] = {"selection_ms": percentiles(r["sel"]), "ba_ms": percentiles(r["ba"]),
                     "total_ms": percentiles(tot),
                     "mean_local": float(np.mean(r["loc"])) if r["loc"] else 0.0,
                     "mean_fixed": float(np.mean(r["fix"])) if r["fix"] else 0.0,
                     "errors": r["err"][:5], "n_errors": len(r["err"]),
                     "kloc_jaccard_vs_adaptslam": _mean_jaccard(r["sets"],
                                                                rec.get("adaptslam", {}))}
    return out


def _mean_jaccard(sets: dict[int, frozenset], ref: dict[str, Any]) -> float | None:
    """Mean |A ∩ B| / |A ∪ B| of a policy's K_loc and the reference policy's, keyframe by
    keyframe (same recorded stream, so the same keyframe ids and covisibility): how far the
    policies' local maps actually differ."""
    other = ref.get("sets", {})
    common = [k for k in sets if k in other and (sets[k] or other[k])]
    if not common:
        return None
    return float(np.mean([len(sets[k] & other[k]) / len(sets[k] | other[k]) for k in common]))


def pose_only_cost(repeats: int = 20) -> dict[str, float]:
    """ms of one pose-only optimisation (400 stereo points): numpy GN vs GTSAM LM."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    from slam.camera import StereoCamera, se3_exp, se3_inv, transform
    from slam.pose_opt import optimize_pose

    cam = StereoCamera(436.0, 436.0, 376.0, 240.0, 0.11, 752, 480)
    rng = np.random.default_rng(0)
    P_c = np.c_[rng.uniform(-2, 2, 400), rng.uniform(-1.2, 1.2, 400), rng.uniform(1, 8, 400)]
    T = se3_exp(np.array([0.05, 0.0, 0.02, 0.01, 0.0, 0.0]))
    P_w = transform(se3_inv(T), P_c)
    z = cam.project(P_c) + rng.normal(0, 0.5, (400, 3))
    t0 = time.perf_counter()
    for _ in range(repeats):
        optimize_pose(np.eye(4), P_w, z[:, :2], z[:, 2], np.ones(400), cam)
    gn = (time.perf_counter() - t0) / repeats * 1e3
    K = gtsam.Cal3_S2Stereo(cam.fx, cam.fy, 0.0, cam.cx, cam.cy, cam.baseline)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(np.sqrt(7.815))
    noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    t0 = time.perf_counter()
    for _ in range(repeats):
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3())
        for j in range(400):
            g.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(z[j, 0], z[j, 2], z[j, 1]),
                                              noise, X(0), L(j), K))
            v.insert(L(j), P_w[j])
            g.add(gtsam.NonlinearEqualityPoint3(L(j), P_w[j]))
        gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    gt = (time.perf_counter() - t0) / repeats * 1e3
    return {"numpy_gn_ms": gn, "gtsam_lm_ms": gt, "gtsam_over_numpy": gt / gn}


def _ratio(a: dict, b: dict) -> float | None:
    ma, mb = a["total_ms"].get("mean"), b["total_ms"].get("mean")
    return float(ma / mb) if ma and mb else None


def run(args: Any) -> dict[str, Any]:
    """The benchmark (see module doc); `args.quick` = small sizes."""
    quick = bool(getattr(args, "quick", False))
    cfg = load_config(None, ["run.n_features=1000"] + (
        # brute force is exhaustive: cap it in quick mode (above the cap it reports an error)
        ["selection.bruteforce_max_combinations=20000"] if quick else []))
    out: dict[str, Any] = {"load_avg_1m_start": os.getloadavg()[0], "quick": quick}
    micro, _ = _sequence("euroc-micro")
    out["tracking"] = {"euroc-micro": tracking_fps(micro, 40 if quick else 95, cfg)}
    render, rname = _sequence("V102")
    if rname != "synthetic":
        out["tracking"][rname] = tracking_fps(render, 100 if quick else 300, cfg)
    if rname != "synthetic":
        out["concurrent"] = {rname: concurrent_mapping(render, 150 if quick else 500, cfg)}
    out["pose_only"] = pose_only_cost(5 if quick else 20)
    src, sname = (render, rname) if rname != "synthetic" else _sequence("V101")
    frames, start = (80, 480) if quick else (400, 400)      # a moving part of V102/V101
    if sname == "synthetic":
        start = 0
        from device.synthetic import SyntheticSequence

        src = SyntheticSequence(60 if quick else 240, seed=3, speed=2.5,
                                width=376 if quick else 752, height=240 if quick else 480)
    t0 = time.perf_counter()
    stream, cam, rect = record_stream(src, cfg, frames, start)
    out["stream"] = {"source": sname, "start_frame": start,
                     "frames": min(frames, len(src.cam_t_ns) - start),
                     "keyframes": len(stream), "record_s": time.perf_counter() - t0}
    pol = replay(stream, [n for n in TABLE_ORDER if n in LOCAL_POLICIES], cfg, cam, rect)
    out["local_map"] = pol
    out["ratio_adaptslam_over_drop_oldest"] = _ratio(pol["adaptslam"], pol["drop_oldest"])
    out["ratio_orbslam3_over_adaptslam"] = _ratio(pol["orbslam3"], pol["adaptslam"])
    out["load_avg_1m_end"] = os.getloadavg()[0]
    fps = out["tracking"]["euroc-micro"]["tracking_fps"]
    r = out["ratio_adaptslam_over_drop_oldest"]
    out["targets"] = {"stereo_tracking_fps_ge_20": fps >= 20,
                      "stereo_tracking_fps_cpu_ge_20":
                          out["tracking"]["euroc-micro"]["tracking_fps_cpu"] >= 20,
                      "adaptslam_over_drop_oldest_le_1.05": r is not None and r <= 1.05}
    if not getattr(args, "json", False):
        _print(out)
    return out


def _print(out: dict[str, Any]) -> None:
    print(f"load average (1 min): {out['load_avg_1m_start']:.1f} → {out['load_avg_1m_end']:.1f}")
    for name, t in out["tracking"].items():
        print(f"tracking {name}: {t['tracking_fps']:.1f} fps wall, {t['tracking_fps_cpu']:.1f} fps"
              f" per CPU core (p50 {t['tracking_ms']['p50']:.1f}"
              f" ms; orb {t['orb_ms_p50']:.1f}, stereo {t['stereo_ms_p50']:.1f}, track "
              f"{t['track_ms_p50']:.1f}), loop {t['loop_fps']:.1f} fps")
    for name, cc in out.get("concurrent", {}).items():
        for mode in ("process", "thread"):
            c = cc[mode]
            parts = c["ba_parts_ms"]
            print(f"concurrent mapping ({name}, local BA in {mode}): loop {c['loop_fps']:.1f} "
                  f"fps, tracking p50 {c['tracking_ms'].get('p50', 0):.1f} / p99 "
                  f"{c['tracking_ms'].get('p99', 0):.1f} ms, {c['keyframes']} keyframes, "
                  f"BA {c['ba_ms'].get('mean', 0):.0f} ms (transfer "
                  f"{parts['transfer_ms'].get('mean', 0):.1f} ms)")
    p = out["pose_only"]
    print(f"pose-only: numpy GN {p['numpy_gn_ms']:.2f} ms, GTSAM LM {p['gtsam_lm_ms']:.2f} ms")
    s = out["stream"]
    print(f"keyframe stream: {s['source']}, {s['frames']} frames, {s['keyframes']} keyframes")
    print(f"{'policy':<12} {'selection ms':>16} {'local BA ms':>16} {'total ms':>16}"
          "  |K_loc| |K_f|  J(K_loc, AdaptSLAM's)")
    for name, r in out["local_map"].items():
        def ms(d: dict) -> str:
            return f"{d.get('mean', float('nan')):7.1f} ± {d.get('std', float('nan')):5.1f}"
        print(f"{name:<12} {ms(r['selection_ms']):>16} {ms(r['ba_ms']):>16} "
              f"{ms(r['total_ms']):>16}  {r['mean_local']:5.1f} {r['mean_fixed']:5.1f}  "
              + (f"{r['kloc_jaccard_vs_adaptslam']:.2f}"
                 if r.get("kloc_jaccard_vs_adaptslam") is not None else "–"))
    print(f"AdaptSLAM / DropOldest = {out['ratio_adaptslam_over_drop_oldest']}")
    print(f"ORB-SLAM3 / AdaptSLAM  = {out['ratio_orbslam3_over_adaptslam']}")
