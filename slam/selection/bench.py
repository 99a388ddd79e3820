"""`adaptslam bench selection [--json] [--quick] [--graph FILE]`: selection-policy benchmark.

Scenario, for each (ρ, l_loc) with ρ ∈ {20, 60, 120} and l_loc ∈ {10, 25} (l_f = 9 for
l_loc = 10, 10 for l_loc = 25, the paper's V/VI sizes): pose graphs grown like a real run
(graphgen.RunModel: a stereo-inertial camera looping a room, covisibility decaying with
distance and view angle, revisits; or a recorded graph with --graph); at several keyframes k
of the run the candidates are the ρ keyframes before k (K \\ K_g,user) and the anchor pool is
every older keyframe (K_g,user). Measured (wall time, best of `repeats`, then the median over
the snapshots):
- ms per select_local of every policy (bruteforce only where under its combination cap);
- reuse vs direct: the whole Alg. 2 with Alg. 3 (exact) vs with direct Cholesky evaluation
  of every candidate (same beam, same choices), its speed-up, and the largest difference of
  any evaluated gain (reuse_max_abs_err) and of the paper's approximate (15)/(16) form; also
  a "batched direct" reference (every Ĩ(Λ ∪ {n}) built and factored in one numpy call, no
  reuse) to separate the gain of Alg. 3 from that of vectorisation;
- uncertainty gaps: on instances small enough for brute force, (Unc_policy − Unc_bf)/|Unc_bf|
  for Problem 3 (K_loc with k anchored) and Problem 1 (K_loc and K_fixed jointly);
- upload (Problem 2): ms per select_upload and the global-map uncertainty gap to brute force.
Numbers depend on the machine's load; the table prints them as measured.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from slam.selection.base import POLICY_MODULES, get_policy, local_component
from slam.selection.bruteforce import TooManyCombinationsError
from slam.selection.graphgen import RunModel, graph_from_json_obj, grow_graph
from slam.selection.greedy import grow
from slam.uncertainty import DisconnectedError, PoseGraph, uncertainty

RHOS = (20, 60, 120)
L_LOCS = (10, 25)


class _Cfg:
    """Minimal SelectionConfig stand-in (slam must not depend on adaptslam at import)."""

    def __init__(self, **kw: Any) -> None:
        self.H, self.l_thr, self.reuse, self.seed = 5, 30, "exact", 0
        self.bruteforce_max_combinations = 2_000_000
        self.__dict__.update(kw)


def _best_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """(best wall ms, result); the best process-CPU ms goes to _best_ms.cpu_ms."""
    best, best_cpu, out = math.inf, math.inf, None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best_cpu = min(best_cpu, time.process_time() - c)
        best = min(best, time.perf_counter() - t)
    _best_ms.cpu_ms = best_cpu * 1e3       # type: ignore[attr-defined]
    return best * 1e3, out


def single_thread_blas() -> bool:
    """Ask numpy's bundled OpenBLAS for one thread (small matrices: threads only add
    contention, badly so on a loaded machine). Best effort; True if it worked."""
    import ctypes
    import glob
    import os

    libdir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
    for lib in glob.glob(os.path.join(libdir, "*openblas*")):
        try:
            handle = ctypes.CDLL(lib)
            for fn in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_",
                       "openblas_set_num_threads"):
                if hasattr(handle, fn):
                    getattr(handle, fn)(1)
                    return True
        except OSError:
            continue
    return os.environ.get("OPENBLAS_NUM_THREADS") == "1"


def _load() -> float | None:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _snapshots(graph_ids: list[int], rho: int, n: int) -> list[int]:
    """Positions (indices into the temporal id list) of n keyframes k with ≥ rho + 10 older."""
    lo = min(len(graph_ids) - 1, rho + 10)
    return sorted({int(x) for x in np.linspace(lo, len(graph_ids) - 1, n)})


def _prefix_graph(src: PoseGraph, ids: list[int]) -> PoseGraph:
    """The graph as it was when ids[-1] was inserted (keyframes ids, all their edges)."""
    g = PoseGraph(imu_weight=src.imu_weight, min_covis_weight=src.min_covis_weight)
    keep = set(ids)
    for kf in ids:
        g.add_keyframe(kf)
    for a in ids:
        for b in src.neighbors(a):
            if b in keep and src.order(a) < src.order(b):
                if src.has_imu_edge(a, b):
                    g.add_imu_edge(a, b)
                c = src.covisibility(a, b)
                if c:
                    g.set_covisibility(a, b, c)
    return g


def _gap(u: float | None, ref: float) -> float | None:
    return None if u is None else (u - ref) / abs(ref)


def _unc3(g: PoseGraph, k: int, k_loc: list[int]) -> float | None:
    try:
        return uncertainty(g, k_loc, [k])
    except DisconnectedError:
        return None


def run(args: Any) -> dict[str, Any]:
    """Run the benchmark; returns the result dict (prints a table unless args.json)."""
    blas_1 = single_thread_blas()
    load_before = _load()
    quick = bool(getattr(args, "quick", False))
    tiny = bool(getattr(args, "tiny", False))      # tests only: one small case
    graph_file = getattr(args, "graph", None)
    repeats = 1 if tiny else 3 if quick else 5
    n_snap = 1 if tiny else 2 if quick else 4
    if graph_file:
        path = Path(graph_file)
        try:
            obj = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: graph file not found") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON: {e}") from None
        full = graph_from_json_obj(obj, str(path))
        source: dict[str, Any] = {"graph_file": str(path), "n_keyframes": len(full)}
    else:
        model = RunModel(n_keyframes=220 if quick else 300)
        full = grow_graph(model)
        source = {"generator": "graphgen.RunModel", **model.__dict__}
    ids = full.ids()
    if len(ids) < 40:
        raise ValueError(f"{graph_file or 'graph'}: {len(ids)} keyframes; the selection "
                         "benchmark needs at least 40")
    # brute force in the timing grid only where cheap; the gap study below uses the full cap
    policies = {name: get_policy(name, _Cfg(bruteforce_max_combinations=50_000))
                for name in POLICY_MODULES}
    grid: list[dict[str, Any]] = []
    headline: dict[str, Any] = {}
    rhos = (20,) if tiny else (20, 60) if quick else RHOS
    for rho in rhos:
        if len(ids) < rho + 12:        # a recorded graph shorter than this case
            continue
        snaps = _snapshots(ids, rho, n_snap)
        graphs = {pos: _prefix_graph(full, ids[: pos + 1]) for pos in snaps}
        for l_loc in (10,) if tiny else L_LOCS:
            l_f = 9 if l_loc == 10 else 10
            row: dict[str, Any] = {"rho": rho, "l_loc": l_loc, "l_f": l_f}
            ms: dict[str, list[float]] = {p: [] for p in policies}
            cpu: dict[str, list[float]] = {p: [] for p in policies}
            unc: dict[str, list[float | None]] = {p: [] for p in policies}
            t_ex, t_di, err_ex, err_ap, same = [], [], 0.0, 0.0, True
            refused = False
            c_ex: list[float] = []
            c_di: list[float] = []
            t_bd: list[float] = []
            c_bd: list[float] = []
            for pos in snaps:
                g, k = graphs[pos], ids[pos]
                cands, pool = ids[pos - rho: pos], ids[: pos - rho]
                for name, pol in policies.items():
                    if name == "bruteforce" and refused:
                        continue
                    try:
                        t, sel = _best_ms(lambda pol=pol, g=g, k=k, c=cands, p=pool, n=l_loc,
                                          f=l_f: pol.select_local(g, k, c, p, n, f),
                                          1 if name == "bruteforce" else repeats)
                    except TooManyCombinationsError:
                        refused = True
                        ms["bruteforce"], unc["bruteforce"], cpu["bruteforce"] = [], [], []
                        continue
                    ms[name].append(t)
                    cpu[name].append(_best_ms.cpu_ms)   # type: ignore[attr-defined]
                    unc[name].append(sel.unc)
                comp = local_component(g, k, cands)
                W, wa = g.weight_matrix(comp), g.weight_to_set(comp, [k])
                te, r_ex = _best_ms(lambda W=W, wa=wa, n=l_loc: grow(W, wa, 0, max_add=n),
                                    2 * repeats)
                c_ex.append(_best_ms.cpu_ms)  # type: ignore[attr-defined]
                td, r_di = _best_ms(lambda W=W, wa=wa, n=l_loc: grow(W, wa, 0, max_add=n,
                                                                     mode="off"),
                                    2 if quick else 3)
                c_di.append(_best_ms.cpu_ms)  # type: ignore[attr-defined]
                tb, r_bd = _best_ms(lambda W=W, wa=wa, n=l_loc: grow(W, wa, 0, max_add=n,
                                                                     mode="batched-direct"),
                                    2 * repeats)
                t_bd.append(tb)
                c_bd.append(_best_ms.cpu_ms)  # type: ignore[attr-defined]
                same &= abs(r_ex.logdet - r_bd.logdet) <= 1e-9
                t_ex.append(te)
                t_di.append(td)
                same &= abs(r_ex.logdet - r_di.logdet) <= 1e-9
                chk = grow(W, wa, 0, max_add=l_loc, check=True).stats
                err_ex = max(err_ex, chk["max_abs_err_exact"])
                err_ap = max(err_ap, chk["max_abs_err_approx"])
            row["ms_per_selection"] = {p: round(statistics.median(v), 3) for p, v in ms.items()
                                       if v}
            row["cpu_ms_per_selection"] = {p: round(statistics.median(v), 3)
                                           for p, v in cpu.items() if v}
            row["alg2_cpu_ms_reuse"] = round(statistics.median(c_ex), 3)
            row["alg2_cpu_ms_direct"] = round(statistics.median(c_di), 3)
            row["alg2_ms_batched_direct"] = round(statistics.median(t_bd), 3)
            row["alg2_cpu_ms_batched_direct"] = round(statistics.median(c_bd), 3)
            row["reuse_speedup_cpu"] = round(statistics.median(c_di)
                                             / statistics.median(c_ex), 2)
            row["bruteforce"] = "ran" if ms["bruteforce"] else "refused (over 50000 combinations)"
            row["alg2_ms_reuse"] = round(statistics.median(t_ex), 3)
            row["alg2_ms_direct"] = round(statistics.median(t_di), 3)
            row["reuse_speedup"] = round(statistics.median(t_di) / statistics.median(t_ex), 2)
            row["reuse_max_abs_err"] = err_ex
            row["approx_max_abs_err"] = err_ap
            row["reuse_equals_direct"] = bool(same)
            row["mean_unc"] = {p: round(statistics.mean(u for u in v if u is not None), 4)
                               for p, v in unc.items() if any(u is not None for u in v)}
            row["disconnected"] = {p: sum(u is None for u in v) for p, v in unc.items()
                                   if any(u is None for u in v)}
            grid.append(row)
            if (rho, l_loc) == (60, 25) or tiny:
                headline = row
    if headline:   # the same selection with a plain greedy (H = 1): cost of the beam
        pos = _snapshots(ids, headline["rho"], 1)[-1]
        g1 = _prefix_graph(full, ids[: pos + 1])
        c1, p1 = ids[pos - headline["rho"]: pos], ids[: pos - headline["rho"]]
        for hh in (1, 5):
            pol = get_policy("adaptslam", _Cfg(H=hh))
            t, _ = _best_ms(lambda pol=pol: pol.select_local(g1, ids[pos], c1, p1,
                                                             headline["l_loc"],
                                                             headline["l_f"]), 2 * repeats)
            headline[f"adaptslam_H{hh}_ms"] = round(t, 3)
            headline[f"adaptslam_H{hh}_cpu_ms"] = round(_best_ms.cpu_ms, 3)  # type: ignore
    gaps = _bruteforce_gaps(full, ids, quick, tiny)
    upload = _upload_bench(full, ids, repeats, tiny)
    gap1 = gaps["problem1"]["adaptslam"]["max"]
    gap3 = gaps["problem3"]["adaptslam"]["max"]
    if not grid:
        raise ValueError(f"{graph_file or 'graph'}: too few keyframes for every case")
    res: dict[str, Any] = {
        "source": source,
        "quick": quick,
        "machine": {"load_avg_1min_before": load_before, "load_avg_1min_after": _load(),
                    "openblas_single_thread": blas_1,
                    "timing": "wall ms = best of repeats (median over snapshots); cpu ms = "
                              "process CPU time, same protocol"},
        "reuse_speedup_cpu": headline.get("reuse_speedup_cpu"),
        "grid_headline_h": {k: v for k, v in headline.items() if k.startswith("adaptslam_H")},
        "cpu_ms_per_selection": headline.get("cpu_ms_per_selection", {}),
        "reuse_speedup": headline.get("reuse_speedup"),
        "reuse_max_abs_err": max(r["reuse_max_abs_err"] for r in grid),
        "approx_max_abs_err": max(r["approx_max_abs_err"] for r in grid),
        "adaptslam_over_bruteforce_unc_gap": gap1,
        "adaptslam_over_bruteforce_unc_gap_problem3": gap3,
        "adaptslam_over_bruteforce_unc_gap_note": "max over brute-force instances of "
        "(Unc_adaptslam − Unc_bf)/|Unc_bf|; headline = Problem 1 (K_loc and K_fixed jointly), "
        "_problem3 = K_loc only with k anchored",
        "ms_per_selection": headline.get("ms_per_selection", {}),
        "headline_case": {k: headline.get(k) for k in ("rho", "l_loc", "l_f")},
        "bruteforce_gaps": gaps,
        "upload": upload,
        "grid": grid,
        "targets": {
            "reuse_speedup_ge_10_wall": (headline.get("reuse_speedup") or 0) >= 10,
            "reuse_speedup_ge_10_cpu": (headline.get("reuse_speedup_cpu") or 0) >= 10,
            "reuse_identical_1e-9": max(r["reuse_max_abs_err"] for r in grid) <= 1e-9,
            "adaptslam_gap_le_2pct_problem1": gap1 is not None and gap1 <= 0.02,
            "adaptslam_gap_le_2pct_problem3": gap3 is not None and gap3 <= 0.02,
            "adaptslam_le_5ms_wall": headline.get("ms_per_selection", {}).get(
                "adaptslam", 1e9) <= 5.0,
            "adaptslam_le_5ms_cpu": headline.get("cpu_ms_per_selection", {}).get(
                "adaptslam", 1e9) <= 5.0,
        },
    }
    if not getattr(args, "json", False):
        print(format_table(res))
    return res


def _bruteforce_gaps(full: PoseGraph, ids: list[int], quick: bool, tiny: bool = False
                     ) -> dict[str, Any]:
    """Relative Unc gaps to brute force on small instances (Problem 3 and Problem 1)."""
    cases3 = [(12, 4), (16, 6), (20, 10)] if not quick else [(12, 4), (16, 6)]
    cases1 = [(10, 4, 3), (12, 5, 3)] if not quick else [(10, 4, 3)]
    if tiny:
        cases3, cases1 = [(8, 3)], [(8, 3, 2)]
    n_snap = 1 if tiny else 2 if quick else 3
    out: dict[str, Any] = {}
    names = [p for p in POLICY_MODULES if p not in ("bruteforce", "orbslam3")]
    for label, cases in (("problem3", cases3), ("problem1", cases1)):
        per: dict[str, list[float]] = {p: [] for p in names}
        discon: dict[str, int] = {p: 0 for p in names}
        for case in cases:
            rho, l_loc = case[0], case[1]
            l_f = case[2] if len(case) > 2 else 0
            if len(ids) < rho + 20:
                continue
            for pos in _snapshots(ids, rho + 8, n_snap):
                g = _prefix_graph(full, ids[: pos + 1])
                k, cands = ids[pos], ids[pos - rho: pos]
                pool = ids[max(0, pos - rho - 8): pos - rho] if label == "problem1" else []
                bf = get_policy("bruteforce", _Cfg()).select_local(g, k, cands, pool, l_loc,
                                                                   l_f)
                ref = bf.unc if label == "problem1" else _unc3(g, k, bf.local[1:])
                for p in names:
                    sel = get_policy(p, _Cfg()).select_local(g, k, cands, pool, l_loc, l_f)
                    u = sel.unc if label == "problem1" else _unc3(g, k, sel.local[1:])
                    gap = _gap(u, ref)
                    if gap is None:
                        discon[p] += 1
                    else:
                        per[p].append(gap)
        out[label] = {p: {"max": round(max(v), 6) if v else None,
                          "mean": round(statistics.mean(v), 6) if v else None,
                          "n": len(v), "disconnected": discon[p]} for p, v in per.items()}
        out[label]["cases"] = [list(c) for c in cases]
    return out


def _upload_bench(full: PoseGraph, ids: list[int], repeats: int, tiny: bool = False
                  ) -> dict[str, Any]:
    """Problem 2: ms per select_upload (ρ = 60) and global-Unc gap to brute force (ρ = 14)."""
    rng = np.random.default_rng(0)
    sizes = {kf: int(rng.lognormal(math.log(40_000), 0.3)) for kf in ids}
    out: dict[str, Any] = {"sizes": "lognormal, median 40 kB", "budget": "half the bytes"}
    pos = len(ids) - 1
    cases = (("timing", 20, 30), ("gap", 8, 10)) if tiny else (("timing", 60, 120),
                                                               ("gap", 14, 30))
    for label, rho, n_edge in cases:
        if len(ids) < rho + 4:
            continue
        g = _prefix_graph(full, ids[: pos + 1])
        cands, edge = ids[pos - rho + 1: pos + 1], ids[max(0, pos - rho - n_edge + 1):
                                                       pos - rho + 1]
        budget = 0.5 * sum(sizes[c] for c in cands)
        glob: dict[str, float | None] = {}
        ms: dict[str, float] = {}
        cpu_up: dict[str, float] = {}
        for name in POLICY_MODULES:
            if name == "bruteforce" and label == "timing":
                continue
            pol = get_policy(name, _Cfg())
            t, up = _best_ms(lambda pol=pol, g=g, c=cands, e=edge, b=budget:
                             pol.select_upload(g, c, e, sizes, b),
                             1 if name == "bruteforce" else repeats)
            ms[name] = round(t, 3)
            cpu_up[name] = round(_best_ms.cpu_ms, 3)  # type: ignore[attr-defined]
            try:
                glob[name] = uncertainty(g, [x for x in [*edge, *up] if x != edge[0]],
                                         [edge[0]])
            except DisconnectedError:
                glob[name] = None
        if label == "timing":
            out["rho"] = rho
            out["ms_per_selection"] = ms
            out["cpu_ms_per_selection"] = cpu_up
        else:
            ref = glob["bruteforce"]
            if ref is None:
                continue
            out["gap_rho"] = rho
            out["gap_vs_bruteforce"] = {p: (None if u is None else round(_gap(u, ref), 6))
                                        for p, u in glob.items() if p != "bruteforce"}
    return out


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4%}"


def format_table(res: dict[str, Any]) -> str:
    """Human-readable summary of a benchmark result."""
    pols = list(POLICY_MODULES)
    lines = ["selection benchmark (" + ("recorded graph" if "graph_file" in res["source"]
                                        else "generated run") + (", quick" if res["quick"]
                                                                 else "") + ")", ""]
    head = f"{'rho':>4} {'l_loc':>5} " + " ".join(f"{p[:10]:>10}" for p in pols)
    head += f" {'alg2 reuse':>10} {'direct':>8} {'speedup':>7} {'reuse err':>9} {'approx err':>10}"
    lines += ["ms per select_local (median over snapshots, best of repeats)", head]
    for r in res["grid"]:
        cells = " ".join(f"{r['ms_per_selection'].get(p, float('nan')):>10.2f}"
                         if p in r["ms_per_selection"] else f"{'refused':>10}" for p in pols)
        lines.append(f"{r['rho']:>4} {r['l_loc']:>5} {cells} {r['alg2_ms_reuse']:>10.2f} "
                     f"{r['alg2_ms_direct']:>8.2f} {r['reuse_speedup']:>7.1f} "
                     f"{r['reuse_max_abs_err']:>9.1e} {r['approx_max_abs_err']:>10.2e}")
    lines += ["", "CPU ms (process time, same protocol): adaptslam select_local | Alg. 2 reuse"
              " | Alg. 2 direct | speed-up | Alg. 2 batched direct (wall ms)"]
    for r in res["grid"]:
        lines.append(f"  rho={r['rho']:>3} l_loc={r['l_loc']:>2}: "
                     f"{r['cpu_ms_per_selection'].get('adaptslam', float('nan')):8.2f} | "
                     f"{r['alg2_cpu_ms_reuse']:8.2f} | {r['alg2_cpu_ms_direct']:8.2f} | "
                     f"{r['reuse_speedup_cpu']:5.1f}x | {r['alg2_cpu_ms_batched_direct']:8.2f} "
                     f"({r['alg2_ms_batched_direct']:.2f})")
    lines += ["", "mean Unc (scalar −log det L̃, lower is better) per case:"]
    for r in res["grid"]:
        u = ", ".join(f"{p}={v:.2f}" for p, v in r["mean_unc"].items())
        d = f"  disconnected: {r['disconnected']}" if r["disconnected"] else ""
        lines.append(f"  rho={r['rho']:>3} l_loc={r['l_loc']:>2}: {u}{d}")
    lines += ["", "Unc gap to brute force, (Unc − Unc_bf)/|Unc_bf| (max / mean over instances):"]
    for label in ("problem3", "problem1"):
        gp = res["bruteforce_gaps"][label]
        cells = ", ".join(f"{p}={v['max']}/{v['mean']}" + (f" ({v['disconnected']} disc.)"
                                                            if v["disconnected"] else "")
                          for p, v in gp.items() if p != "cases")
        lines.append(f"  {label} cases {gp['cases']}: {cells}")
    up = res["upload"]
    lines += ["", f"upload (Problem 2), rho={up.get('rho')}: wall ms "
              + ", ".join(f"{p}={v}" for p, v in up.get("ms_per_selection", {}).items()),
              "  cpu ms " + ", ".join(f"{p}={v}" for p, v in
                                      up.get("cpu_ms_per_selection", {}).items()),
              f"upload global-Unc gap to brute force (rho={up.get('gap_rho')}): "
              + ", ".join(f"{p}={v}" for p, v in up.get("gap_vs_bruteforce", {}).items())]
    t = res["targets"]
    hc = res["headline_case"]
    lines += ["", f"headline (rho={hc['rho']}, l_loc={hc['l_loc']}): "
              f"reuse speed-up {res['reuse_speedup']}x, "
              f"reuse max |err| {res['reuse_max_abs_err']:.1e}, approx max |err| "
              f"{res['approx_max_abs_err']:.2e}, AdaptSLAM gap to brute force: Problem 1 "
              f"{_pct(res['adaptslam_over_bruteforce_unc_gap'])}, Problem 3 "
              f"{_pct(res['adaptslam_over_bruteforce_unc_gap_problem3'])}; AdaptSLAM "
              f"{res['ms_per_selection'].get('adaptslam')} ms wall, "
              f"{res['cpu_ms_per_selection'].get('adaptslam')} ms CPU; reuse speed-up CPU "
              f"{res['reuse_speedup_cpu']}x",
              f"AdaptSLAM with H=1 (plain greedy) vs H=5 on one snapshot: "
              f"{res['grid_headline_h']}",
              f"machine: load avg {res['machine']['load_avg_1min_before']} → "
              f"{res['machine']['load_avg_1min_after']} (2 cores), OpenBLAS 1 thread: "
              f"{res['machine']['openblas_single_thread']}",
              "targets: " + ", ".join(f"{k}={'met' if v else 'NOT met'}" for k, v in t.items())]
    return "\n".join(lines)
