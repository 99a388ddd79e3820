"""experiments.budget: trials of the paper's sweeps priced from stored wall times."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from experiments.budget import (
    PAPER_SWEEPS,
    WallModel,
    fit_wall_model,
    plan_budget,
    played_seconds,
    sequence_seconds,
)
from experiments.eta import spec_kind
from experiments.sweeps import get_sweep

# (span s, camera Hz): round numbers so expected prices are easy to check by hand.
DURATIONS = {"V101": (100.0, 20.0), "V102": (80.0, 20.0), "V103": (100.0, 20.0),
             "room1": (120.0, 20.0), "room6": (120.0, 20.0)}


def _stored(spec, wall):
    return spec.spec_dict() | {"time_scale": spec.time_scale}, wall


def test_sequence_seconds_from_the_shared_camera_timestamps() -> None:
    """V102: 1710 timestamps at 20 Hz; a named render plays its base sequence."""
    span, rate = sequence_seconds("V102")
    assert rate == pytest.approx(20.0, rel=1e-3)
    assert span == pytest.approx(1709 / 20.0, rel=1e-3)
    assert sequence_seconds("V102-0-degraded") == (span, rate)
    micro, _ = sequence_seconds("euroc-micro")
    assert 4.0 < micro < 5.0
    with pytest.raises(ValueError, match="unknown sequence"):
        sequence_seconds("V999")


def test_malformed_camera_timestamps_name_the_file(tmp_path: Path, monkeypatch) -> None:
    """A shared root whose V102 timestamps file is corrupt: one error naming that file."""
    ts = tmp_path / "datasets/imu/euroc/V102_cam_timestamps.txt"
    ts.parent.mkdir(parents=True)
    ts.write_text("1403715523912143104\nnot-a-number\n")
    monkeypatch.setenv("ADAPTSLAM_SHARED", str(tmp_path))
    with pytest.raises(ValueError, match=r"V102_cam_timestamps\.txt"):
        sequence_seconds("V102")
    ts.write_text("1403715523912143104\n")
    with pytest.raises(ValueError, match="fewer than 2"):
        sequence_seconds("V102")


def test_played_seconds_caps_frames_and_stretches_by_time_scale() -> None:
    fig6 = get_sweep("fig6").expand(trials=1)[0]
    assert played_seconds(fig6, DURATIONS) == pytest.approx(80.0 / 0.25)
    capped = get_sweep("fig3").expand(trials=1, max_frames=400)[0]
    assert played_seconds(capped, DURATIONS) == pytest.approx(20.0)


def test_unstored_kind_priced_by_its_edge_ratio() -> None:
    """V102 inproc runs took 1.5 × their played time → a V101 inproc run is 1.5 × 100 s;
    a stored kind is its own mean."""
    v102 = get_sweep("fig3").expand(trials=2)
    model = fit_wall_model([_stored(v102[0], 110.0), _stored(v102[1], 130.0)], DURATIONS)
    assert model.ratio_by_edge["inproc"] == pytest.approx(1.5)
    assert model.price(v102[5], 80.0) == (pytest.approx(120.0), "kind")
    v101 = get_sweep("fig4").expand(trials=1, sequences=("V101",))[0]
    assert model.price(v101, 100.0) == (pytest.approx(150.0), "ratio")
    assert WallModel({}, {}, 0).price(v101, 100.0) == (None, "none")


def test_plan_matches_brute_force_sum_and_counts_shared_runs_once() -> None:
    """Every run of every kind stored at 100 s: the total at N is the sum over the
    deduplicated run set (table1 ⊂ fig2) of 100 s / jobs; N = 1 … 10 scales linearly; the
    largest N within the budget is the brute-force one; stored runs leave the remainder."""
    sweeps = [get_sweep(n) for n in PAPER_SWEEPS]
    by_kind = {spec_kind(s): 100.0 for sw in sweeps for s in sw.expand(trials=1, edge=None)}
    model = WallModel(by_kind, {"inproc": 1.0, "compose": 1.0}, len(by_kind))
    seen: dict[str, float] = {}
    for sw in sweeps:
        for s in sw.expand(trials=1):
            seen.setdefault(s.key, 100.0 / (1 if sw.edge == "compose" else 2))
    brute_1 = sum(seen.values())
    assert len(seen) < sum(len(sw.expand(trials=1)) for sw in sweeps)   # table1 shared
    budget = 3.5 * brute_1
    done = {s.key for s in get_sweep("fig3").expand(trials=1)}
    plan = plan_budget(sweeps, budget, model, DURATIONS, done, jobs=2, max_trials=10)
    for n in range(1, 11):
        assert plan.total_s[n] == pytest.approx(n * brute_1)
    assert plan.n_fit == 3
    fig3_1 = 100.0 / 2 * len(get_sweep("fig3").expand(trials=1))
    assert plan.remaining_s[1] == pytest.approx(brute_1 - fig3_1)
    fig3 = next(c for c in plan.sweeps if c.name == "fig3")
    assert (fig3.runs_per_trial, fig3.stored[1], fig3.stored[2]) == (26, 26, 26)
    assert fig3.complete_trials == 1
    assert next(c for c in plan.sweeps if c.name == "fig2").complete_trials == 0
    fig6 = next(c for c in plan.sweeps if c.name == "fig6")
    assert (fig6.jobs, fig6.wall_per_trial_s) == (1, pytest.approx(12 * 100.0))
    small = plan_budget(sweeps, 0.5 * brute_1, model, DURATIONS, set())
    assert small.n_fit == 0
    with pytest.raises(ValueError, match="budget"):
        plan_budget(sweeps, 0.0, model, DURATIONS, set())


def test_edge_override_prices_the_runs_a_sweep_is_run_on() -> None:
    """fig2 with --edge none: stored edge-none kinds price it, not the inproc ratio."""
    fig2 = get_sweep("fig2")
    none = fig2.expand(trials=1, edge="none")
    model = fit_wall_model([_stored(s, 50.0) for s in none], DURATIONS)
    plan = plan_budget([fig2], 1e9, model, DURATIONS, set(), edges={"fig2": "none"})
    assert plan.sweeps[0].priced_by_ratio == 0
    assert plan.total_s[1] == pytest.approx(len(none) * 50.0 / 2)


def test_cli_prints_the_plan_from_a_store(tmp_path: Path) -> None:
    from evaluation.store import ResultsStore
    from experiments.runner import store_meta

    specs = get_sweep("fig2").expand(trials=1, sequences=("V102",), edge="none")
    with ResultsStore(tmp_path / "r.sqlite") as st:
        for s in specs:
            st.add_run({**store_meta(s), "status": "complete"})
            st.add_metrics(store_meta(s)["run_id"], {"run_wall_s": (90.0, "s")})
    out = subprocess.run([sys.executable, "-m", "adaptslam.cli", "sweep-budget",
                          "--db", str(tmp_path / "r.sqlite"), "--hours", "6"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "Largest N for every sweep within 6.0 h" in out.stdout
    rows = {ln.split(" | ")[0].strip("| "): ln for ln in out.stdout.splitlines()}
    assert "| 6/6 |" in rows["table1"]          # the stored V102 edge-none cells
    assert "| 12/60 |" in rows["fig2"]          # its V and VI cells
    bad = subprocess.run([sys.executable, "-m", "adaptslam.cli", "sweep-budget",
                          "--db", str(tmp_path / "r.sqlite"), "--edge", "fig6=none"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "fig6" in bad.stderr


def test_fill_spends_the_rest_and_leaves_no_trial_that_fits() -> None:
    """After the uniform N, the fill's cost is the deduplicated sum over the runs it picked
    (brute force), stays within the budget, and no sweep's next trial would still fit."""
    sweeps = [get_sweep(n) for n in PAPER_SWEEPS]
    kinds = {spec_kind(s) for sw in sweeps for s in sw.expand(trials=1)}
    model = WallModel(dict.fromkeys(kinds, 100.0), {}, len(kinds))
    one = plan_budget(sweeps, 1e12, model, DURATIONS, set(), max_trials=1).total_s[1]
    plan = plan_budget(sweeps, 1.6 * one, model, DURATIONS, set())
    assert plan.n_fit == 1 and any(v > 1 for v in plan.fill.values())
    picked: dict[str, float] = {}
    for sw in sweeps:
        jobs = 1 if sw.edge == "compose" else 2
        for s in sw.expand(trials=plan.fill[sw.name]):
            picked[s.key] = 100.0 / jobs
    assert plan.fill_s == pytest.approx(sum(picked.values()))
    assert plan.fill_s <= 1.6 * one
    for sw in sweeps:
        n = plan.fill[sw.name]
        jobs = 1 if sw.edge == "compose" else 2
        extra = sum(100.0 / jobs for s in sw.expand(trials=n + 1)
                    if s.seed == n and s.key not in picked)
        assert plan.fill_s + extra > 1.6 * one or n == 10
