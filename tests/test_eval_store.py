"""Results store: round trip, replacement, filters, schema version, bad input."""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

import pytest

from evaluation.store import SCHEMA_VERSION, ResultsStore, package_versions


def test_round_trip(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    cfg = {"run": {"sequence": "V101", "policy": "adaptslam"}, "link": {"share": 0.01}}
    with ResultsStore(db) as st:
        rid = st.add_run({"sequence": "V101", "policy": "adaptslam", "mode": "stereo",
                          "trace": "foot1", "scale": 0.5, "seed": 3, "config": cfg,
                          "status": "incomplete", "run_dir": tmp_path, "note": "x"})
        st.add_metric(rid, "ate_rmse", 0.0421, "m")
        st.add_metrics(rid, {"latency_tracking_p50": (12.5, "ms"), "nan": (math.nan, "")})
        st.set_status(rid, "complete")
    with ResultsStore(db) as st:                     # reopen: everything persisted
        assert st.schema_version == SCHEMA_VERSION
        run = st.get_run(rid)
        assert run["config"] == cfg and run["scale"] == 0.5 and run["seed"] == 3
        assert run["status"] == "complete" and run["extra"] == {"note": "x"}
        assert run["versions"] == package_versions() and "numpy" in run["versions"]
        assert run["run_dir"] == str(tmp_path)
        m = st.metrics(rid)
        assert m["ate_rmse"] == (0.0421, "m") and m["nan"] == (None, "")
        assert st.metric_values("ate_rmse", policy="adaptslam") == [(rid, 0.0421)]
        assert st.runs(policy="random") == []
        # same run id again replaces the run and drops its old metrics
        st.add_run({"run_id": rid, "sequence": "V101", "policy": "random", "git_rev": None})
        assert st.metrics(rid) == {} and st.get_run(rid)["policy"] == "random"
        assert len(st.runs()) == 1


def test_bad_input_and_unknown_run(tmp_path: Path) -> None:
    with ResultsStore(tmp_path / "r.sqlite") as st:
        with pytest.raises(ValueError, match="status"):
            st.add_run({"status": "done"})
        with pytest.raises(ValueError, match="seed"):
            st.add_run({"seed": "three"})
        with pytest.raises(KeyError, match="no run"):
            st.add_metric("nope", "x", 1.0)
        with pytest.raises(KeyError):
            st.get_run("nope")
        with pytest.raises(ValueError, match="unknown run column"):
            st.runs(colour="red")


def test_schema_version_mismatch(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    ResultsStore(db).close()
    con = sqlite3.connect(db)
    con.execute("UPDATE schema_version SET version = 99")
    con.commit()
    con.close()
    with pytest.raises(ValueError, match="schema version 99"):
        ResultsStore(db)
