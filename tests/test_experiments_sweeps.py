"""Sweep expansion, stable run keys, config realisation and resumable planning."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from adaptslam.config import ConfigError
from evaluation.store import ResultsStore
from experiments import runner
from experiments.sweeps import (
    ALL_POLICIES,
    PAPER_SEQUENCES,
    SWEEPS,
    Constraint,
    RunSpec,
    get_sweep,
)


def test_expansion_counts_match_the_paper_grid() -> None:
    # fig2: 5 sequences × 2 modes × 6 policies × N
    assert len(get_sweep("fig2").expand(trials=10)) == 5 * 2 * 6 * 10
    # fig3: 5 l_loc × 5 bounded policies + orbslam3 (ignores l_loc: one cell) per trial
    assert len(get_sweep("fig3").expand(trials=3)) == (5 * 5 + 1) * 3
    assert len(get_sweep("fig4").expand(trials=2)) == 5 * 2 * 6 * 2
    # fig5: 5 bandwidths (∞,160,80,40,20) × 4 policies
    assert len(get_sweep("fig5").expand(trials=1)) == 5 * 4
    assert len(get_sweep("fig6").expand(trials=1)) == 3 * 4
    assert len(get_sweep("table1").expand(trials=1)) == 6
    assert set(get_sweep("fig2").expand(trials=1)[0].__dict__) >= {"l_loc", "l_f", "seed"}


def test_modes_policies_and_constraints() -> None:
    fig2 = get_sweep("fig2").expand(trials=1)
    assert {s.sequence for s in fig2} == set(PAPER_SEQUENCES)
    assert {s.policy for s in fig2} == set(ALL_POLICIES)
    v = next(s for s in fig2 if s.mode == "stereo" and s.policy == "adaptslam")
    vi = next(s for s in fig2 if s.mode == "stereo-inertial" and s.policy == "adaptslam")
    assert (v.l_loc, v.l_f, vi.l_loc, vi.l_f) == (10, 9, 25, 10)
    assert v.local_policy == "adaptslam" and v.upload_policy == "orbslam3"
    fig5 = get_sweep("fig5").expand(trials=1)
    assert {s.constraint.value for s in fig5} == {None, 160, 80, 40, 20}
    assert all(s.local_policy == "orbslam3" and s.upload_policy == s.policy for s in fig5)
    fig6 = get_sweep("fig6").expand(trials=1)
    assert {s.constraint.trace for s in fig6} == {"foot1", "foot3", "foot5"}
    assert all(s.edge == "compose" and s.local_policy == s.policy for s in fig6)


def test_trials_are_seeds_and_trial_major() -> None:
    specs = get_sweep("table1").expand(trials=3)
    assert [s.seed for s in specs] == [0] * 6 + [1] * 6 + [2] * 6
    assert len({s.key for s in specs}) == 18
    assert len({s.cell_key for s in specs}) == 6


def test_keys_are_stable_and_shared_across_sweeps() -> None:
    a = get_sweep("fig2").expand(trials=2, sequences=("V102",), policies=("adaptslam",))
    b = get_sweep("fig2").expand(trials=2, sequences=("V102",), policies=("adaptslam",))
    assert [s.key for s in a] == [s.key for s in b]
    # the key is a pure function of the spec (not of the process): pinned value
    s = RunSpec("V102", "stereo", "adaptslam", "adaptslam", "orbslam3", 10, 9,
                Constraint("unlimited"), 0.01, "inproc", 0)
    assert s.key == RunSpec("V102", "stereo", "adaptslam", "adaptslam", "orbslam3", 10, 9,
                            Constraint("unlimited"), 0.01, "inproc", 0, sweep="other").key
    assert re.fullmatch(r"r[0-9a-f]{16}", s.key)
    assert s.key != RunSpec("V102", "stereo", "adaptslam", "adaptslam", "orbslam3", 10, 9,
                            Constraint("unlimited"), 0.01, "inproc", 1).key
    # table1 = fig2's V102 stereo cells: the same keys, so they run once
    t1 = {s.key for s in get_sweep("table1").expand(trials=2)}
    f2 = {s.key for s in get_sweep("fig2").expand(trials=2) if s.sequence == "V102"
          and s.mode == "stereo"}
    assert t1 == f2
    # reduced runs (max_frames) are different runs
    mf = get_sweep("table1").expand(trials=2, max_frames=50)
    assert not t1 & {s.key for s in mf}


def test_bad_selection_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown policies"):
        get_sweep("fig2").expand(policies=("nope",))
    with pytest.raises(ValueError, match="unknown sweep"):
        get_sweep("fig9")
    with pytest.raises(ValueError, match="trials"):
        get_sweep("fig2").expand(trials=0)


def test_spec_config_realises_the_spec() -> None:
    s = next(x for x in get_sweep("fig3").expand(trials=1) if x.l_loc == 20
             and x.policy == "orbbuf")
    cfg = runner.spec_config(s)
    assert cfg["selection"]["l_loc_stereo"] == 20 and cfg["selection"]["l_f_stereo"] == 9
    assert cfg["run"]["policy"] == "orbbuf" and cfg["upload"]["policy"] == "orbslam3"
    assert cfg["link"]["share"] == 0.01
    assert runner.spec_config(get_sweep("fig5").expand(trials=1)[0])["link"]["share"] == 0.003
    bw = next(x for x in get_sweep("fig5").expand(trials=1) if x.constraint.value == 40)
    cfg = runner.spec_config(bw)
    from traces import load_trace

    tr = load_trace(cfg["link"]["up_trace"])
    assert tr.capacity_bps(0.5) == pytest.approx(40e6)


def test_missing_config_field_fails_with_its_name() -> None:
    f4 = get_sweep("fig4").expand(trials=1)[0]
    try:
        cfg = runner.spec_config(f4)
    except ConfigError as e:
        assert "kf_fraction" in str(e)
    else:
        assert cfg["upload"]["kf_fraction"] == 0.5


def test_plan_skips_complete_runs_only(tmp_path: Path) -> None:
    specs = get_sweep("table1").expand(trials=2)
    with ResultsStore(tmp_path / "r.sqlite") as st:
        todo, skip = runner.plan(specs, st)
        assert (len(todo), len(skip)) == (12, 0)
        st.add_run({**runner.store_meta(specs[0]), "status": "complete"})
        st.add_run({**runner.store_meta(specs[1]), "status": "incomplete", "error": "x"})
        todo, skip = runner.plan(specs, st)
        assert [s.key for s in skip] == [specs[0].key]
        assert specs[1] in todo and len(todo) == 11
        todo, _ = runner.plan(specs, st, max_runs=3)
        assert len(todo) == 3


def test_failed_runs_are_recorded_not_dropped(tmp_path: Path) -> None:
    """A real run of a sequence that does not exist: the subprocess fails, the store keeps the
    run as incomplete with the error, and a rerun tries it again."""
    spec = get_sweep("table1").expand(trials=1, sequences=("no-such-sequence",),
                                      policies=("drop_oldest",), max_frames=2)[0]
    db = tmp_path / "r.sqlite"
    summ = runner.run_specs([spec], db, tmp_path / "runs", jobs=1, timeout_s=120,
                            progress=False)
    assert len(summ.failed) == 1 and summ.failed[0].error
    with ResultsStore(db) as st:
        row = st.get_run(spec.key)
        assert row["status"] == "incomplete" and row["extra"]["error"]
        assert row["extra"]["spec"]["sequence"] == "no-such-sequence"
        todo, _ = runner.plan([spec], st)
        assert todo == [spec]
    assert (tmp_path / "runs" / spec.key / "stderr.log").is_file()


def test_every_sweep_has_a_title_and_known_policies() -> None:
    for s in SWEEPS.values():
        assert s.title and set(s.policies) <= set(ALL_POLICIES)


@pytest.mark.integration
def test_tiny_real_sweep_resumes(tmp_path: Path) -> None:
    """Two real device runs (euroc-micro, 10 frames, both at once), evaluated into the store;
    the second call runs nothing."""
    specs = get_sweep("table1").expand(trials=1, sequences=("euroc-micro",),
                                       policies=("drop_oldest", "adaptslam"), max_frames=10,
                                       edge="none")
    db = tmp_path / "r.sqlite"
    first = runner.run_specs(specs, db, tmp_path / "runs", jobs=2, timeout_s=300,
                             progress=False)
    assert [o.error for o in first.failed] == [] and len(first.completed) == 2
    with ResultsStore(db) as st:
        for s in specs:
            row = st.get_run(s.key)
            assert row["status"] == "complete" and row["extra"]["cell_key"] == s.cell_key
            mets = st.metrics(s.key)
            assert 0 < mets["ate_rmse"][0] < 0.1
            assert mets["local_map_latency_ms"][0] is not None
            assert row["config"]["run"]["policy"] == s.policy
    second = runner.run_specs(specs, db, tmp_path / "runs", jobs=2, progress=False)
    assert second.skipped == 2 and second.outcomes == []


def test_fig6_without_the_testbed_fails_clearly(tmp_path: Path) -> None:
    why = runner.compose_available()
    if why is None:
        pytest.skip("the compose testbed is present here: the unavailable path cannot be shown")
    specs = get_sweep("fig6").expand(trials=1)
    with pytest.raises(runner.SweepUnavailableError, match="compose testbed cannot run"):
        runner.run_specs(specs, tmp_path / "r.sqlite", tmp_path / "runs", progress=False)
    assert not (tmp_path / "runs").exists()


def test_compose_runs_carry_seed_and_overrides(tmp_path: Path) -> None:
    """A compose spec's trial seed and config overrides reach run-trace.sh (SEED,
    DEVICE_SETS: one override per line, which the device reads with --set-file)."""
    import dataclasses

    spec = dataclasses.replace(get_sweep("fig6").expand(trials=2)[-1],
                               overrides=("upload.candidate_horizon_s=10", "selection.H=3"))
    cmd, env = runner.compose_command(spec, tmp_path / "device")
    assert cmd[-4:] == ["foot5", "V102", spec.policy, "stereo"] and cmd[1].endswith(
        "run-trace.sh")
    assert env["SEED"] == "1" and env["RUN_ID"] == spec.key
    assert env["DEVICE_SETS"].splitlines() == ["upload.candidate_horizon_s=10", "selection.H=3"]


def test_timeouts_kill_the_run_and_are_recorded(tmp_path: Path) -> None:
    spec = get_sweep("table1").expand(trials=1, sequences=("euroc-micro",),
                                      policies=("random",), edge="none")[0]
    db = tmp_path / "r.sqlite"
    summ = runner.run_specs([spec], db, tmp_path / "runs", timeout_s=0.5, progress=False)
    assert "timed out" in str(summ.failed[0].error)
    with ResultsStore(db) as st:
        assert st.get_run(spec.key)["status"] == "incomplete"
        assert "timed out" in st.get_run(spec.key)["extra"]["error"]


def test_constraint_filter() -> None:
    f5 = get_sweep("fig5").expand(trials=1, constraints=("80", "40"))
    assert sorted({s.constraint.value for s in f5}) == [40, 80] and len(f5) == 8
    assert {s.constraint.trace for s in get_sweep("fig6").expand(
        trials=1, constraints=("foot3",))} == {"foot3"}
    with pytest.raises(ValueError, match="constraints"):
        get_sweep("fig5").expand(constraints=("33",))


def test_l_loc_filter() -> None:
    f3 = get_sweep("fig3").expand(trials=2, l_locs=(10,))
    assert {s.l_loc for s in f3 if s.policy != "orbslam3"} == {10}
    assert len(f3) == (5 + 1) * 2                    # 5 bounded policies + orbslam3
    full = {s.key for s in get_sweep("fig3").expand(trials=2)}
    assert {s.key for s in f3} <= full               # the same runs, so the same keys
    with pytest.raises(ValueError, match="l_loc"):
        get_sweep("fig3").expand(l_locs=(12,))
    with pytest.raises(ValueError, match="l_loc"):
        get_sweep("fig2").expand(l_locs=(10,))
    anchors = get_sweep("fig3-anchors").expand(trials=1)
    assert {s.l_loc for s in anchors} == {10, 15, 20, 25, 30}
    assert get_sweep("fig3-anchors").figure == "fig3"
    assert all(s.overrides == ("selection.anchor_pool=minus-local",) for s in anchors)


def test_ablation_overrides_reach_the_config_and_the_key() -> None:
    """A sweep's extra overrides end in every run's config and change its key; sweeps
    without them keep their keys (spec_dict leaves the empty field out)."""
    from dataclasses import replace

    spec = get_sweep("fig5-horizon").expand(trials=1)[0]
    assert runner.spec_config(spec)["upload"]["candidate_horizon_s"] == 10.0
    plain = replace(spec, overrides=())
    assert plain.key != spec.key and "overrides" not in plain.spec_dict()


def test_imu_noise_ablations_are_the_figures_vi_cells_with_the_scale() -> None:
    """fig2-vi-noise10 / fig4-vi-noise10 hold exactly fig2's / fig4's VI cells plus one
    override that reaches run.imu_noise_scale; their keys differ from the figure's runs."""
    from dataclasses import replace

    for fig in ("fig2", "fig4"):
        abl = get_sweep(f"{fig}-vi-noise10")
        assert abl.figure == fig
        runs = abl.expand(trials=1)
        base = get_sweep(fig).expand(trials=1, modes=("VI",))
        assert [replace(r, overrides=(), sweep="") for r in runs] == \
            [replace(r, sweep="") for r in base]
        assert all(runner.spec_config(r)["run"]["imu_noise_scale"] == 10.0 for r in runs)
        assert {r.key for r in runs}.isdisjoint(r.key for r in base)


def test_uploaded_fraction_of_flat_and_nested_link_summaries(tmp_path: Path) -> None:
    """A compose run's summary has the uploader's counters at edge_link (flat), an in-process
    run's under edge_link.uploader: both give summary.kf_uploaded_fraction."""
    import json

    for i, link in enumerate(({"uploaded": 20, "keyframes": 80, "sent_bytes": 8e5},
                              {"uploader": {"uploaded": 20, "keyframes": 80, "sent_bytes": 8e5},
                               "edge": {}})):
        d = tmp_path / str(i)
        d.mkdir()
        (d / "summary.json").write_text(json.dumps({"edge_link": link}))
        m = runner.summary_metrics(d)
        assert m["summary.kf_uploaded_fraction"] == (0.25, "") and m["summary.bytes_up"][0] == 8e5


def test_mode_filter() -> None:
    fig2 = get_sweep("fig2")
    v = fig2.expand(trials=1, modes=("V",))
    assert v and {s.mode for s in v} == {"stereo"}
    assert len(v) == len(fig2.expand(trials=1)) // 2
    assert {s.key for s in v} <= {s.key for s in fig2.expand(trials=1)}
    assert fig2.expand(trials=1, modes=("stereo-inertial",))[0].l_loc == 25
    with pytest.raises(ValueError, match="modes"):
        fig2.expand(trials=1, modes=("V", "X"))


def test_time_estimate_from_stored_runs_of_the_same_kind(tmp_path: Path) -> None:
    """The dry run's ETA: mean stored wall time per (sequence, edge, time scale, frame cap)
    divided by --jobs; kinds never run are counted apart, not guessed."""
    from evaluation.store import ResultsStore
    from experiments.eta import estimate
    from experiments.runner import store_meta

    specs = get_sweep("fig3").expand(trials=2)
    with ResultsStore(tmp_path / "r.sqlite") as st:
        assert estimate(specs, st, 2).estimated == 0
        for s, wall in zip(specs[:2], (80.0, 100.0), strict=True):
            st.add_run({**store_meta(s), "status": "complete"})
            st.add_metrics(store_meta(s)["run_id"], {"run_wall_s": (wall, "s")})
        e = estimate(specs[2:], st, 2)
        assert (e.estimated, e.unknown, e.samples) == (len(specs) - 2, 0, 2)
        assert e.seconds == pytest.approx(90.0 * (len(specs) - 2) / 2)
        other = get_sweep("fig2").expand(trials=1, sequences=("V101",))
        assert estimate(other, st, 1).unknown == len(other)


def test_merge_jumps_reach_the_archived_metrics(tmp_path: Path) -> None:
    """summary.json's map_merges (device.run.merge_summary) → summary.map_merges.* metrics,
    so a sweep run folder without telemetry still says how far edge merges moved the device."""
    import json

    (tmp_path / "summary.json").write_text(json.dumps({"map_merges": {
        "n": 7, "keyframes_moved": 90, "listed_max_m": 0.2, "newest_jump_max_m": 0.05,
        "newest_jump_sum_m": 0.11, "newest_jump_max_deg": 0.4, "largest": []}}))
    m = runner.summary_metrics(tmp_path)
    assert m["summary.map_merges.n"] == (7.0, "merges")
    assert m["summary.map_merges.newest_jump_max_m"] == (0.05, "m")
    assert m["summary.map_merges.newest_jump_sum_m"] == (0.11, "m")
    assert m["summary.map_merges.newest_jump_max_deg"] == (0.4, "deg")
    (tmp_path / "summary.json").write_text(json.dumps({"map_merges": None}))
    assert not any(k.startswith("summary.map_merges") for k in runner.summary_metrics(tmp_path))


def test_share_of_local_bas_without_anchors(tmp_path: Path) -> None:
    """local_mapping.no_fixed / the local BAs run → summary.local_mapping.no_fixed_share;
    absent (older summaries) or with no BA run, no metric."""
    import json

    for lm, want in (({"no_fixed": 30, "ba_ms": {"n": 120, "mean": 200.0}}, 0.25),
                     ({"no_fixed": 0, "ba_ms": {"n": 0}}, None), ({"ba_ms": {"n": 5}}, None)):
        (tmp_path / "summary.json").write_text(json.dumps({"local_mapping": lm}))
        got = runner.summary_metrics(tmp_path).get("summary.local_mapping.no_fixed_share")
        assert got == (None if want is None else (want, ""))
