"""experiments.ablation and `adaptslam ablation`: cells of two archives matched by seed, the
ablation's effect and the policy contrasts, on synthetic archive lines (evaluation.archive's
format); errors name the file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from adaptslam.paths import PROJECT_ROOT
from evaluation.archive import ARCHIVE_VERSION, RUN_FIELDS, read_archive
from experiments import ablation as ab

SEQS = ("V101", "V102", "V103")


def _line(seq: str, policy: str, seed: int, device: float, edge: float, *,
          end_s: float = 40.0, status: str = "complete", spec: bool = True) -> dict:
    run = {k: None for k in RUN_FIELDS}
    extra: dict = {"loop_audit": {"row": {"coverage": {"last_kf_s": end_s,
                                                       "trajectory_s": 80.0},
                                          "wrong_loops": 0}}}
    if spec:
        extra["spec"] = {"sequence": seq, "mode": "stereo", "policy": policy, "seed": seed,
                         "l_loc": None, "constraint": {"kind": "fraction", "value": 0.5,
                                                       "trace": None}}
    run.update(run_id=f"r{seq}{policy}{seed}", status=status, versions={}, config={},
               extra=extra, sequence=seq, policy=policy, mode="stereo", seed=seed)
    return {"archive_version": ARCHIVE_VERSION, "run": run,
            "metrics": {"ate_rmse": [device, "m"], "global_map_ate_rmse": [edge, "m"]}}


def _write(path: Path, lines: list[dict]) -> Path:
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def _archives(tmp_path: Path) -> tuple[Path, Path]:
    """Base: AdaptSLAM device 0.04 / edge 0.01, ORBBuf 0.02 / 0.02, seeds 0-4 (seeds 2-4 of
    AdaptSLAM far off). Ablation, seeds 0-1: AdaptSLAM device 0.02 (halved), edge unchanged."""
    base, abl = [], []
    for s in SEQS:
        for seed in range(5):
            off = 10.0 if seed >= 2 else 1.0
            base += [_line(s, "adaptslam", seed, 0.04 * off, 0.01, end_s=40.0),
                     _line(s, "orbbuf", seed, 0.02, 0.02, end_s=75.0)]
        for seed in range(2):
            abl += [_line(s, "adaptslam", seed, 0.02, 0.01, end_s=78.0),
                    _line(s, "orbbuf", seed, 0.02, 0.02, end_s=75.0)]
    abl.append(_line("V101", "adaptslam", 9, 0.5, 0.5, status="incomplete"))   # not complete
    return (_write(tmp_path / "fig4@0123456789ab.jsonl", base),
            _write(tmp_path / "fig4-x@0123456789ab.jsonl", abl))


def test_cells_match_on_common_seeds_and_effects_follow(tmp_path: Path) -> None:
    bp, ap = _archives(tmp_path)
    base, abl = ab.run_points(read_archive(bp)), ab.run_points(read_archive(ap))
    assert len(abl) == 2 * 2 * len(SEQS)           # the incomplete run is left out
    cells = ab.matched_cells(base, abl)
    assert len(cells) == 2 * len(SEQS)
    rows = {(r["sequence"], r["policy"]): r for r in ab.cell_rows(cells)}
    r = rows[("V102", "adaptslam")]
    assert (r["n_base"], r["n_ablation"]) == (2, 2)          # seeds 2-4 of the base dropped
    assert r["device_base"] == pytest.approx(0.04) and r["device_ablation"] == pytest.approx(0.02)
    assert r["map_end_base"] == (40.0, 40.0) and r["map_end_ablation"] == (78.0, 78.0)
    eff = {(e["policy"], e["metric"]): e for e in ab.ablation_effects(cells)}
    assert eff[("adaptslam", "device")]["estimate"]["value"] == pytest.approx(0.5)
    assert eff[("adaptslam", "edge")]["estimate"]["value"] == pytest.approx(0.0)
    assert eff[("orbbuf", "device")]["estimate"]["value"] == pytest.approx(0.0)
    assert eff[("adaptslam", "device")]["sequences"] == len(SEQS)
    every = ab.matched_cells(base, abl, "all")
    assert {len(b) for b, _ in every.values()} == {5}
    assert ab.ablation_effects(every)[0]["estimate"]["value"] != pytest.approx(0.5)
    with pytest.raises(ValueError, match="seeds"):
        ab.matched_cells(base, abl, "some")


def test_policy_contrast_inside_each_archive(tmp_path: Path) -> None:
    bp, ap = _archives(tmp_path)
    base, abl = ab.run_points(read_archive(bp)), ab.run_points(read_archive(ap))
    con = {c["metric"]: c for c in ab.policy_contrasts(base, "adaptslam", "orbbuf")}
    assert con["edge"]["estimate"]["value"] == pytest.approx(0.5)      # 0.01 vs 0.02
    assert con["edge"]["min_trials"] == 5 and con["edge"]["sequences"] == len(SEQS)
    con = {c["metric"]: c for c in ab.policy_contrasts(abl, "adaptslam", "orbbuf")}
    assert con["device"]["estimate"]["value"] == pytest.approx(0.0)
    assert ab.policy_contrasts(abl, "adaptslam", "random")[0]["estimate"] is None


def test_constraint_labels() -> None:
    assert ab.constraint_label({"kind": "fraction", "value": 0.5, "trace": None}) == \
        "fraction=0.5"
    assert ab.constraint_label({"kind": "bandwidth", "value": 80.0}) == "bandwidth=80"
    assert ab.constraint_label({"kind": "trace", "trace": "foot1", "value": 0}) == "trace=foot1"
    assert ab.constraint_label(None) == "unlimited"


def test_a_line_without_spec_is_named(tmp_path: Path) -> None:
    p = _write(tmp_path / "x@0123456789ab.jsonl", [_line("V101", "adaptslam", 0, 0.1, 0.1,
                                                         spec=False)])
    with pytest.raises(ValueError, match=r"x@0123456789ab.jsonl: run rV101adaptslam0 has no"):
        ab.run_points(read_archive(p), str(p))


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "adaptslam.cli", "ablation", *args],
                          capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=120)


def test_cli_tables_json_and_errors(tmp_path: Path) -> None:
    bp, ap = _archives(tmp_path)
    p = _cli(str(bp), str(ap))
    assert p.returncode == 0, p.stderr
    assert "| V102 | stereo | fraction=0.5 | adaptslam | 2 / 2 | 0.0400 | 0.0200 |" in p.stdout
    assert "adaptslam vs orbbuf inside the ablation" in p.stdout
    p = _cli(str(bp), str(ap), "--json", "--seeds", "all")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert len(out["cells"]) == 6 and out["cells"][0]["n_base"] == 5
    assert {c["metric"] for c in out["contrasts"]["base"]} == {"device", "edge"}
    p = _cli(str(bp), "nosuch@0123456")                       # a name not in docs/results
    assert p.returncode != 0 and "nosuch@0123456" in p.stderr
    bad = tmp_path / "bad.jsonl"
    bad.write_text(bp.read_text().splitlines()[0] + "\n{not json\n")
    p = _cli(str(bp), str(bad))
    assert p.returncode != 0 and "bad.jsonl:2" in p.stderr


def test_archive_names_resolve_in_a_folder(tmp_path: Path) -> None:
    from evaluation.archive import find_archive

    bp, _ = _archives(tmp_path)
    assert find_archive("fig4@0123456", tmp_path) == bp
    assert find_archive(str(bp), tmp_path) == bp
    with pytest.raises(ValueError, match="≥ 7 hex"):
        find_archive("fig4@0123", tmp_path)
    with pytest.raises(ValueError, match="no such archive"):
        find_archive("fig4", tmp_path)
