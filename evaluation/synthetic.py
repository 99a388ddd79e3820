"""A synthetic but realistic telemetry stream for tests and size/speed measurements.

Poses follow a given ground-truth trajectory (plus noise) at `rate_hz`; every 10th frame is a
keyframe, uploaded under a per-window budget D = share x capacity x window; per-stage latencies
are drawn from log-normal laws around plausible means; netem reports capacity per window.
Everything is a real `wire.schemas.Telemetry` and round-trips through encode/decode.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, quat_to_rot

STAGE_MEANS_MS: dict[str, float] = {
    "tracking": 25.0, "local_map_selection": 3.0, "local_ba": 60.0, "upload_selection": 2.0,
    "upload_queue": 40.0, "link_transfer": 120.0, "edge_optimisation": 150.0,
    "downlink": 80.0, "map_merge": 5.0,
}


def _T(p: np.ndarray, q: np.ndarray) -> list[float]:
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(q[None])[0]
    T[:3, 3] = p
    return [float(x) for x in T.ravel()]


def synthetic_telemetry(gt: PoseArrays, duration_s: float = 120.0, rate_hz: float = 20.0,
                        seed: int = 0, device_id: str = "dev0", sigma_m: float = 0.03,
                        wall_t0: float = 1.7e9, lost_frames: tuple[int, int] = (300, 320),
                        edge_id: str = "edge", netem_id: str = "netem") -> list[Any]:
    """Telemetry records (device, edge, netem) of a `duration_s` run, sorted by wall time.
    Edge and netem records carry their own sender ids (`edge_id`, `netem_id`) like the real
    services do."""
    from wire.schemas import TELEMETRY_KINDS, Telemetry

    with_kf_events = "kf_event" in TELEMETRY_KINDS    # requested from wire (INTERFACES Changes)
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    t_seq = gt.t_s[0] + np.arange(n) / rate_hz
    t_seq = t_seq[t_seq <= gt.t_s[-1]]
    idx = np.clip(np.searchsorted(gt.t_s, t_seq), 0, len(gt) - 1)
    recs: list[Any] = []

    def emit(role: str, kind: str, ts: float, payload: dict[str, Any], dw: float = 0.0) -> None:
        if kind == "kf_event" and not with_kf_events:
            return
        wall = wall_t0 + (ts - t_seq[0]) + dw
        sender = {"device": device_id, "edge": edge_id, "netem": netem_id}[role]
        recs.append(Telemetry(role, sender, kind, float(ts), float(wall), payload))

    emit("device", "run", t_seq[0], {"event": "start", "sequence": "V101", "policy": "adaptslam",
                                     "mode": "stereo", "trace": "foot1", "scale": 1.0,
                                     "config": {"run": {"seed": seed}}})
    window = 1.0
    kf_id = 0
    for i, (ts, j) in enumerate(zip(t_seq, idx, strict=True)):
        tracked = not (lost_frames[0] <= i < lost_frames[1])
        p = gt.p[j] + rng.normal(0.0, sigma_m, 3)
        emit("device", "pose", ts, {"frame": i, "t_s": float(ts), "T_w_b": _T(p, gt.q_wxyz[j]),
                                    "tracked": tracked})
        emit("device", "latency", ts, {"stage": "tracking",
                                       "ms": float(rng.lognormal(np.log(25.0), 0.3))})
        if i % 10 == 0 and tracked:
            role = "uploaded" if rng.random() < 0.6 else "not_uploaded"
            emit("device", "keyframe", ts, {"kf_id": kf_id, "t_s": float(ts), "role": "local",
                                            "T_w_b": _T(p, gt.q_wxyz[j])})
            emit("device", "keyframe", ts, {"kf_id": kf_id, "t_s": float(ts), "role": role,
                                            "T_w_b": _T(p, gt.q_wxyz[j])}, 0.05)
            emit("device", "kf_event", ts, {"kf_id": kf_id, "event": "created"})
            for stage in ("local_map_selection", "local_ba", "upload_selection"):
                ms = float(rng.lognormal(np.log(STAGE_MEANS_MS[stage]), 0.4))
                emit("device", "latency", ts, {"stage": stage, "ms": ms})
            if role == "uploaded":
                hops = [rng.lognormal(np.log(STAGE_MEANS_MS[s]), 0.4) / 1e3 for s in
                        ("link_transfer", "edge_optimisation", "downlink")]
                emit("edge", "kf_event", ts, {"kf_id": kf_id, "event": "received"}, hops[0])
                emit("edge", "kf_event", ts, {"kf_id": kf_id, "event": "in_map"},
                     hops[0] + hops[1])
                emit("device", "kf_event", ts, {"kf_id": kf_id, "event": "on_device"},
                     sum(hops))
                if kf_id % 3 == 0:     # merged back from the edge map: an anchor candidate
                    emit("device", "keyframe", ts, {"kf_id": kf_id, "t_s": float(ts),
                                                    "role": "anchor",
                                                    "T_w_b": _T(p, gt.q_wxyz[j])}, sum(hops))
                for s, h in zip(("link_transfer", "edge_optimisation", "downlink"), hops,
                                strict=True):
                    emit("edge" if s == "edge_optimisation" else "device", "latency", ts,
                         {"stage": s, "ms": 1e3 * h})
            kf_id += 1
        if i % int(rate_hz * window) == 0:
            cap_up = float(2e6 * (1.0 + 0.5 * np.sin(ts / 7.0)) + rng.normal(0, 1e5))
            cap_dn = 2.0 * cap_up
            D = 0.01 * cap_up * window / 8.0 * 10
            emit("netem", "capacity", ts, {"direction": "up", "bps": cap_up})
            emit("netem", "capacity", ts, {"direction": "down", "bps": cap_dn})
            emit("device", "budget", ts, {"D_bytes": D, "window_s": window})
            emit("device", "bytes", ts, {"direction": "up", "bytes": float(D * rng.uniform(0.3,
                                         1.0)), "window_s": window})
            emit("device", "bytes", ts, {"direction": "down",
                                         "bytes": float(rng.uniform(2e3, 2e4)),
                                         "window_s": window})
    emit("device", "counter", t_seq[-1], {"name": "keyframes", "value": kf_id})
    emit("device", "run", t_seq[-1], {"event": "end", "status": "complete"}, 0.5)
    recs.sort(key=lambda r: r.wall_time_s)
    return recs
