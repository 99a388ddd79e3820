"""`adaptslam loop-replay`: the edge's loop closing replayed on a kept store, judged by pose.

Real euroc-micro keyframes (edge_helpers) with a growing odometry drift are stored as the edge
stores them; the replay must find the same kind of loops the live edge finds, judge them
correct against ground truth, and judge a loop whose relative pose is shifted as wrong.
"""

from __future__ import annotations

import re
import sqlite3
from dataclasses import replace
from pathlib import Path

import pytest
from edge_helpers import drift, upload_messages

from experiments import loop_replay as lr


def _store(path: Path) -> Path:
    from edge.store import EdgeStore
    from wire.schemas import encode

    s = EdgeStore(path)
    for m in upload_messages():
        m.T_w_c = drift(m.T_w_c, m.kf_id)
        s.add_keyframe(m.device_id, m.kf_id, encode(m))
    s.close()
    return path


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _store(tmp_path_factory.mktemp("lr") / "edge-store.sqlite")


@pytest.fixture(scope="module")
def micro() -> tuple:
    from device.run import camera_of
    from sequences import load_sequence

    seq = load_sequence("euroc-micro")
    return seq.groundtruth, camera_of(seq)[1].T_B_C0rect


def test_replay_finds_correct_loops_and_removes_drift(store: Path, micro: tuple) -> None:
    gt, T_B_C = micro
    ups = lr.load_uploads(store)
    res = lr.replay(ups)
    loops = lr.judge(res.loops, ups, gt, T_B_C)
    assert loops and res.loop_stats["accepted"] == len(loops)
    for lc in loops:
        assert lc.err_m is not None and lc.err_m < 0.15 and lc.err_deg < 3.0
        assert lc.wrong(0.3, 5.0) is False
        assert lc.corr_m > 0.0          # the drift is what the loop claims to remove
    verified = lr.judge(res.verified, ups, gt, T_B_C)
    assert len(verified) == res.loop_stats["verified"] >= len(loops)
    row = lr.summary_row("as-is", res, loops, verified, lr.edge_map_ate(res, gt, T_B_C))
    assert row["wrong"] == 0 == row["verified_wrong"] and row["accepted"] == len(loops)
    off = lr.replay(ups, lr.edge_params_with(["map.detect_loops=false"]))
    assert off.loops == [] and off.loop_stats["queries"] == 0
    ate_off, ate_on = lr.edge_map_ate(off, gt, T_B_C), row["edge_map_ate_m"]
    print(f"\nloops {len(loops)}, worst error {row['worst_err_m']:.3f} m; edge-map ATE "
          f"{ate_off:.3f} m without loops, {ate_on:.3f} m with")
    assert ate_on < 0.7 * ate_off


def test_a_shifted_relative_pose_is_judged_wrong(store: Path, micro: tuple) -> None:
    gt, T_B_C = micro
    ups = lr.load_uploads(store)
    good = lr.judge(lr.replay(ups).loops, ups, gt, T_B_C)[0]
    T = good.T_cand_query.copy()
    T[:3, 3] += [0.0, 0.5, 0.0]
    bad = lr.judge([replace(good, T_cand_query=T, err_m=None, err_deg=None)], ups, gt,
                   T_B_C)[0]
    assert bad.err_m == pytest.approx(0.5, abs=0.15) and bad.wrong(0.3, 5.0) is True
    assert "| inliers |" in lr.wrong_table([bad]) and lr.wrong_table([good]) == ""


def test_bad_stores_fail_with_the_file_named(tmp_path: Path, store: Path) -> None:
    with pytest.raises(ValueError, match=re.escape("missing.sqlite: no such edge store")):
        lr.load_uploads(tmp_path / "missing.sqlite")
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"not a database at all" * 100)
    with pytest.raises(ValueError, match=re.escape("junk.sqlite: not an edge store")):
        lr.load_uploads(junk)
    other = tmp_path / "other.sqlite"       # a real SQLite file that is no edge store
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.commit()
    with pytest.raises(ValueError, match=re.escape("other.sqlite: not an edge store")):
        lr.load_uploads(other)
    tables = [r[0] for r in sqlite3.connect(other).execute(
        "SELECT name FROM sqlite_master WHERE type='table'")]
    assert tables == ["t"]                  # opened read-only: nothing added to it
    from edge.store import EdgeStore

    EdgeStore(tmp_path / "empty.sqlite").close()
    with pytest.raises(ValueError, match=re.escape("empty.sqlite: the store holds no keyframes")):
        lr.load_uploads(tmp_path / "empty.sqlite")
    with pytest.raises(ValueError, match="device 'dev9' not among"):
        lr.load_uploads(store, "dev9")
    corrupt = tmp_path / "corrupt.sqlite"
    s = EdgeStore(corrupt)
    s.add_keyframe("dev0", 1, b"\x93garbage")
    s.close()
    with pytest.raises(ValueError,
                       match=re.escape("corrupt.sqlite: upload 0 of dev0 does not decode")):
        lr.load_uploads(corrupt)


def test_variants_parse_and_bad_values_are_named() -> None:
    assert lr.parse_variant("as-is") == ("as-is", [])
    assert lr.parse_variant("s:map.loop_min_inliers=60, loop_iters=3") == (
        "s", ["map.loop_min_inliers=60", "loop_iters=3"])
    p = lr.edge_params_with(["map.loop_min_inliers=60", "loop_iters=3",
                             "map.consistency_m=1"])
    assert (p.map.loop_min_inliers, p.loop_iters, p.map.consistency_m) == (60, 3, 1.0)
    with pytest.raises(ValueError, match="empty name"):
        lr.parse_variant(":map.x=1")
    with pytest.raises(ValueError, match=re.escape("'map.x' is not KEY=VALUE")):
        lr.parse_variant("a:map.x")
    with pytest.raises(ValueError, match=re.escape("map.nope: no such edge parameter")):
        lr.edge_params_with(["map.nope=1"])
    with pytest.raises(ValueError, match=re.escape("map.loop_min_inliers=6.5: expected int")):
        lr.edge_params_with(["map.loop_min_inliers=6.5"])
    with pytest.raises(ValueError, match=re.escape("map.detect_loops=1: expected bool")):
        lr.edge_params_with(["map.detect_loops=1"])


def test_cli_prints_a_table_per_store(store: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from adaptslam.cli import main

    out = tmp_path / "rows.jsonl"
    assert main(["loop-replay", str(store), "--sequence", "euroc-micro", "--variant", "as-is",
                 "--variant", "off:map.detect_loops=false",
                 "--variant", "strict:map.loop_min_support_spread=0.99", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| as-is |" in text and "| off |" in text and "edge-map ATE" in text
    assert "refused (spread / support / validation / depth)" in text
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["variant"] for r in rows] == ["as-is", "off", "strict"]
    assert rows[2]["verified"] == [] and rows[2]["refused_support"] > 0
    assert all(r["refused_depth"] == 0 for r in rows)   # the depth check is off by default
    assert rows[0]["accepted"] == len(rows[0]["loops"]) > 0 and rows[1]["accepted"] == 0
    assert all(h["support"] > 0 for h in rows[0]["verified"])   # guided matching ran
    assert main(["loop-replay", str(tmp_path / "none.sqlite"), "--sequence",
                 "euroc-micro"]) == 2
    assert "none.sqlite: no such edge store" in capsys.readouterr().out
