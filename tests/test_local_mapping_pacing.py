"""Paced local mapping (run.paced_mapping): at slowed playback the mapper counts as busy for
its wall time × busy_stretch, so the keyframe rule (insert when mapping is idle) sees a 1×
device's cadence. The lower bounds are guaranteed by the sleeps; the upper one is generous."""

from __future__ import annotations

import time

import numpy as np
import pytest

from slam.local_mapping import LocalMapper, LocalMapStats


def _mapper(stretch: float, work_s: float) -> LocalMapper:
    m = LocalMapper(None, None, np.eye(4), None, None, 10, 9, ba_process=False, fusion=False)

    def process(kf_id: int) -> LocalMapStats:      # stands in for selection + local BA
        time.sleep(work_s)
        return LocalMapStats(kf_id)

    m.process = process            # type: ignore[method-assign]
    m.busy_stretch = stretch
    m.start()
    return m


def _idle_after_submit(m: LocalMapper) -> float:
    t0 = time.monotonic()
    m.submit(1)
    assert m.wait_idle(10.0)
    return time.monotonic() - t0


def test_stretched_mapper_stays_busy_for_its_scaled_time() -> None:
    fast, paced = _mapper(1.0, 0.1), _mapper(10.0, 0.1)
    try:
        t_fast = _idle_after_submit(fast)
        t_paced = _idle_after_submit(paced)
        assert 0.1 <= t_fast < 0.6, t_fast
        assert t_paced >= 1.0, t_paced              # 0.1 s of work counted as 1.0 s
        assert len(paced.stats) == 1 and not paced.errors
    finally:
        fast.stop()
        paced.stop()


@pytest.mark.integration
def test_device_run_paces_mapping_only_when_asked(tmp_path) -> None:
    """A real (short) paced device run at half speed: the stretch is 1 / time_scale = 2 with
    run.paced_mapping, 1 without."""
    import json
    import subprocess
    import sys

    for paced, want in ((True, 2.0), (False, 1.0)):
        out = tmp_path / str(paced)
        p = subprocess.run([sys.executable, "-m", "adaptslam.cli", "run", "--sequence",
                            "euroc-micro", "--realtime", "--time-scale", "0.5", "--max-frames",
                            "20", "--out", str(out), "--set", f"run.paced_mapping={paced}"],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["local_mapping"]["busy_stretch"] == want and s["processed"] > 0
