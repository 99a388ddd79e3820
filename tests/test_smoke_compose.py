"""CI smoke of the containerised testbed (issue 8): `scripts/run-trace.sh foot3 euroc-micro`.

One compose run — evaluation, netem (foot3, the trace with an outage at 1.8 s, time-scale
0.1 so the device keeps up), edge, device — checked end to end: every service was healthy,
the device's keyframes were uploaded and all acknowledged, ATE is finite and ≤ 0.1 m, the
report and the .rrd were written, the data crossed netem (its shaped interface's TCP payload
bytes match the device's Zenoh bytes within 5 %, no trace interval carried more than the
capacity + 5 %, and neither did any 1-s window of netem's egress counters, sampled
independently), and nothing is left running. Without Docker the test runs the in-process
path instead, checks it, and then skips with the reason — never a silent pass.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evaluation.metrics import uplink_counters

pytestmark = [pytest.mark.docker, pytest.mark.slow]
PROJECT = Path(__file__).resolve().parent.parent
SMOKE_ENV = {"LINK_SCALE": "0.1", "TIME_SCALE": "0.1", "RUN_TIMEOUT_S": "900"}


def docker_unavailable() -> str | None:
    """Why the container path cannot run here, or None."""
    if os.environ.get("NO_DOCKER") == "1":
        return "NO_DOCKER=1"
    if not shutil.which("docker"):
        return "docker is not installed"
    if subprocess.run(["docker", "info"], capture_output=True).returncode != 0:
        return "the Docker engine is not reachable"
    v2 = subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
    if not v2 and not shutil.which("docker-compose"):
        return "no docker compose"
    if os.geteuid() != 0:
        return "building the base image needs root (debootstrap)"
    return None


def run_trace(results: Path, run_id: str, extra_env: dict[str, str]) -> tuple[int, str]:
    """Run scripts/run-trace.sh (output streamed to the test log) and return (rc, output)."""
    env = dict(os.environ, ADAPTSLAM_RESULTS=str(results), RUN_ID=run_id)
    env.update(SMOKE_ENV)
    env.update(extra_env)
    p = subprocess.Popen(["scripts/run-trace.sh", "foot3", "euroc-micro", "adaptslam", "stereo"],
                         cwd=PROJECT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines = []
    assert p.stdout is not None
    for line in p.stdout:
        sys.stdout.write(line)
        lines.append(line)
    return p.wait(timeout=60), "".join(lines)


def check_run_outputs(run_dir: Path) -> dict:
    """Assertions shared by both paths; returns the device summary."""
    assert not (run_dir / "INCOMPLETE").exists(), (run_dir / "INCOMPLETE").read_text()
    assert (run_dir / "report.md").stat().st_size > 0
    assert (run_dir / "run.rrd").stat().st_size > 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    ate = metrics["ate_rmse"]["value"]
    assert ate is not None and math.isfinite(ate) and ate <= 0.1, f"ATE {ate}"
    summary = json.loads((run_dir / "device" / "summary.json").read_text())
    link = uplink_counters(summary)
    assert link["uploaded"] > 0, link
    assert link["in_flight"] == 0 and link["acks"] >= link["uploaded"], link
    return summary


@pytest.mark.timeout(2700)   # a cold first run builds the images (≈ 10–15 min here)
def test_smoke_compose(tmp_path: Path) -> None:
    reason = docker_unavailable()
    run_id = f"smoke-{time.strftime('%Y%m%d-%H%M%S')}"
    if reason:
        print(f"\ndocker smoke: {reason}; running the in-process path instead")
        # in process the sequence plays as fast as it computes: no time-scale needed
        rc, out = run_trace(tmp_path, run_id, {"NO_DOCKER": "1", "TIME_SCALE": "1"})
        assert rc == 0, out[-2000:]
        check_run_outputs(tmp_path / run_id)
        pytest.skip(f"Docker unavailable ({reason}): the in-process path ran and passed instead")
    t0 = time.monotonic()
    rc, out = run_trace(tmp_path, run_id, {})
    print(f"\ndocker smoke: run-trace took {time.monotonic() - t0:.0f} s (images included)")
    run_dir = tmp_path / run_id
    assert rc == 0, out[-3000:]
    stack = json.loads((run_dir / "stack.json").read_text())
    assert stack["status"] == "complete", stack.get("failure")
    assert stack["all_healthy"], stack["health_seen"]
    assert stack["exit_codes"] == {"device": 0, "edge": 0, "netem": 0, "evaluation": 0}, stack
    check_run_outputs(run_dir)
    # the data really crossed netem, shaped (issue 8 item 4)
    pc = stack["path_check"]
    assert pc["device_zenoh_bytes"] and pc["device_zenoh_bytes"] > 0, pc
    assert abs(pc["bytes_ratio"] - 1.0) <= 0.05, pc
    assert pc["capacity_intervals_checked"] > 0 and pc["capacity_violations"] == 0, pc
    assert pc["per_second"].get("violations", 0) == 0, pc
    # nothing left running
    label = f"label=com.docker.compose.project={stack['project']}"
    ps = subprocess.run(["docker", "ps", "-aq", "--filter", label], capture_output=True,
                        text=True, check=True).stdout.split()
    nets = subprocess.run(["docker", "network", "ls", "-q", "--filter", label],
                          capture_output=True, text=True, check=True).stdout.split()
    assert ps == [] and nets == [], (ps, nets)


@pytest.mark.timeout(900)
def test_compose_path_probe_saturated(tmp_path: Path) -> None:
    """The same stack with docker/compose.probe.yaml: the device saturates the shaped uplink
    with Zenoh BLOCK (50 × 40 kB), so the capacity check is exercised where it binds."""
    reason = docker_unavailable()
    if reason:
        pytest.skip(f"Docker unavailable ({reason}); the smoke above ran the in-process path")
    run_id = f"probe-{time.strftime('%Y%m%d-%H%M%S')}"
    rc, out = run_trace(tmp_path, run_id, {"PROBE": "1", "TIME_SCALE": "1",
                                           "LINK_SCALE": "0.1"})
    assert rc == 0, out[-3000:]
    stack = json.loads((tmp_path / run_id / "stack.json").read_text())
    assert stack["all_healthy"], stack["health_seen"]
    recv = json.loads((tmp_path / run_id / "probe-recv.json").read_text())
    assert recv["complete"] and recv["messages"] == 50, recv
    pc = stack["path_check"]
    assert abs(pc["bytes_ratio"] - 1.0) <= 0.05, pc
    assert pc["busy_intervals"] >= 2, pc            # the link really was the bottleneck
    assert pc["capacity_violations"] == 0, pc
    # independent 1-s samples of netem's egress counters vs the capacity it applied
    assert pc["per_second"]["windows"] >= 3 and pc["per_second"]["violations"] == 0, pc
    assert stack["left_running"] == [], stack["left_running"]
