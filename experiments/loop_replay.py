"""Offline replay of the edge's loop closing on a kept edge store, judged against ground truth.

`adaptslam run --edge inproc --edge-store FILE` (or a compose run's edge store) keeps every
keyframe upload in arrival order. `replay` feeds them through a fresh `edge.global_map.DeviceMap`
exactly as `EdgeService` does (insert with loop search, then iSAM2: `loop_iters` iterations
after a loop, else one), so a change of `MapParams` (loop verification) can be measured on
the same uploads, without tracking, the link or the device. Every PnP-verified hypothesis is
kept too (`ReplayResult.verified`), accepted by the consistency check or not, with its image
coverage (`spread`) and guided support (`support`, slam.loop_closure), so a threshold can be
read off before it is set.

Each accepted loop is judged by its **relative pose**, not by the place: T_cand_query (camera
of the query in the candidate's camera frame, metres) against the ground truth's
T_C_B · (T_w_b,cand⁻¹ T_w_b,query) · T_B_C. A loop is *wrong* when that error exceeds
`wrong_m` metres or `wrong_deg` degrees; a wrong loop is what pulls a map apart, while a
correct loop between views a few metres apart is harmless (experiments.loop_audit judges by
place). The loop's *correction* is how far it moves the query from the map's estimate just
before the loop (est_cand · T_cand_query against est_query): the drift it claims to remove.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, associate, quat_to_rot


@dataclass(frozen=True)
class ReplayedLoop:
    """One loop (accepted, or a PnP-verified hypothesis): ids, times (s from the earliest
    upload), inliers, the correction it implied and its pose error vs ground truth (metres,
    degrees; None without ground truth there)."""

    cand_id: int
    query_id: int
    t_cand_s: float
    t_query_s: float
    inliers: int
    corr_m: float
    corr_deg: float
    path_m: float                 # the map's path length from candidate to query (estimate)
    spread: float                 # PnP inliers' image coverage (slam.loop_closure)
    T_cand_query: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.eye(4))
    err_m: float | None = None
    err_deg: float | None = None
    support: int = -1             # guided matches of the candidate's window (-1: not computed)
    support_spread: float = -1.0  # their image coverage (query view)
    neighbour_support: tuple[int, ...] = ()   # in the query's covisible keyframes
    depth_agree: float = float("nan")     # share of the support at the query's stereo depth
    depth_bias_px: float = float("nan")   # median disparity, loop − query stereo (px)

    def wrong(self, wrong_m: float, wrong_deg: float) -> bool | None:
        """True/False by the thresholds; None when not judged (no ground truth)."""
        if self.err_m is None or self.err_deg is None:
            return None
        return self.err_m > wrong_m or self.err_deg > wrong_deg


@dataclass
class ReplayResult:
    """What one replay produced: the map, its loops in acceptance order, every PnP-verified
    hypothesis (accepted or not), the loop funnel."""

    device_map: Any
    loops: list[ReplayedLoop]
    verified: list[ReplayedLoop]
    loop_stats: dict[str, int]
    seconds: float


def pose_delta(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) of A⁻¹ B for 4×4 poses."""
    from experiments.loop_audit import _rel_angle_deg

    D = np.linalg.inv(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(_rel_angle_deg(A[:3, :3], B[:3, :3]))


def path_length(m: Any, est: dict[int, np.ndarray], a: int, b: int) -> float:
    """Length (m) of the path through the estimated positions of the map's keyframes taken
    between keyframes a and b, in keyframe time order."""
    t_a, t_b = sorted((m.kfs[a].t_ns, m.kfs[b].t_ns))
    ids = sorted((k for k, kf in m.kfs.items() if t_a <= kf.t_ns <= t_b and k in est),
                 key=lambda k: m.kfs[k].t_ns)
    if len(ids) < 2:
        return 0.0
    P = np.stack([est[k][:3, 3] for k in ids])
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def load_uploads(store_path: Path, device_id: str | None = None) -> list[Any]:
    """The store's keyframe uploads of one device in arrival order (KeyframeUpload). ValueError
    naming the file when it is not a store, is empty, or the device is ambiguous/absent."""
    from edge.store import EdgeStore
    from wire.schemas import KeyframeUpload, WireError, decode

    p = Path(store_path)
    if not p.is_file():
        raise ValueError(f"{p}: no such edge store")
    store = EdgeStore(p, read_only=True)         # ValueError naming p if it is no store
    try:
        dev = store.device(device_id)
        out = []
        for i, raw in enumerate(store.keyframes(dev)):
            try:
                out.append(decode(raw, KeyframeUpload))
            except WireError as e:
                raise ValueError(f"{p}: upload {i} of {dev} does not decode ({e})") from e
    finally:
        store.close()
    return out


def replay(uploads: Sequence[Any], edge_params: Any = None) -> ReplayResult:
    """Insert `uploads` in order into a fresh DeviceMap with loop search, optimising after each
    as EdgeService does (see module doc). edge_params: edge.service.EdgeParams."""
    import time

    from edge.global_map import DeviceMap
    from edge.service import EdgeParams

    if not uploads:
        raise ValueError("replay: no uploads")
    p = edge_params or EdgeParams()
    m = DeviceMap(str(uploads[0].device_id), p.map)
    loops: list[ReplayedLoop] = []
    verified: list[ReplayedLoop] = []
    t0_ns = min((kf.t_ns for kf in uploads), default=0)
    t0 = time.perf_counter()
    for kf in uploads:
        found = m.insert(kf)
        if m.last_verified or found:
            est = m.graph.poses()          # before the loops are optimised in
            verified += [_record(m, est, lc, t0_ns) for lc in m.last_verified]
            loops += [_record(m, est, lc, t0_ns) for lc in found]
        m.optimise(p.loop_iters if found else 1)
    return ReplayResult(m, loops, verified, dict(m.loop_stats), time.perf_counter() - t0)


def _record(m: Any, est: dict[int, np.ndarray], lc: Any, t0_ns: int) -> ReplayedLoop:
    """A LoopCandidate of map m as a ReplayedLoop, its correction against `est`, times from
    t0_ns."""
    cm, cd = pose_delta(est[lc.query_id], est[lc.cand_id] @ lc.T_cand_query)
    return ReplayedLoop(lc.cand_id, lc.query_id, (m.kfs[lc.cand_id].t_ns - t0_ns) * 1e-9,
                        (m.kfs[lc.query_id].t_ns - t0_ns) * 1e-9, lc.inliers, cm, cd,
                        path_length(m, est, lc.cand_id, lc.query_id), lc.spread,
                        lc.T_cand_query, support=lc.support,
                        support_spread=lc.support_spread,
                        neighbour_support=lc.neighbour_support,
                        depth_agree=lc.depth_agree, depth_bias_px=lc.depth_bias_px)


def _T_w_b(gt: PoseArrays, t_s: np.ndarray, max_dt_s: float) -> dict[int, np.ndarray]:
    """{index into t_s: T_w_b (4×4)} of the ground truth nearest each time (≤ max_dt_s)."""
    i_t, i_g = associate(np.asarray(t_s, np.float64), gt.t_s, max_dt_s)
    R = quat_to_rot(gt.q_wxyz[i_g])
    out = {}
    for k, (it, ig) in enumerate(zip(i_t.tolist(), i_g.tolist(), strict=True)):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], gt.p[ig]
        out[it] = T
    return out


def judge(loops: Sequence[ReplayedLoop], uploads: Sequence[Any], groundtruth: Any,
          T_B_C: np.ndarray, max_dt_s: float = 0.02) -> list[ReplayedLoop]:
    """`loops` with err_m / err_deg set from ground truth (world ← body, TUM) and the
    body ← camera extrinsic T_B_C; loops without ground truth at both ends stay unjudged."""
    from dataclasses import replace

    from evaluation.ate import as_pose_arrays

    gt = as_pose_arrays(groundtruth)
    T_BC = np.asarray(T_B_C, np.float64)
    t_ns = {kf.kf_id: kf.t_ns for kf in uploads}
    ids = sorted({i for lc in loops for i in (lc.cand_id, lc.query_id)}, key=t_ns.get)
    Tw = _T_w_b(gt, np.array([t_ns[i] * 1e-9 for i in ids]), max_dt_s)
    T_w_c = {ids[k]: T @ T_BC for k, T in Tw.items()}
    out = []
    for lc in loops:
        if lc.cand_id in T_w_c and lc.query_id in T_w_c:
            T_gt = np.linalg.inv(T_w_c[lc.cand_id]) @ T_w_c[lc.query_id]
            em, ed = pose_delta(T_gt, lc.T_cand_query)
            out.append(replace(lc, err_m=em, err_deg=ed))
        else:
            out.append(lc)
    return out


def edge_map_ate(result: ReplayResult, groundtruth: Any, T_B_C: np.ndarray) -> float | None:
    """RMS ATE (m, SE(3) alignment) of the replayed map's keyframes (world ← body), or None
    with fewer than 3 keyframes matched to ground truth."""
    from evaluation.ate import ate_rmse, rot_to_quat

    ids, t_ns, T_w_c = result.device_map.keyframe_poses()
    if len(ids) < 3:
        return None
    T_w_b = T_w_c @ np.linalg.inv(np.asarray(T_B_C, np.float64))
    est = PoseArrays(t_ns * 1e-9, T_w_b[:, :3, 3].copy(), rot_to_quat(T_w_b[:, :3, :3]))
    try:
        return float(ate_rmse(groundtruth, est, align="se3", max_dt_s=0.02)["rmse_m"])
    except ValueError:
        return None


@dataclass(frozen=True)
class Judgement:
    """Thresholds of a wrong loop (metres, degrees)."""

    wrong_m: float = 0.3
    wrong_deg: float = 5.0


def summary_row(name: str, result: ReplayResult, loops: Sequence[ReplayedLoop],
                verified: Sequence[ReplayedLoop], ate_m: float | None,
                j: Judgement = Judgement()) -> dict[str, Any]:
    """One table row: the variant, the loop funnel (with the wrong PnP-verified hypotheses),
    wrong accepted loops, worst error, edge-map ATE (both lists judged)."""
    verdicts = [lc.wrong(j.wrong_m, j.wrong_deg) for lc in loops]
    errs = [(lc.err_m, lc.err_deg) for lc in loops if lc.err_m is not None]
    st = result.loop_stats
    return {"variant": name, "keyframes": len(result.device_map.kfs),
            "queries": st.get("queries", 0), "retrieved": st.get("retrieved", 0),
            "refused_spread": st.get("rejected_spread", 0),
            "refused_support": st.get("rejected_support", 0),
            "refused_validation": st.get("rejected_validation", 0),
            "refused_depth": st.get("rejected_depth", 0),
            "verified": st.get("verified", 0),
            "verified_wrong": sum(lc.wrong(j.wrong_m, j.wrong_deg) is True for lc in verified),
            "accepted": len(loops),
            "wrong": sum(v is True for v in verdicts),
            "unjudged": sum(v is None for v in verdicts),
            "worst_err_m": max((e[0] for e in errs), default=None),
            "worst_err_deg": max((e[1] for e in errs), default=None),
            "edge_map_ate_m": ate_m, "seconds": result.seconds}


def _f(x: Any, nd: int = 3) -> str:
    return "–" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def markdown(title: str, rows: Sequence[dict[str, Any]]) -> str:
    """The rows of one store as a markdown table under `title`."""
    head = ("| variant | kfs | queries | retrieved "
            "| refused (spread / support / validation / depth) | verified | "
            "accepted | wrong | worst err [m / °] | edge-map ATE [m] | s |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [f"**{title}**", "", head]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['keyframes']} | {r['queries']} | {r['retrieved']} | "
            f"{r['refused_spread']} / {r['refused_support']} / {r['refused_validation']} / "
            f"{r.get('refused_depth', 0)} | "
            f"{r['verified']} ({r['verified_wrong']} wrong) | {r['accepted']} | {r['wrong']}"
            f"{' (+' + str(r['unjudged']) + ' unjudged)' if r['unjudged'] else ''} | "
            f"{_f(r['worst_err_m'])} / {_f(r['worst_err_deg'], 1)} | "
            f"{_f(r['edge_map_ate_m'])} | {r['seconds']:.1f} |")
    return "\n".join(lines)


def wrong_table(loops: Sequence[ReplayedLoop], j: Judgement = Judgement()) -> str:
    """The wrong loops, one line each (times s, inliers, correction and error m / °)."""
    bad = [lc for lc in loops if lc.wrong(j.wrong_m, j.wrong_deg)]
    if not bad:
        return ""
    lines = ["| cand → query [s] | inliers | spread | support (spread) | depth agree "
             "(bias px) | path [m] | correction [m / °] | error [m / °] |",
             "|---|---|---|---|---|---|---|---|"]
    for lc in bad:
        lines.append(f"| {lc.t_cand_s:.1f} → {lc.t_query_s:.1f} | {lc.inliers} | "
                     f"{lc.spread:.3f} | {lc.support if lc.support >= 0 else '–'} "
                     f"({lc.support_spread:.3f}) | {lc.depth_agree:.2f} "
                     f"({lc.depth_bias_px:+.2f}) | "
                     f"{lc.path_m:.1f} | {lc.corr_m:.2f} / {lc.corr_deg:.1f} | "
                     f"{_f(lc.err_m, 2)} / "
                     f"{_f(lc.err_deg, 1)} |")
    return "\n".join(lines)


def parse_variant(text: str) -> tuple[str, list[str]]:
    """`NAME` or `NAME:KEY=VALUE,KEY=VALUE` (EdgeParams fields, map.* for MapParams) →
    (name, overrides). ValueError naming the text when malformed."""
    name, _, rest = text.partition(":")
    if not name.strip():
        raise ValueError(f"variant {text!r}: empty name (NAME or NAME:key=value,...)")
    sets = [s.strip() for s in rest.split(",") if s.strip()]
    for s in sets:
        if "=" not in s:
            raise ValueError(f"variant {text!r}: {s!r} is not KEY=VALUE")
    return name.strip(), sets


def edge_params_with(overrides: Sequence[str]) -> Any:
    """EdgeParams with `overrides` (KEY=VALUE, map.* for MapParams; values as YAML scalars).
    ValueError naming an unknown key or a value of the wrong type."""
    from dataclasses import fields, replace

    import yaml

    from edge.service import EdgeParams

    p = EdgeParams()
    for o in overrides:
        key, _, raw = o.partition("=")
        key = key.strip()
        val = yaml.safe_load(raw)
        target_is_map = key.startswith("map.")
        obj = p.map if target_is_map else p
        fname = key[4:] if target_is_map else key
        known = {f.name: f for f in fields(obj)}
        if fname not in known or fname == "map":
            raise ValueError(f"{key}: no such edge parameter (known: "
                             f"{', '.join(sorted(known))}{'' if target_is_map else ', map.*'})")
        new = replace(obj, **{fname: _typed(getattr(obj, fname), val, o)})
        p = replace(p, map=new) if target_is_map else new
    return p


def _typed(cur: Any, val: Any, text: str) -> Any:
    """`val` as the type of the current value `cur` (None: as given); ValueError naming
    `text` when it does not fit (a bool is not a number here)."""
    if cur is None:
        return val
    if isinstance(cur, bool):
        ok = isinstance(val, bool)
    elif isinstance(cur, float):
        ok = isinstance(val, (int, float)) and not isinstance(val, bool)
        val = float(val) if ok else val
    else:
        ok = isinstance(val, type(cur)) and not isinstance(val, bool)
    if not ok:
        raise ValueError(f"{text}: expected {type(cur).__name__}")
    return val
