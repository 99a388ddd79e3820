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
  of every candidate, both in the SAME compiled beam (kernels.py: same enumeration, ranking
  and bookkeeping, only the gain evaluation differs), so the ratio measures the algorithm;
  reuse_max_abs_err = the largest |log det by reuse − log det by direct Cholesky| over every
  evaluated pair (compiled CHECK mode and the numpy path), and the paper's approximate
  (15)/(16) form's error. The numpy path (vectorised reuse, per-candidate direct, one batched
  direct call) is timed too, for reference. The numba kernels are compiled (or loaded from
  the on-disk cache) before any timing; that cost is reported under "jit";
- scaling at ρ = 60: compiled reuse vs direct for l_loc ∈ {10, 25, 40, 55}, and the cost of
  one candidate evaluation alone (Alg. 3's O(s³) vs O(m³)) at the largest free set;
- uncertainty gaps to brute force (bench_gaps.py): Problem 3 (K_loc with k anchored) and
  Problem 1 (K_loc and K_fixed jointly) on instances built like the grid's, distributions;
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

from slam.selection import kernels
from slam.selection.base import POLICY_MODULES, get_policy, local_component
from slam.selection.bench_gaps import bruteforce_gaps, prefix_graph, upload_bench
from slam.selection.bruteforce import TooManyCombinationsError
from slam.selection.graphgen import RunModel, graph_from_json_obj, grow_graph
from slam.selection.greedy import grow
from slam.selection.reuse import reduced_from_weights
from slam.uncertainty import PoseGraph

RHOS = (20, 60, 120)
L_LOCS = (10, 25)


class _Cfg:
    """Minimal SelectionConfig stand-in (slam must not depend on adaptslam at import)."""

    def __init__(self, **kw: Any) -> None:
        self.H, self.l_thr, self.reuse, self.seed = 5, 30, "exact", 0
        self.bruteforce_max_combinations = 2_000_000
        self.bruteforce_restrict = False       # timings of the full search (or "refused")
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


def _med(rows: list[dict[str, float]], key: str) -> float:
    return round(statistics.median(r[key] for r in rows), 3)


def _alg2_cell(W: np.ndarray, wa: np.ndarray, l_loc: int, repeats: int, quick: bool
               ) -> dict[str, float]:
    """Alg. 2 on one snapshot: wall/cpu ms of compiled reuse and direct (same beam), of the
    numpy reuse / per-candidate direct / batched direct, and the reuse-vs-direct errors."""
    out: dict[str, float] = {}
    runs = {"numpy_reuse": ("exact", "numpy", 2 * repeats),
            "numpy_direct": ("off", "numpy", 2 if quick else 3),
            "numpy_batched_direct": ("batched-direct", "numpy", 2 * repeats)}
    if kernels.AVAILABLE:
        runs = {"reuse": ("exact", "numba", 4 * repeats), "direct": ("off", "numba", 2 * repeats),
                **runs}
    lds = []
    for name, (mode, eng, reps) in runs.items():
        t, r = _best_ms(lambda mode=mode, eng=eng: grow(W, wa, 0, max_add=l_loc, mode=mode,
                                                       engine=eng), reps)
        out[f"ms_{name}"] = t
        out[f"cpu_ms_{name}"] = _best_ms.cpu_ms   # type: ignore[attr-defined]
        lds.append(r.logdet)
    out["logdet_spread"] = max(lds) - min(lds)
    chk = grow(W, wa, 0, max_add=l_loc, check=True, engine="numpy").stats
    out["err_numpy"] = chk["max_abs_err_exact"]
    out["err_approx"] = chk["max_abs_err_approx"]
    if kernels.AVAILABLE:
        out["err_compiled"] = grow(W, wa, 0, max_add=l_loc, check=True,
                                   engine="numba").stats["max_abs_err_exact"]
    return out


def _alg2_summary(rows: list[dict[str, float]]) -> dict[str, Any]:
    """Median over snapshots of _alg2_cell; speed-ups = ratios of the medians."""
    eng = "" if "ms_reuse" in rows[0] else "numpy_"
    out: dict[str, Any] = {"alg2_engine": "numba" if not eng else "numpy"}
    for key in ("reuse", "direct", "numpy_reuse", "numpy_direct", "numpy_batched_direct"):
        if f"ms_{key}" in rows[0]:
            out[f"alg2_ms_{key}"] = _med(rows, f"ms_{key}")
            out[f"alg2_cpu_ms_{key}"] = _med(rows, f"cpu_ms_{key}")
    if eng:
        out["alg2_ms_reuse"], out["alg2_cpu_ms_reuse"] = (out["alg2_ms_numpy_reuse"],
                                                          out["alg2_cpu_ms_numpy_reuse"])
        out["alg2_ms_direct"], out["alg2_cpu_ms_direct"] = (out["alg2_ms_numpy_direct"],
                                                            out["alg2_cpu_ms_numpy_direct"])
    for suf in ("", "cpu_"):
        out[f"reuse_speedup{'_cpu' if suf else ''}"] = round(
            out[f"alg2_{suf}ms_direct"] / out[f"alg2_{suf}ms_reuse"], 2)
        out[f"reuse_speedup_numpy{'_cpu' if suf else ''}"] = round(
            out[f"alg2_{suf}ms_numpy_direct"] / out[f"alg2_{suf}ms_numpy_reuse"], 2)
    errs = [r.get("err_compiled", 0.0) for r in rows] + [r["err_numpy"] for r in rows]
    out["reuse_max_abs_err"] = max(errs)
    out["reuse_max_abs_err_compiled"] = max(r.get("err_compiled", 0.0) for r in rows)
    out["reuse_max_abs_err_numpy"] = max(r["err_numpy"] for r in rows)
    out["approx_max_abs_err"] = max(r["err_approx"] for r in rows)
    out["reuse_equals_direct"] = max(r["logdet_spread"] for r in rows) <= 1e-9
    return out


def _scaling(full: PoseGraph, ids: list[int], repeats: int, quick: bool) -> dict[str, Any]:
    """Compiled reuse vs direct at ρ = 60 for growing l_loc, and the cost of one candidate
    evaluation alone at the largest free set (same candidates, both forms)."""
    rho = min(60, len(ids) - 12)
    pos = len(ids) - 1
    g = prefix_graph(full, ids[: pos + 1])
    comp = local_component(g, ids[pos], ids[pos - rho: pos])
    W, wa = g.weight_matrix(comp), g.weight_to_set(comp, [ids[pos]])
    out: dict[str, Any] = {"rho": rho, "n_candidates": len(comp), "alg2": []}
    if not kernels.AVAILABLE:
        return out
    for l_loc in (10, 25) if quick else (10, 25, 40, 55):
        if l_loc >= len(comp):
            continue
        te, _ = _best_ms(lambda n=l_loc: grow(W, wa, 0, max_add=n, engine="numba"),
                         4 * repeats)
        ce = _best_ms.cpu_ms   # type: ignore[attr-defined]
        td, _ = _best_ms(lambda n=l_loc: grow(W, wa, 0, max_add=n, mode="off",
                                              engine="numba"), 2 * repeats)
        cd = _best_ms.cpu_ms   # type: ignore[attr-defined]
        out["alg2"].append({"l_loc": l_loc, "ms_reuse": round(te, 3), "ms_direct": round(td, 3),
                            "speedup": round(td / te, 2), "speedup_cpu": round(cd / ce, 2)})
    m_free = min(55, len(comp) - 5) if not quick else min(25, len(comp) - 5)
    r = grow(W, wa, 0, max_add=m_free, H=1, engine="numba")
    F = np.asarray(r.chosen, dtype=np.int64)
    A = reduced_from_weights(W, wa, F)
    B, ld = np.linalg.inv(A), float(np.linalg.slogdet(A)[1])
    fs = set(F.tolist())
    cands = np.array([i for i in range(len(comp)) if i not in fs
                      and ((W[i, F] > 0).any() or wa[i] > 0)], dtype=np.int64)
    if cands.size:
        reps = 200 if quick else 1000
        per = {}
        for name, mode in (("reuse", kernels.MODE_REUSE), ("direct", kernels.MODE_DIRECT)):
            t, _ = _best_ms(lambda mode=mode: kernels.eval_pairs(W, wa, B, F, ld, cands, mode,
                                                                 reps), 3)
            per[name] = t * 1e3 / (reps * cands.size)          # µs per evaluation
        s_mean = float(np.mean([(W[c, F] > 0).sum() for c in cands]))
        out["per_evaluation"] = {"m_free": int(F.size), "n_candidates": int(cands.size),
                                 "mean_support_s": round(s_mean, 2),
                                 "us_reuse": round(per["reuse"], 4),
                                 "us_direct": round(per["direct"], 4),
                                 "speedup": round(per["direct"] / per["reuse"], 1)}
    return out


def run(args: Any) -> dict[str, Any]:
    """Run the benchmark; returns the result dict (prints a table unless args.json)."""
    blas_1 = single_thread_blas()
    t_jit = time.perf_counter()
    jit_s = kernels.warm_up()       # compile / load the kernels before anything is timed
    jit = {"numba_available": kernels.AVAILABLE, "warm_up_s": round(jit_s, 3),
           "wall_s_incl_import": round(time.perf_counter() - t_jit, 3), **kernels.cache_stats()}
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
        graphs = {pos: prefix_graph(full, ids[: pos + 1]) for pos in snaps}
        for l_loc in (10,) if tiny else L_LOCS:
            l_f = 9 if l_loc == 10 else 10
            row: dict[str, Any] = {"rho": rho, "l_loc": l_loc, "l_f": l_f}
            ms: dict[str, list[float]] = {p: [] for p in policies}
            cpu: dict[str, list[float]] = {p: [] for p in policies}
            unc: dict[str, list[float | None]] = {p: [] for p in policies}
            alg2: list[dict[str, float]] = []
            refused = False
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
                alg2.append(_alg2_cell(W, wa, l_loc, repeats, quick))
            row["ms_per_selection"] = {p: round(statistics.median(v), 3) for p, v in ms.items()
                                       if v}
            row["cpu_ms_per_selection"] = {p: round(statistics.median(v), 3)
                                           for p, v in cpu.items() if v}
            row["bruteforce"] = "ran" if ms["bruteforce"] else "refused (over 50000 combinations)"
            row.update(_alg2_summary(alg2))
            row["mean_unc"] = {p: round(statistics.mean(u for u in v if u is not None), 4)
                               for p, v in unc.items() if any(u is not None for u in v)}
            row["disconnected"] = {p: sum(u is None for u in v) for p, v in unc.items()
                                   if any(u is None for u in v)}
            grid.append(row)
            if (rho, l_loc) == (60, 25) or tiny:
                headline = row
    if headline:   # the same selection with a plain greedy (H = 1): cost of the beam
        pos = _snapshots(ids, headline["rho"], 1)[-1]
        g1 = prefix_graph(full, ids[: pos + 1])
        c1, p1 = ids[pos - headline["rho"]: pos], ids[: pos - headline["rho"]]
        for hh in (1, 5):
            pol = get_policy("adaptslam", _Cfg(H=hh))
            t, _ = _best_ms(lambda pol=pol: pol.select_local(g1, ids[pos], c1, p1,
                                                             headline["l_loc"],
                                                             headline["l_f"]), 2 * repeats)
            headline[f"adaptslam_H{hh}_ms"] = round(t, 3)
            headline[f"adaptslam_H{hh}_cpu_ms"] = round(_best_ms.cpu_ms, 3)  # type: ignore
    scaling = _scaling(full, ids, 1 if tiny else repeats, quick or tiny)
    gaps = bruteforce_gaps(full if graph_file else None, quick, tiny)
    upload = upload_bench(full, ids, repeats, _best_ms, tiny)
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
        "jit": jit,
        "reuse_speedup_cpu": headline.get("reuse_speedup_cpu"),
        "reuse_speedup_engine": headline.get("alg2_engine"),
        "reuse_speedup_numpy": headline.get("reuse_speedup_numpy"),
        "reuse_speedup_numpy_cpu": headline.get("reuse_speedup_numpy_cpu"),
        "reuse_scaling": scaling,
        "grid_headline_h": {k: v for k, v in headline.items() if k.startswith("adaptslam_H")},
        "cpu_ms_per_selection": headline.get("cpu_ms_per_selection", {}),
        "reuse_speedup": headline.get("reuse_speedup"),
        "reuse_max_abs_err": max(r["reuse_max_abs_err"] for r in grid),
        "approx_max_abs_err": max(r["approx_max_abs_err"] for r in grid),
        "adaptslam_over_bruteforce_unc_gap": gap1,
        "adaptslam_over_bruteforce_unc_gap_problem3": gap3,
        "adaptslam_over_bruteforce_unc_gap_mean": gaps["problem1"]["adaptslam"]["mean"],
        "adaptslam_over_bruteforce_unc_gap_problem3_mean": gaps["problem3"]["adaptslam"]["mean"],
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
    eng = res["grid"][0].get("alg2_engine", "numpy")
    lines += ["ms per select_local (median over snapshots, best of repeats); Alg. 2 reuse vs "
              f"direct in the {eng} engine", head]
    for r in res["grid"]:
        cells = " ".join(f"{r['ms_per_selection'].get(p, float('nan')):>10.2f}"
                         if p in r["ms_per_selection"] else f"{'refused':>10}" for p in pols)
        lines.append(f"{r['rho']:>4} {r['l_loc']:>5} {cells} {r['alg2_ms_reuse']:>10.3f} "
                     f"{r['alg2_ms_direct']:>8.3f} {r['reuse_speedup']:>7.2f} "
                     f"{r['reuse_max_abs_err']:>9.1e} {r['approx_max_abs_err']:>10.2e}")
    lines += ["", "CPU ms (process time): adaptslam select_local | Alg. 2 reuse | direct | "
              "speed-up || numpy path wall ms: reuse | per-candidate direct | batched direct "
              "(speed-up)"]
    for r in res["grid"]:
        lines.append(f"  rho={r['rho']:>3} l_loc={r['l_loc']:>2}: "
                     f"{r['cpu_ms_per_selection'].get('adaptslam', float('nan')):7.2f} | "
                     f"{r['alg2_cpu_ms_reuse']:7.3f} | {r['alg2_cpu_ms_direct']:7.3f} | "
                     f"{r['reuse_speedup_cpu']:5.2f}x || {r['alg2_ms_numpy_reuse']:7.2f} | "
                     f"{r['alg2_ms_numpy_direct']:7.2f} | {r['alg2_ms_numpy_batched_direct']:6.2f}"
                     f" ({r['reuse_speedup_numpy']:.1f}x)")
    sc = res["reuse_scaling"]
    if sc.get("alg2"):
        lines += ["", f"compiled Alg. 2 reuse vs direct, rho={sc['rho']} (one snapshot): "
                  + "; ".join(f"l_loc={a['l_loc']}: {a['ms_reuse']} vs {a['ms_direct']} ms = "
                              f"{a['speedup']}x (cpu {a['speedup_cpu']}x)" for a in sc["alg2"])]
    if sc.get("per_evaluation"):
        pe = sc["per_evaluation"]
        lines.append(f"one candidate evaluation at m={pe['m_free']} (mean support s="
                     f"{pe['mean_support_s']}): reuse {pe['us_reuse']} µs, direct "
                     f"{pe['us_direct']} µs = {pe['speedup']}x")
    j = res["jit"]
    lines.append(f"numba warm-up before timing: {j['warm_up_s']} s (cache hits "
                 f"{j['cache_hits']}, misses {j['cache_misses']}; available "
                 f"{j['numba_available']})")
    lines += ["", "mean Unc (scalar −log det L̃, lower is better) per case:"]
    for r in res["grid"]:
        u = ", ".join(f"{p}={v:.2f}" for p, v in r["mean_unc"].items())
        d = f"  disconnected: {r['disconnected']}" if r["disconnected"] else ""
        lines.append(f"  rho={r['rho']:>3} l_loc={r['l_loc']:>2}: {u}{d}")
    gp_all = res["bruteforce_gaps"]
    lines += ["", "Unc gap to brute force, (Unc − Unc_bf)/|Unc_bf|: mean / p90 / max, exact = "
              f"instances solved exactly ({gp_all['instances']}; {gp_all['seconds']} s)"]
    for label in ("problem3", "problem1"):
        gp = gp_all[label]
        lines.append(f"  {label} cases {gp['cases']} (refused over cap: "
                     f"{gp['refused_over_cap']}):")
        for p in ("adaptslam", "drop_oldest", "orbbuf", "random"):
            v = gp[p]
            lines.append(f"    {p:12s} n={v['n']:>3} mean={v['mean']} p90={v['p90']} "
                         f"max={v['max']} exact={v['exact']}/{v['n']} "
                         f"≤2%={v['within_2pct']}/{v['n']}"
                         + (f" disconnected={v['disconnected']}" if v["disconnected"] else ""))
        h = gp["adaptslam_hard_instances"]
        lines.append(f"    adaptslam on instances DropOldest does not solve: n={h['n']} "
                     f"mean={h['mean']} max={h['max']}")
        if label == "problem1":
            for key in ("adaptslam_problem4_greedy_loss", "adaptslam_decomposition_loss"):
                v = gp[key]
                lines.append(f"    {key}: mean={v['mean']} max={v['max']} "
                             f"exact={v['exact']}/{v['n']}")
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
