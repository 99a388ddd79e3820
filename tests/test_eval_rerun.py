"""run.rrd: written from a synthetic telemetry stream, opens with the rerun SDK and the CLI,
holds every entity the blueprint names plus the blueprint itself."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from eval_fixtures import euroc_groundtruth

from evaluation.rerun_log import BLUEPRINT_ENTITIES, RunRecorder
from evaluation.synthetic import synthetic_telemetry


def _write(path: Path, batched: bool) -> None:
    gt = euroc_groundtruth("V1_01_easy")
    recs = synthetic_telemetry(gt, duration_s=20.0, seed=1, lost_frames=(50, 60))
    img = np.random.default_rng(0).integers(0, 255, (480, 752), dtype=np.uint8)
    with RunRecorder(path, gt=gt) as rec:
        def extras(r) -> None:
            f = int(r.payload["frame"])
            rec.log_image(f, r.wall_time_s, r.seq_time_s, img)
            if f % 100 == 0:
                rec.log_map_points(f, r.wall_time_s,
                                   np.random.default_rng(f).normal(0, 3, (9000, 3)))
        if batched:
            assert rec.log_records(recs, on_pose=extras) == 0
        else:
            for r in recs:
                rec.log_record(r)
                if r.kind == "pose":
                    extras(r)
    assert path.is_file() and not path.with_name(f".{path.name}.tmp").exists()


def test_rrd_opens_and_holds_blueprint_entities(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    for batched in (True, False):
        path = tmp_path / f"run-{batched}.rrd"
        _write(path, batched)
        reader = RrdReader(str(path))
        assert reader.recordings() and reader.blueprints()
        store = reader.store()
        entities = {str(e).lstrip("/") for e in store.schema().entity_paths()}
        temporal = {line.split()[0].lstrip("/") for line in str(store.summary()).splitlines()
                    if "static=False" in line and "rows=0 " not in line}
        missing = [e for e in (*BLUEPRINT_ENTITIES, "world/map_points")
                   if e not in entities or e not in temporal]
        assert not missing, f"missing entities {missing} in {sorted(entities)}"
        for line in str(store.summary()).splitlines():
            if "static=False" in line:
                assert "'frame'" in line and "'wall_time'" in line, line
        assert path.stat().st_size < 20e6
    rerun = Path(sys.executable).with_name("rerun")
    out = subprocess.run([str(rerun), "rrd", "stats", str(path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "num_entity_paths" in out.stdout
