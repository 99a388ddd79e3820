"""`write_paper_report(store, out_dir)`: the paper-reproduction report from the results store.

For every sweep (fig2..fig6, table1): a table of our numbers per cell (mean, std, 95% CI over
trials, N complete / failed), the paper's claims beside ours with a verdict (rule in
experiments.claims), box plots per policy (evaluation.plots), which sequences were real images
and which renders on real trajectories, and the failed runs with their errors. Runs are found
by the spec the runner stored with them (extra_json "spec"), so partial sweeps report what
exists, with N. Nothing is tuned: the rows are what the runs produced.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from adaptslam.paths import atomic_write_text
from experiments import claims as cl
from experiments.report_rows import (
    GLOBAL_MAP_SWEEPS,
    KEEP_UP_MAX_DROPPED,
    KEEP_UP_SLOW_FACTOR,
    UNPINNED,
    canon,
    cell_of,
    claim_metric,
    claim_pairs,
    grid_cells,
    grid_specs,
    host_starved,
    load_rows,
    spec_field,
    sweep_metric,
    sweep_rows,
)
from experiments.sweeps import SWEEPS, Sweep

__all__ = ["load_rows", "sweep_rows", "write_paper_report"]


def _verdict_text(c: dict[str, Any]) -> str:
    """The verdict, with the cells judged when a section covers only part of the grid."""
    n, have = c.get("grid_cells"), c.get("cells", 0)
    if c["verdict"] == "insufficient data" and n and have < n:
        return f"insufficient data ({have} of {n} cells)"
    return str(c["verdict"])


def _pct(x: float, kind: str) -> str:
    if not np.isfinite(x):
        return "–"
    return f"{x:.2f}×" if kind == "ratio" else f"{100 * x:+.1f}%"


def _num(x: float, d: int = 4) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def sequence_kinds(names: Iterable[str]) -> dict[str, str]:
    """name → 'real images (...)' | 'render on the real trajectory ...' | 'not available: ...',
    by the copy `load_sequence` would pick (download, shared copy, then a render)."""
    from sequences import load_sequence
    from sequences.catalogue import CATALOGUE
    from sequences.loader import available

    out = {}
    for n in sorted(set(names)):
        try:
            if n in CATALOGUE:
                have = available(n)
                if not have:
                    out[n] = "not available here (neither downloaded nor rendered)"
                elif have[0] in ("download", "shared"):
                    out[n] = f"real images ({have[0]} copy)"
                else:
                    out[n] = f"render on the real trajectory + real IMU ({have[0][7:]})"
                continue
            seq = load_sequence(n)
            prof = (seq.meta.get("profile") or {}).get("name", "clean")
            out[n] = (f"render on the real trajectory + real IMU ({prof} images, "
                      "sequences.render.profile)" if seq.kind == "render"
                      else f"real images ({seq.kind})")
        except Exception as e:  # a report must not die on one missing sequence
            out[n] = f"not available here ({type(e).__name__}: {str(e)[:120]})"
    return out


def _mean_of(rows: list[dict[str, Any]], name: str, digits: int) -> str:
    """Mean of a per-run metric over the complete runs of a cell ('–' if none has it)."""
    v = [r["metrics"].get(name) for r in rows if r["status"] == "complete"]
    v = [x for x in v if x is not None]
    return f"{np.mean(v):.{digits}f}" if v else "–"


def _by_policy(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    g: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        g[r["spec"]["policy"]].append(r)
    return dict(g)


def _lm_errors(rows: list[dict[str, Any]]) -> str:
    """Local-mapping failures (e.g. BruteForce above its combination cap) summed over runs."""
    v = [r["metrics"].get("summary.local_mapping.errors") for r in rows]
    v = [x for x in v if x is not None]
    return str(int(sum(v))) if v else "–"


def _panel(sweep: Sweep, spec: dict[str, Any]) -> str:
    c = spec.get("constraint") or {}
    if sweep.figure == "fig3":
        return f"l_loc={spec.get('l_loc') or 'any'}"
    if c.get("kind") in ("bandwidth", "trace"):
        return str(c.get("value") or c.get("trace")).replace(".0", "") + (
            "Mbps" if c.get("kind") == "bandwidth" else "")
    return f"{spec['sequence']}-{'V' if spec['mode'] == 'stereo' else 'VI'}"


def _constraint_label(con: dict[str, Any]) -> str:
    """A run's upload constraint as the tables print it (trace name, Mbit/s, share, unlimited)."""
    return con.get("trace") or (f"{con['value']:g} Mbit/s" if con["kind"] == "bandwidth"
                                else (f"{con['value']:g} of KFs" if con["kind"] == "fraction"
                                      else "unlimited"))


def _section_header(sweep: Sweep, variant: tuple[Any, Any, str], metric: str,
                    fallback: bool) -> list[str]:
    """Title, what the runs were (edge path, frames, code revision) and the ATE the table uses."""
    max_frames, edge, rev = variant
    label = ("full sequences" if max_frames is None else f"first {max_frames} frames") + (
        ", unpinned code" if rev == UNPINNED else f", code {rev[:7]}") + (
        "" if edge == sweep.edge else f", edge {edge}")    # e.g. fig2's `--edge none` runs
    L = [f"## {sweep.title} — {label}", "",
         f"Sweep `{sweep.name}` ({sweep.role} policy; {sweep.notes}); "
         f"edge path: `{edge}`; " + ("full sequences" if max_frames is None else
                                     f"**first {max_frames} frames only (reduced run)**") + ".",
         ""]
    if rev == UNPINNED:
        L += ["**Unpinned code**: these runs were made from the live work tree while other "
              "areas were committing, before runs recorded their code revision; runs in one "
              "cell may come from different code. Their numbers are listed, **no claim is "
              "judged** on them.", ""]
    else:
        L += [f"Code revision of these runs: `{rev[:12]}"
              f"{'+dirty' if rev.endswith('+dirty') else ''}` (runs of other revisions are "
              "reported in their own sections).", ""]
    gmap = sweep.figure in GLOBAL_MAP_SWEEPS
    if gmap and not fallback:
        L += [f"ATE in this table and its claims: **{cl.METRIC_LABELS[metric]}**, as the "
              "paper's Fig. 4; `device ATE` is the device trajectory's, for comparison; `N failed` "
              "includes complete runs without a global-map ATE (< 3 keyframes on the edge).", ""]
    elif gmap:
        L += ["ATE in this table and its claims: **fallback to the "
              f"{cl.METRIC_LABELS[metric]}** — no run of this section recorded the edge's "
              "global-map ATE (runs made before global_map.txt was written, or without an "
              "edge). The paper's Fig. 4 reports the global map's ATE.", ""]
    return L


class _CellValues:
    """The per-cell ATEs a section's table collected, grouped for its plots."""

    def __init__(self) -> None:
        self.panels: dict[str, dict[str, list[float]]] = defaultdict(dict)  # panel → policy → ATEs
        self.by_constraint: dict[str, dict[str, list[float]]] = {}  # policy → constraint → ATEs
        self.constraints: list[str] = []                             # in the sweep's order


def _cell_table(sweep: Sweep, rows: list[dict[str, Any]], metric: str, what: str,
                extra: bool, starved: set[str]) -> tuple[list[str], _CellValues]:
    """One table row per (cell, policy) in the sweep's own order, and the values it shows.
    `extra`: add the device ATE and edge-map size (global-map sweeps). Runs in `starved`
    (host_starved) are counted apart and left out of every other column."""
    unit = "ms" if sweep.figure == "table1" else "m"
    cells: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(*cell_of(r["spec"], ()), r["spec"]["policy"])].append(r)
    head = f"| sequence | mode | l_loc | constraint | policy | N ok | N failed | mean " \
           f"{what + ' ' if what else ''}[{unit}] | std | 95% CI | tracked | KFs | uploaded " \
           f"| mean K_loc | LM errors | N behind (their mean) |"
    if extra:
        head += " device ATE [m] | KFs on edge |"
    L = [head, "|" + "---|" * (18 if extra else 16)]
    defined = sweep.expand(trials=1)
    order = {p: i for i, p in enumerate(dict.fromkeys(s.policy for s in defined))}
    # cells in the sweep's own order (e.g. unlimited, 160, 80, 40, 20 Mbit/s), not by text
    cell_order = {c: i for i, c in enumerate(dict.fromkeys(
        cell_of(s.spec_dict(), ()) for s in defined))}
    vals = _CellValues()
    d = 1 if unit == "ms" else 4
    for key in sorted(cells, key=lambda k: (cell_order.get(k[:-1], len(cell_order)), k[:-1],
                                            order.get(k[-1], 99))):
        behind = [r for r in cells[key] if r["run_id"] in starved]
        rs = [r for r in cells[key] if r["run_id"] not in starved]
        s = cells[key][0]["spec"]
        ok = [float(r["metrics"][metric]) for r in rs if r["status"] == "complete"
              and r["metrics"].get(metric) is not None]
        m, sd, lo, hi = cl.mean_std_ci(ok)
        cons = _constraint_label(s["constraint"])
        L.append(f"| {s['sequence']} | {s['mode']} | {s.get('l_loc') or '–'} | {cons} | "
                 f"{s['policy']} | {len(ok)} | {len(rs) - len(ok)} | {_num(m, d)} | "
                 f"{_num(sd, d)} | [{_num(lo, d)}, {_num(hi, d)}] | "
                 f"{_mean_of(rs, 'summary.tracked_ratio', 3)} | "
                 f"{_mean_of(rs, 'summary.keyframes', 0)} | "
                 f"{_mean_of(rs, 'summary.kf_uploaded_fraction', 2)} | "
                 f"{_mean_of(rs, 'summary.local_mapping.mean_local', 1)} | {_lm_errors(rs)} | "
                 f"{_behind_text(behind, metric, d)} |"
                 + (f" {_mean_of(rs, cl.DEVICE_ATE_METRIC, 4)} | "
                    f"{_mean_of(rs, 'global_map_keyframes', 0)} |" if extra else ""))
        if ok:
            vals.panels[_panel(sweep, s)][s["policy"]] = ok
            vals.by_constraint.setdefault(s["policy"], {})[cons] = ok
            if cons not in vals.constraints:
                vals.constraints.append(cons)
    return L, vals


def _behind_text(behind: list[dict[str, Any]], metric: str, digits: int) -> str:
    """'0', or the count of runs that fell behind the camera and the mean of their metric."""
    v = [float(r["metrics"][metric]) for r in behind if r["metrics"].get(metric) is not None]
    return f"{len(behind)} ({_num(float(np.mean(v)), digits)})" if v else str(len(behind))


def _keep_up_note(rows: list[dict[str, Any]], starved: set[str]) -> list[str]:
    """The section's count of runs whose host was too slow for 1× playback (keep-up rule)."""
    if not starved:
        return []
    done = sum(1 for r in rows if r["status"] == "complete")
    return [f"**Keep-up rule:** {len(starved)} of {done} complete runs dropped more than "
            f"{KEEP_UP_MAX_DROPPED:.0%} of the camera's frames while tracking more than "
            f"{KEEP_UP_SLOW_FACTOR:g}× slower per frame than the median of this section's runs "
            "on their sequence and mode: the host was too slow for 1× playback. They are "
            "counted in `N behind` with their mean, and left out of the means, plots and "
            "claims.", ""]


def _table1_notes(rows: list[dict[str, Any]]) -> list[str]:
    """Table I's split of the latency into selection / local BA, and the paper's numbers."""
    return ["", "Split per keyframe (mean over runs of the per-run mean, ms): policy — "
            "selection / local BA: " + ", ".join(
                f"{p} {_mean_of(rs_, 'summary.local_map_selection_ms', 2)} / "
                f"{_mean_of(rs_, 'summary.local_ba_ms', 1)}"
                for p, rs_ in _by_policy(rows).items()) + ".",
            "", "Paper, Table I (ms): " + ", ".join(
                f"{p} {m:.1f}±{s:.1f}" for p, (m, s) in cl.TABLE1_PAPER_MS.items()) + "."]


def _section_plots(sweep: Sweep, variant: tuple[Any, Any, str], vals: _CellValues, what: str,
                   out_dir: Path, img_rel: str) -> list[str]:
    """Box plots per panel (+ ATE against the constraint for Figs. 5 and 6); their links."""
    from evaluation import plots

    max_frames, edge, rev = variant
    panels = vals.panels
    if sweep.figure == "fig3" and "l_loc=any" in panels:   # orbslam3: the same in every panel
        ref = panels.pop("l_loc=any")
        for g in panels.values():
            g.update(ref)
        panels = panels or {"l_loc=any": ref}
    files = []
    tag = ("" if max_frames is None else f"_mf{max_frames}") + f"_{rev[:7]}" + (
        "" if edge == sweep.edge else f"_edge-{edge}")    # variants never share a plot file
    for panel, groups in sorted(panels.items()):
        name = f"{sweep.name}{tag}_{panel}.png".replace("/", "_").replace(" ", "")
        if sweep.figure == "table1":
            rowsd = {p: (float(np.mean(v)), float(np.std(v))) for p, v in groups.items()}
            plots.plot_latency_by_policy(out_dir / img_rel / name, rowsd,
                                         f"{sweep.name} {panel}: local map latency")
        else:
            plots.plot_ate_by_policy(out_dir / img_rel / name, groups,
                                     f"{sweep.name} {panel}: RMS {what or 'ATE'} over trials")
        files.append(f"{img_rel}/{name}")
    if sweep.figure in ("fig5", "fig6") and len(vals.constraints) > 1:
        name = f"{sweep.name}{tag}_ate_vs_{'trace' if sweep.figure == 'fig6' else 'bandwidth'}.png"
        plots.plot_ate_vs_constraint(
            out_dir / img_rel / name, vals.by_constraint, vals.constraints,
            f"{sweep.name}: RMS {what or 'ATE'} (mean line, trials as dots)",
            "4G trace" if sweep.figure == "fig6" else "link capacity (SLAM share "
            f"{sweep.share:g})")
        files.insert(0, f"{img_rel}/{name}")
    return [""] + [f"![{f}]({f})" for f in files] if files else []


def _claims_table(sweep: Sweep, variant: tuple[Any, Any, str], rows: list[dict[str, Any]]
                  ) -> tuple[list[str], list[dict[str, Any]]]:
    """The paper's claims on this section's runs, with verdicts (none on part of the grid)."""
    max_frames, edge, rev = variant
    L = ["", "### Claims", "", "| claim | paper | ours | 95% CI | cells | min N | verdict |",
         "|---|---|---|---|---|---|---|"]
    results = []
    grid = grid_specs(sweep, rows)
    for c in (c for c in cl.CLAIMS if c.sweep == sweep.figure):
        # a breakdown is shown where the figure's grid spans several values of its field
        # (Fig. 2's modes), so a section missing one mode says so instead of hiding it
        if c.breakdown_of and len({spec_field(s, c.breakdown_of) for s in grid}) < 2:
            continue
        n_grid = grid_cells(c, grid)
        if n_grid == 0 and sweep.name != sweep.figure:
            continue        # an ablation without the claim's cells (fig4-vi-noise: no V)
        cm = claim_metric(c, rows)
        est = cl.estimate(c.kind, claim_pairs(c, rows, cm))
        v = cl.verdict(c.kind, c.paper, est) if rev != UNPINNED else "not judged (unpinned code)"
        have = 0 if est is None else est.cells
        if have < n_grid and rev != UNPINNED:       # part of the figure: no verdict on it
            v = "insufficient data"
        results.append({"sweep": sweep.name, "claim": c.text, "paper": c.paper, "verdict": v,
                        "ours": None if est is None else est.value,
                        "ci": None if est is None else (est.lo, est.hi),
                        "cells": have, "grid_cells": n_grid,
                        "min_trials": 0 if est is None else est.min_trials,
                        "max_frames": max_frames, "code_rev": rev, "metric": cm,
                        "edge": None if edge == sweep.edge else edge})
        text = c.text if cm == c.metric else f"{c.text} (judged on {cm}: fallback)"
        shown = _verdict_text(results[-1])
        if est is None:
            L.append(f"| {text} | {_pct(c.paper, c.kind)} | – | – | 0 of {n_grid} | 0 | "
                     f"{shown} |")
        else:
            L.append(f"| {text} | {_pct(c.paper, c.kind)} | {_pct(est.value, c.kind)} | "
                     f"[{_pct(est.lo, c.kind)}, {_pct(est.hi, c.kind)}] | {est.cells} of "
                     f"{n_grid} | {est.min_trials} | **{shown}** |")
    return L, results


def _failures_and_timing(rows: list[dict[str, Any]]) -> list[str]:
    """The failed runs with their errors (first 15) and the wall / CPU time per run [s]."""
    L: list[str] = []
    failed = [r for r in rows if r["status"] != "complete"]
    if failed:
        L += ["", f"### Failed runs ({len(failed)})", ""]
        for r in failed[:15]:
            s = r["spec"]
            L.append(f"- `{r['run_id']}` {s['sequence']} {s['mode']} {s['policy']} seed "
                     f"{s['seed']}: {str(r['error'] or 'no error recorded')[:300]}")
        if len(failed) > 15:
            L.append(f"- … and {len(failed) - 15} more")
    secs = [float(r["seconds"]) for r in rows if r.get("seconds") and r["status"] == "complete"]
    cpu = [float(r["metrics"]["run_cpu_s"]) for r in rows if r["status"] == "complete"
           and r["metrics"].get("run_cpu_s") is not None]
    if secs:
        L += ["", f"Wall time per complete run: mean {np.mean(secs):.0f} s, max "
              f"{np.max(secs):.0f} s over {len(secs)} runs" + (
                  f"; CPU time (device process) mean {np.mean(cpu):.0f} s over {len(cpu)} runs"
                  if cpu else "") + "."]
    return L


def _sweep_section(sweep: Sweep, variant: tuple[Any, Any, str], rows: list[dict[str, Any]],
                   out_dir: Path, img_rel: str) -> tuple[list[str], list[dict[str, Any]]]:
    """One report section: the runs of `sweep` at one variant (max_frames, edge, code rev)."""
    starved = host_starved(rows)
    kept = [r for r in rows if r["run_id"] not in starved]
    metric, fallback = sweep_metric(sweep, kept)
    what = ("global-map ATE" if metric == cl.GLOBAL_MAP_METRIC else
            "device ATE (fallback)" if fallback else "")
    table, vals = _cell_table(sweep, rows, metric, what,
                              extra=sweep.figure in GLOBAL_MAP_SWEEPS and not fallback,
                              starved=starved)
    L = [*_section_header(sweep, variant, metric, fallback), *_keep_up_note(rows, starved),
         *table]
    if sweep.figure == "table1":
        L += _table1_notes(kept)
    L += _section_plots(sweep, variant, vals, what, out_dir, img_rel)
    L += _audit_section(rows)
    claims, results = _claims_table(sweep, variant, kept)
    L += claims + _failures_and_timing(rows)
    return [*L, ""], results


def _audit_section(rows: list[dict[str, Any]]) -> list[str]:
    """Per complete run with an edge: the loop audit (experiments.loop_audit.run_row) stored
    with the run (`adaptslam results export` stores it, so it travels in the archive), else
    computed from its device folder when that is on this machine: what reached the edge, how
    it covers the run, loops."""
    from experiments.loop_audit import folder_audit, markdown_table

    edged = [r for r in rows if r["status"] == "complete" and r["spec"].get("edge") != "none"]
    if not edged:
        return []
    gts: dict[str, Any] = {}
    audited, errors, absent = [], 0, 0
    for r in sorted(edged, key=lambda r: (canon(r["spec"]["constraint"]),
                                          r["spec"]["policy"], r["spec"]["seed"])):
        s, a = r["spec"], r.get("loop_audit")
        if a is None:
            try:
                a = folder_audit(r.get("source_dir"), s["sequence"], gts)
            except (ValueError, OSError, KeyError):
                errors += 1
                continue
            if a is None:
                absent += 1
                continue
        a = {**a, "run": f"`{r['run_id']}` seed {s['seed']}"}
        if a.get("upload_policy") is None:       # code whose summary did not record it
            a["upload_policy"] = f"{s.get('upload_policy')}*"
        audited.append(a)
    if not audited:
        return []
    return ["", "<details><summary>Edge map per run (`adaptslam loop-audit --markdown`: acked "
            "= keyframes the edge stored; span = edge keyframes' times; frames > 5 s = device "
            f"frames more than 5 s from every edge keyframe; {len(audited)} runs"
            + (f", {errors} not auditable" if errors else "")
            + (f", {absent} without a stored audit or run folder here" if absent else "")
            + ")</summary>", "",
            markdown_table(audited), "", "\\* upload policy from the run's spec: the run's "
            "summary does not record it.", "", "</details>"]


def write_paper_report(store: Any, out_dir: Path, sweeps: Iterable[str] | None = None,
                       img_rel: str = "img", title: str = "Paper reproduction: AdaptSLAM "
                       "(INFOCOM 2023) on this testbed", filename: str = "REPORT.md",
                       preamble: str = "") -> dict[str, Any]:
    """Write out_dir/filename (+ out_dir/img_rel/*.png). `store` is an
    evaluation.store.ResultsStore or a path to one; `preamble` (Markdown) goes after the
    title. Returns {report, claims, runs}."""
    from evaluation.store import ResultsStore

    own = not hasattr(store, "runs")
    st = ResultsStore(store) if own else store
    try:
        rows = load_rows(st)
    finally:
        if own:
            st.close()
    out_dir = Path(out_dir)
    (out_dir / img_rel).mkdir(parents=True, exist_ok=True)
    L = [f"# {title}", "", "Generated by `adaptslam paper-report` from the results store; every "
         "number below is a measured run (N = trials that completed). Relative reductions are "
         "1 − mean(ATE AdaptSLAM)/mean(ATE baseline) per cell, averaged over cells as the paper "
         "does. Verdict rule: " + cl.VERDICT_RULE + f" Keep-up rule: a run whose paced device "
         f"dropped more than {KEEP_UP_MAX_DROPPED:.0%} of the camera's frames while tracking "
         f"more than {KEEP_UP_SLOW_FACTOR:g}× slower than its section's median on that "
         "sequence and mode (the host was too slow for 1× playback) is listed in its cell's "
         "`N behind` and left out of means, plots and claims.", ""]
    if preamble:
        L[2:2] = [preamble.strip(), ""]
    all_claims: list[dict[str, Any]] = []
    body: list[str] = []
    used_seqs: set[str] = set()
    for name in sweeps or SWEEPS:
        sweep = SWEEPS[name]
        variants = sweep_rows(sweep, rows)
        if not variants:
            body += [f"## {sweep.title}", "", f"Sweep `{name}`: **not run** (no runs in the "
                     "store).", ""]
            all_claims += [{"sweep": name, "claim": c.text, "paper": c.paper,
                            "verdict": "insufficient data", "ours": None, "ci": None,
                            "cells": 0, "min_trials": 0, "max_frames": None}
                           for c in cl.CLAIMS
                           if c.sweep == sweep.figure and not c.breakdown_of]
            continue
        for variant in sorted(variants, key=lambda v: (v[0] is not None, v[0] or 0, str(v[1]),
                                                       v[2])):
            rs = variants[variant]
            used_seqs |= {r["spec"]["sequence"] for r in rs}
            sec, res = _sweep_section(sweep, variant, rs, out_dir, img_rel)
            body += sec
            all_claims += res
    L += ["## Summary of claims", "", "| sweep | claim | paper | ours | verdict |",
          "|---|---|---|---|---|"]
    for c in all_claims:
        kind = next(x.kind for x in cl.CLAIMS if x.text == c["claim"])
        ours = "–" if c["ours"] is None else _pct(c["ours"], kind)
        mf = ("" if c["max_frames"] is None else f" (first {c['max_frames']} frames)") + (
            f" @{c['code_rev'][:7]}" if c.get("code_rev") else "") + (
            f" edge {c['edge']}" if c.get("edge") else "")
        on = {cl.GLOBAL_MAP_METRIC: " [global-map ATE]"}.get(c.get("metric") or "", "")
        if c.get("metric") and c["metric"] == next(
                (x.fallback for x in cl.CLAIMS if x.text == c["claim"]), None):
            on = " [device ATE: fallback]"
        L.append(f"| {c['sweep']}{mf} | {c['claim']}{on} | {_pct(c['paper'], kind)} | {ours} | "
                 f"{_verdict_text(c)} |")
    L += ["", "## Sequences used", ""]
    L += [f"- {n}: {k}" for n, k in sequence_kinds(used_seqs).items()] or ["- none yet"]
    L += ["", *body]
    path = out_dir / filename
    atomic_write_text(path, "\n".join(L) + "\n")
    return {"report": str(path), "claims": all_claims, "runs": len(rows)}
