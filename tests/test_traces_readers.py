"""Trace readers: PROVENANCE statistics, Mahimahi round trip, CSV, bad input, CLI."""

from __future__ import annotations

import json
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adaptslam.cli import main as cli_main
from adaptslam.paths import DataNotFoundError, shared_root
from traces import Trace, load_trace, read_csv, read_ghent, read_mahimahi
from traces.catalogue import catalogue_path
from traces.readers import mahimahi_text

STAT_COLS = ["lines", "duration_s", "mean_mbps", "median_mbps", "p5_mbps", "p95_mbps",
             "min_mbps", "max_mbps", "time_weighted_mean_mbps", "zero_intervals"]


def provenance_table() -> dict[str, dict[str, float]]:
    """The per-trace statistics table of PROVENANCE.md, keyed foot1..foot8."""
    text = (shared_root() / "traces" / "ghent-4g" / "PROVENANCE.md").read_text()
    rows = {}
    for m in re.finditer(r"^\| report_foot_000(\d)\.log[^|]*\|(.*)\|\s*$", text, re.M):
        cells = m.group(2).split("|")
        if len(cells) != len(STAT_COLS):
            continue  # the sha256 table
        rows[f"foot{m.group(1)}"] = dict(zip(STAT_COLS, map(float, cells), strict=True))
    return rows


def test_provenance_table_parsed() -> None:
    assert sorted(provenance_table()) == [f"foot{i}" for i in range(1, 9)]


@pytest.mark.parametrize("name", [f"foot{i}" for i in range(1, 9)])
def test_stats_equal_provenance(name: str) -> None:
    want = provenance_table()[name]
    s = load_trace(name).stats()
    assert s["intervals"] == want["lines"]
    for k in STAT_COLS[1:]:
        assert s[k] == pytest.approx(want[k], abs=0.0051), k


def test_ghent_first_interval_partial_and_outages() -> None:
    t = load_trace("foot3")
    assert t.durations_s[0] < 0.8  # first line is a partial interval
    assert t.starts_s[0] == 0.0
    # PROVENANCE: foot3 outages at lines 3, 154-155, 159, 446-449
    assert np.flatnonzero(t.bps == 0).tolist() == [2, 153, 154, 158, 445, 446, 447, 448]
    mid = t.starts_s[446] + 0.5
    assert t.capacity_bps(mid) == 0.0


def test_mahimahi_round_trip_within_one_packet(tmp_path: Path) -> None:
    t = load_trace("foot5")
    out = tmp_path / "foot5.mahi"
    out.write_text(mahimahi_text(t))
    back = read_mahimahi(out, granularity_ms=1)
    assert back.duration_s == pytest.approx(t.duration_s, abs=1e-9)
    ends = t.starts_s + t.durations_s
    for s, e in zip(t.starts_s, ends, strict=True):
        assert abs(back.bytes_between(s, e) - t.bytes_between(s, e)) <= 1500 + 1e-6
    coarse = read_mahimahi(out)  # default 100 ms bins: totals agree within a packet
    assert abs(coarse.total_bytes - t.total_bytes) <= 1500


def test_mahimahi_reader_bins(tmp_path: Path) -> None:
    p = tmp_path / "m.txt"
    p.write_text("1\n1\n50\n100\n101\n250\n")  # period 250 ms
    tr = read_mahimahi(p, granularity_ms=100)
    assert tr.durations_s.tolist() == pytest.approx([0.1, 0.1, 0.05])
    assert (tr.bps * tr.durations_s / 8 / 1500).tolist() == pytest.approx([4, 1, 1])
    assert tr.loop


def test_csv_reader(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("t_s,mbps\n0,10\n2,0\n3,5\n")
    tr = read_csv(p)
    assert tr.durations_s.tolist() == [2.0, 1.0, 1.0]
    assert tr.bps.tolist() == [10e6, 0.0, 5e6]
    assert tr.bytes_between(0, 4) == pytest.approx((20e6 + 5e6) / 8)


@pytest.mark.parametrize(
    ("content", "where", "what"),
    [
        ("1 2 3 4 5 6\n1453 1709 51.0 3.7 33241\n", ":2:", "truncated"),
        ("1 710 51.0 3.7 994124 710\n1 1709 51.0 3.7 abc 999\n", ":2:", "field 5"),
        ("1 710 51.0 3.7 994124 0\n", ":1:", "must be > 0"),
        ("1 710 51.0 3.7 -4 710\n", ":1:", "negative"),
        ("", "", "empty"),
    ],
)
def test_ghent_bad_input(tmp_path: Path, content: str, where: str, what: str) -> None:
    p = tmp_path / "bad.log"
    p.write_text(content)
    with pytest.raises(ValueError, match=re.escape(f"{p}{where}") + ".*" + what):
        read_ghent(p)


@pytest.mark.parametrize(
    ("name", "content", "where"),
    [("m.txt", "1\n2\nx3\n", ":3:"), ("m.txt", "5\n3\n", ":2:"),
     ("t.csv", "0,1\n1,zz\n", ":2:"), ("t.csv", "0,1\n0,2\n", ":2:"), ("t.csv", "0,1,2\n", ":1:")],
)
def test_mahimahi_csv_bad_input(tmp_path: Path, name: str, content: str, where: str) -> None:
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(ValueError, match=re.escape(f"{p}{where}")):
        load_trace(str(p))


def test_unknown_name() -> None:
    with pytest.raises(DataNotFoundError, match="foot1"):
        load_trace("foot99")


def test_cli_info_json_matches_provenance(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["traces", "info", "foot3", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    want = provenance_table()["foot3"]
    for k in ("duration_s", "mean_mbps", "p5_mbps", "min_mbps", "max_mbps", "zero_intervals"):
        assert got[k] == pytest.approx(want[k], abs=0.0051)


def test_cli_bad_trace_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bad.log"
    p.write_text("1 710 51.0 3.7 994124 710\n1 1709 51.0\n")
    assert cli_main(["traces", "info", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"{p}:2:" in err


def test_cli_convert_atomic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "foot5.mahi"
    assert cli_main(["traces", "convert", "foot5", "--to", "mahimahi", str(out)]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["foot5.mahi"]
    back = read_mahimahi(out)
    assert abs(back.total_bytes - load_trace("foot5").total_bytes) <= 1500
    first = out.read_text().split("\n", 1)[0]
    assert first.isdigit() and int(first) >= 1
    assert catalogue_path("foot5").stat().st_size == 11788   # the shared file is untouched


@settings(max_examples=15, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 400), st.sampled_from([0.0, 0.3, 2.0, 9.7, 40.0])),
                min_size=1, max_size=8))
def test_mahimahi_round_trip_property(rows: list[tuple[int, float]]) -> None:
    """Any ms-aligned trace survives convert → read (1 ms bins) within one packet per
    interval; the last interval may also hold the end-of-period marker (one more packet)."""
    t = Trace(np.array([d / 1000 for d, _ in rows]), np.array([m * 1e6 for _, m in rows]))
    with tempfile.TemporaryDirectory() as td:
        p = Path(td) / "m.txt"
        p.write_text(mahimahi_text(t))
        back = read_mahimahi(p, granularity_ms=1)
    assert back.duration_s == pytest.approx(t.duration_s)
    for i, (s0, d) in enumerate(zip(t.starts_s, t.durations_s, strict=True)):
        tol = 1500.01 if i < len(t) - 1 else 3000.01
        assert abs(back.bytes_between(s0, s0 + d) - t.bytes_between(s0, s0 + d)) <= tol
