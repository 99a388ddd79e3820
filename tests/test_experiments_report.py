"""Paper report from store rows with known values: statistics, verdict rule, files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation.store import ResultsStore
from experiments import claims as cl
from experiments.paper_report import write_paper_report
from experiments.runner import store_meta
from experiments.sweeps import get_sweep

ATE = {"adaptslam": 0.30, "random": 1.00, "drop_oldest": 0.10, "orbbuf": 0.35}


def _fill(db: Path, jitter: float = 0.0) -> None:
    specs = get_sweep("fig2").expand(trials=3, policies=tuple(ATE))   # the whole grid
    rng = np.random.default_rng(1)
    with ResultsStore(db) as st:
        for s in specs:
            rid = st.add_run({**store_meta(s), "status": "complete", "seconds": 12.0,
                              "code_rev": "abc1234"})
            v = ATE[s.policy] * (1 + jitter * rng.standard_normal())
            st.add_metrics(rid, {"ate_rmse": (v, "m"), "local_map_latency_ms": (
                {"adaptslam": 160.0, "drop_oldest": 140.0}.get(s.policy, 130.0), "ms")})
        bad = specs[-1]
        st.add_run({**store_meta(bad), "status": "incomplete", "error": "tracking lost",
                    "code_rev": "abc1234"})
        # the same cell run by other code: reported apart, never pooled
        other = next(s for s in specs if s.policy == "random" and s.mode == "stereo")
        rid = st.add_run({**store_meta(other), "run_id": "other-code", "code_rev": "fff9999"})
        st.add_metrics(rid, {"ate_rmse": (5.0, "m")})


def test_verdicts_follow_the_stated_rule(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    _fill(db)
    res = write_paper_report(db, tmp_path / "paper", sweeps=["fig2", "fig5"])
    by = {c["claim"]: c for c in res["claims"] if c.get("code_rev") == "abc1234"}
    r = by["Fig. 2: AdaptSLAM vs Random, RMS ATE, avg over sequences (V+VI)"]
    assert r["ours"] == pytest.approx(0.70) and r["verdict"] == "reproduced"
    assert r["cells"] == r["grid_cells"] == 10 and r["min_trials"] == 3
    d = by["Fig. 2: AdaptSLAM vs DropOldest"]
    assert d["ours"] == pytest.approx(1 - 0.3 / 0.1) and d["verdict"] == "not reproduced"
    o = by["Fig. 2: AdaptSLAM vs ORBBuf"]          # +14% vs paper 42% ± 50% = [21%, 63%]
    assert o["ours"] == pytest.approx(1 - 0.30 / 0.35) and o["verdict"] == "direction only"
    assert all(c["verdict"] == "insufficient data" for c in res["claims"]
               if c["sweep"] == "fig5" or c.get("code_rev") == "fff9999")
    md = Path(res["report"]).read_text()
    assert "| V101 | stereo | 10 | unlimited | adaptslam | 3 | 0 | 0.3000 | 0.0000 |" in md, md
    assert "| tracked | KFs | uploaded | mean K_loc | LM errors |" in md
    assert "tracking lost" in md and "not run" in md
    assert "V101: not available here" in md or "V101: real" in md or "V101: render" in md
    pngs = sorted(p.name for p in (tmp_path / "paper" / "img").iterdir())
    assert pngs == sorted([*(f"fig2_abc1234_{q}-{m}.png" for q in get_sweep("fig2").sequences
                             for m in ("V", "VI")), "fig2_fff9999_V101-V.png"])
    assert "Code revision of these runs: `fff9999`" in md


def test_ci_from_noisy_trials_contains_the_truth(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    _fill(db, jitter=0.05)
    res = write_paper_report(db, tmp_path / "p", sweeps=["fig2"])
    r = next(c for c in res["claims"] if "Random" in c["claim"] and c["code_rev"] == "abc1234")
    lo, hi = r["ci"]
    assert lo < r["ours"] < hi and lo < 0.70 < hi


def test_verdict_edges() -> None:
    e = cl.Estimate(0.30, 0.25, 0.35, 3, 10)
    assert cl.verdict("reduction", 0.42, e) == "reproduced"        # 0.35 ≥ 0.21
    assert cl.verdict("reduction", 0.78, e) == "direction only"    # 0.35 < 0.39
    assert cl.verdict("reduction", -0.2, e) == "not reproduced"
    assert cl.verdict("reduction", 0.3, cl.Estimate(0.3, 0.2, 0.4, 1, 1)) == "insufficient data"
    assert cl.verdict("ratio", 3.4, cl.Estimate(2.0, 1.8, 2.2, 1, 5)) == "reproduced"  # ≥1.7
    assert cl.verdict("ratio", 3.4, cl.Estimate(0.9, 0.8, 1.0, 1, 5)) == "not reproduced"
    m, s, lo, hi = cl.mean_std_ci([1.0, 2.0, 3.0])
    assert hi == pytest.approx(4 - lo)
    assert (m, s) == (2.0, 1.0) and lo == pytest.approx(2 - 4.302653 / np.sqrt(3), rel=1e-5)
    assert cl.estimate("ratio", [([2.0, 2.0], [1.0, 1.0])]).value == pytest.approx(2.0)
    assert cl.estimate("reduction", []) is None


def test_overlapping_the_band_is_not_enough_without_significance() -> None:
    # the CI reaches the paper's 70 % but also 0: not evidence for the claim
    assert cl.verdict("reduction", 0.7, cl.Estimate(0.13, -2.9, 0.54, 2, 3)) == "inconclusive"
    assert cl.verdict("reduction", 0.7, cl.Estimate(0.5, 0.1, 0.8, 2, 3)) == "reproduced"


def test_direction_needs_a_significant_effect() -> None:
    assert cl.verdict("ratio", 3.4, cl.Estimate(1.09, 0.82, 1.42, 1, 2)) == "not reproduced"
    assert cl.verdict("ratio", 3.4, cl.Estimate(1.2, 1.1, 1.3, 1, 5)) == "direction only"
    assert cl.verdict("reduction", 0.7, cl.Estimate(0.1, -0.05, 0.2, 2, 3)) == "not reproduced"


def _fill_fig4(db: Path, global_map: bool) -> None:
    """fig4 V101 stereo runs: device ATE equal for both policies, global-map ATE halved."""
    specs = get_sweep("fig4").expand(trials=2, sequences=("V101",),
                                     policies=("adaptslam", "orbbuf"))
    with ResultsStore(db) as st:
        for s in specs:
            if s.mode != "stereo":
                continue
            rid = st.add_run({**store_meta(s), "status": "complete", "code_rev": "abc1234"})
            mets = {"ate_rmse": (0.30, "m")}
            if global_map:
                mets.update(global_map_ate_rmse=(
                    {"adaptslam": 0.20, "orbbuf": 0.40}[s.policy], "m"),
                    global_map_keyframes=(40.0, "keyframes"))
            st.add_metrics(rid, mets)


@pytest.mark.parametrize("global_map", [True, False])
def test_fig4_is_judged_on_the_global_map_ate(tmp_path: Path, global_map: bool) -> None:
    db = tmp_path / "r.sqlite"
    _fill_fig4(db, global_map)
    res = write_paper_report(db, tmp_path / "p", sweeps=["fig4"])
    c = next(c for c in res["claims"] if c["claim"].startswith("Fig. 4a")
             and c.get("code_rev") == "abc1234")
    md = Path(res["report"]).read_text()
    if global_map:
        assert c["metric"] == "global_map_ate_rmse" and c["ours"] == pytest.approx(0.5)
        assert "ATE in this table and its claims: **RMS ATE of the edge's global map" in md
        assert "| mean global-map ATE [m] |" in md and "| device ATE [m] | KFs on edge |" in md
        assert "| adaptslam | 2 | 0 | 0.2000 | 0.0000 |" in md
        assert "[global-map ATE]" in md
    else:
        assert c["metric"] == "ate_rmse" and c["ours"] == pytest.approx(0.0)
        assert "**fallback to the RMS ATE of the device trajectory" in md
        assert "| mean device ATE (fallback) [m] |" in md
        assert "(judged on ate_rmse: fallback)" in md and "[device ATE: fallback]" in md


def test_ablation_runs_are_not_pooled_into_the_figure(tmp_path: Path) -> None:
    """fig5-horizon's cells are fig5's plus one config override: each sweep's section holds
    only its own runs (before, the ablation's runs were listed under fig5 and vice versa)."""
    from experiments.paper_report import load_rows, sweep_rows

    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for name, v in (("fig5", 0.2), ("fig5-horizon", 0.05)):
            s = get_sweep(name).expand(trials=1, policies=("adaptslam",),
                                       constraints=("80",))[0]
            rid = st.add_run({**store_meta(s, name), "status": "complete", "code_rev": "a1"})
            st.add_metrics(rid, {"ate_rmse": (v, "m")})
    with ResultsStore(db) as st:
        rows = load_rows(st)
    for name, v in (("fig5", 0.2), ("fig5-horizon", 0.05)):
        got = [r for rs in sweep_rows(get_sweep(name), rows).values() for r in rs]
        assert [r["metrics"]["ate_rmse"] for r in got] == [v], name


def test_degraded_render_runs_stay_in_their_own_sweep(tmp_path: Path) -> None:
    """fig2-degraded's cells are fig2's (and table1's) on a render folder outside the paper's
    names: they are not pooled into fig2 or table1 as a stand-in sequence (euroc-micro is)."""
    from experiments.paper_report import load_rows, sweep_rows

    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for name, seq, v in (("fig2", "V102", 0.02), ("fig2-degraded", "V102-0-degraded", 0.3),
                             ("fig2", "euroc-micro", 0.01)):
            s = get_sweep(name).expand(trials=1, policies=("adaptslam",), sequences=(seq,),
                                       modes=("V",))[0]
            rid = st.add_run({**store_meta(s, name), "status": "complete", "code_rev": "a1"})
            st.add_metrics(rid, {"ate_rmse": (v, "m")})
    with ResultsStore(db) as st:
        rows = load_rows(st)
    for name, want in (("fig2", [0.02, 0.01]), ("table1", [0.02, 0.01]),
                       ("fig2-degraded", [0.3, 0.01])):     # a stand-in fits any sweep
        got = [r for rs in sweep_rows(get_sweep(name), rows).values() for r in rs]
        assert sorted(r["metrics"]["ate_rmse"] for r in got) == sorted(want), name


def test_edge_runs_get_a_per_run_audit_table(tmp_path: Path) -> None:
    """A fig6 run whose device folder holds an edge map: the section lists it with its
    coverage (the edge map stops half way) and the upload policy the run recorded."""
    import json

    from evaluation.ate import as_pose_arrays
    from sequences import load_groundtruth

    gt = as_pose_arrays(load_groundtruth("V102"))     # the shared csv: no render needed
    dev = tmp_path / "run" / "device"
    dev.mkdir(parents=True)

    def tum(path: Path, idx: np.ndarray) -> None:
        path.write_text("".join(
            f"{gt.t_s[i]:.9f} {gt.p[i, 0]} {gt.p[i, 1]} {gt.p[i, 2]} {gt.q_wxyz[i, 1]} "
            f"{gt.q_wxyz[i, 2]} {gt.q_wxyz[i, 3]} {gt.q_wxyz[i, 0]}\n" for i in idx))

    n = gt.t_s.size
    tum(dev / "trajectory.txt", np.arange(0, n, 10))
    tum(dev / "global_map.txt", np.arange(0, n // 2, 100))
    (dev / "summary.json").write_text(json.dumps({
        "policy": "orbbuf", "upload_policy": "orbbuf", "link": {"up_trace": "foot1"},
        "keyframes": 200, "dropped": 3, "ate": {"rmse_m": 0.2},
        "edge_link": {"uploaded": 20, "resent": 0},
        "global_map": {"loop_t_s": [], "ate": {"rmse_m": 0.05}}}))
    s = get_sweep("fig6").expand(trials=1, policies=("orbbuf",), constraints=("foot1",))[0]
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        rid = st.add_run({**store_meta(s), "status": "complete", "code_rev": "a1",
                          "source_dir": str(dev)})
        st.add_metrics(rid, {"ate_rmse": (0.2, "m")})
    md = Path(write_paper_report(db, tmp_path / "p", sweeps=["fig6"])["report"]).read_text()
    assert "Edge map per run" in md and "1 runs)" in md
    row = next(ln for ln in md.splitlines() if ln.startswith(f"| `{rid}` seed 0 |"))
    assert "| foot1 | orbbuf (orbbuf) | 0.200 | 0.050 | 3 | 200 | 20 (10 %) | 0 | 0–" in row
    far = float(row.split("|")[11].strip().rstrip(" %"))
    assert 40 <= far <= 50, row                  # the second half is far from the edge map


def test_an_ablation_is_judged_on_its_figures_claims(tmp_path: Path) -> None:
    """fig6-paced ablates fig6: its section carries fig6's three claims, judged on its own
    runs (AdaptSLAM 0.05 m vs 0.1 m for every baseline → 50 % in every claim), and the
    ATE-vs-trace plot; the figure's own section stays 'not run'."""
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for s in get_sweep("fig6-paced").expand(trials=2):
            rid = st.add_run({**store_meta(s, "fig6-paced"), "status": "complete",
                              "code_rev": "a1b2c3d"})
            v = 0.05 if s.policy == "adaptslam" else 0.1
            st.add_metrics(rid, {"ate_rmse": (v * (1 + 0.01 * s.seed), "m")})
    res = write_paper_report(db, tmp_path / "p", sweeps=["fig6", "fig6-paced"])
    mine = [c for c in res["claims"] if c["sweep"] == "fig6-paced"]
    assert len(mine) == 3 and all(abs(c["ours"] - 0.5) < 0.01 for c in mine), mine
    assert all(c["verdict"] == "insufficient data" for c in res["claims"] if c["sweep"] == "fig6")
    md = Path(res["report"]).read_text()
    assert "fig6-paced_a1b2c3d_ate_vs_trace.png" in md


def test_fig2_per_mode_breakdown_and_partial_grids(tmp_path: Path) -> None:
    """With V at 3 trials and VI at 1, the V+VI claim is 'insufficient data'; the V-only
    breakdown is judged on the V cells, the VI one is insufficient. A section without VI
    covers half of Fig. 2's grid: no verdict on the V+VI claim ('5 of 10 cells'), the V
    breakdown is judged. A section holding only Fig. 3's V102 l_loc=10 runs (fig2's V102 V
    cell) is '1 of 10 cells', however many trials it has."""
    ate = {("stereo", "adaptslam"): 0.30, ("stereo", "random"): 1.00,
           ("stereo-inertial", "adaptslam"): 0.5, ("stereo-inertial", "random"): 0.6}
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for s in get_sweep("fig2").expand(trials=3, policies=("adaptslam", "random")):
            if s.mode == "stereo-inertial" and s.seed > 0:
                continue
            for rev in ("both", *(("vonly",) if s.mode == "stereo" else ())):
                rid = st.add_run({**store_meta(s), "run_id": f"{s.key}-{rev}",
                                  "status": "complete", "code_rev": rev})
                st.add_metrics(rid, {"ate_rmse": (ate[(s.mode, s.policy)], "m")})
        for s in get_sweep("fig3").expand(trials=3, policies=("adaptslam", "random")):
            if s.l_loc == 10:
                rid = st.add_run({**store_meta(s, "fig3"), "status": "complete",
                                  "code_rev": "fig3only"})
                st.add_metrics(rid, {"ate_rmse": (ate[(s.mode, s.policy)], "m")})
    res = write_paper_report(db, tmp_path / "paper", sweeps=["fig2"])
    both, vonly, f3 = ({c["claim"]: c for c in res["claims"] if c["code_rev"] == rev}
                       for rev in ("both", "vonly", "fig3only"))
    main = "Fig. 2: AdaptSLAM vs Random, RMS ATE, avg over sequences (V+VI)"
    v_cells = "Fig. 2, V cells only: AdaptSLAM vs Random (paper: its V+VI average)"
    vi_cells = "Fig. 2, VI cells only: AdaptSLAM vs Random (paper: its V+VI average)"
    assert both[main]["verdict"] == "insufficient data" and both[main]["cells"] == 10
    assert both[v_cells]["ours"] == pytest.approx(0.70) and both[v_cells]["cells"] == 5
    assert both[v_cells]["verdict"] == vonly[v_cells]["verdict"] == "reproduced"
    assert both[vi_cells]["verdict"] == "insufficient data"
    assert vonly[main]["verdict"] == "insufficient data" and vonly[main]["ours"] == \
        pytest.approx(0.70)
    assert (vonly[main]["cells"], vonly[main]["grid_cells"]) == (5, 10)
    assert (vonly[vi_cells]["cells"], vonly[vi_cells]["grid_cells"]) == (0, 5)
    assert f3[main]["verdict"] == f3[v_cells]["verdict"] == "insufficient data"
    assert (f3[main]["cells"], f3[main]["grid_cells"], f3[main]["min_trials"]) == (1, 10, 3)
    md = Path(res["report"]).read_text()
    assert "insufficient data (5 of 10 cells)" in md and "insufficient data (1 of 10 cells)" in md




def test_an_ablation_is_judged_only_on_the_claims_its_grid_holds(tmp_path: Path) -> None:
    """fig4-vi-noise30 holds Fig. 4's VI cells: Fig. 4b is judged (all 5 cells), Fig. 4a
    (V-SLAM) does not apply and is not listed."""
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for s in get_sweep("fig4-vi-noise30").expand(trials=2, policies=("adaptslam", "orbbuf")):
            rid = st.add_run({**store_meta(s, "fig4-vi-noise30"), "status": "complete",
                              "code_rev": "abc1234"})
            v = 0.05 if s.policy == "adaptslam" else 0.1
            st.add_metrics(rid, {"global_map_ate_rmse": (v * (1 + 0.01 * s.seed), "m")})
    res = write_paper_report(db, tmp_path / "p", sweeps=["fig4-vi-noise30"])
    (c,) = res["claims"]
    assert c["claim"].startswith("Fig. 4b") and (c["cells"], c["grid_cells"]) == (5, 5)
    assert abs(c["ours"] - 0.5) < 0.01 and c["verdict"] != "insufficient data"


def test_runs_whose_host_was_too_slow_are_shown_but_not_judged(tmp_path: Path) -> None:
    """Keep-up rule: fig6-paced at 3 trials, AdaptSLAM 0.05 m vs 0.1 m, but trial 3's
    AdaptSLAM runs dropped 30 % of their frames at 45 ms per frame (peers 20 ms) and scored
    1.0 m. The claims read 50 % on the two trials that kept up (min N 2), the table counts the
    third in `N behind` with its mean, and the section says how many runs fell behind. Trial
    2 dropped 25 % at the peers' tracking speed (the device's own pace, as on room1): it
    counts, and so does a slow run that dropped nothing."""
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as st:
        for s in get_sweep("fig6-paced").expand(trials=3):
            rid = st.add_run({**store_meta(s, "fig6-paced"), "status": "complete",
                              "code_rev": "a1b2c3d"})
            slow = s.policy == "adaptslam" and s.seed == 2
            v = 1.0 if slow else (0.05 if s.policy == "adaptslam" else 0.1)
            dropped = 300.0 if slow else 250.0 * (s.seed == 1)
            track = 45.0 if slow or (s.policy == "orbbuf" and s.seed == 0) else 20.0
            st.add_metrics(rid, {"ate_rmse": (v * (1 + 0.01 * s.seed), "m"),
                                 "summary.dropped": (dropped, "frames"),
                                 "summary.frames": (1000.0, "frames"),
                                 "latency.tracking.mean": (track, "ms")})
    res = write_paper_report(db, tmp_path / "p", sweeps=["fig6-paced"])
    assert len(res["claims"]) == 3
    assert all(abs(c["ours"] - 0.5) < 0.01 and c["min_trials"] == 2 for c in res["claims"])
    md = Path(res["report"]).read_text()
    assert "**Keep-up rule:** 3 of 36 complete runs dropped more than 10%" in md
    assert "| foot1 | adaptslam | 2 | 0 | 0.0503 |" in md and "| 1 (1.0200) |" in md
    assert "| foot1 | orbbuf | 3 | 0 |" in md


def test_dropped_share_without_a_frame_count_uses_the_tracked_frames() -> None:
    from experiments.report_rows import dropped_share

    assert dropped_share({"summary.dropped": 50.0, "summary.frames": 1000.0}) == 0.05
    assert dropped_share({"summary.dropped": 200.0, "latency.tracking.n": 800.0}) == 0.2
    assert dropped_share({"latency.tracking.n": 800.0}) is None
