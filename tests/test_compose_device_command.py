"""The device container's command (compose.yaml) realises the run's policy as both the
local-map and the upload policy: `--policy` alone sets only run.policy, so every compose run
(Fig. 6, make run-trace) uploaded with AdaptSLAM whatever POLICY said."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from adaptslam.config import config_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _device_argv(env: dict[str, str]) -> list[str]:
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text(encoding="utf-8"))
    cmd = doc["services"]["device"]["command"]

    def sub(a: str) -> str:       # ${VAR:-default} as compose substitutes it
        return re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: env.get(m[1], m[2]), str(a))

    return [sub(a) for a in cmd]


def test_compose_device_uploads_with_the_run_policy() -> None:
    argv = _device_argv({"ADAPTSLAM_POLICY": "random", "ADAPTSLAM_SEED": "3"})
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    ov = [s for s in sets if s.startswith(("upload.", "run.", "link.", "selection."))]
    i = argv.index("--policy")
    ov.append(f"run.policy={argv[i + 1]}")
    cfg = config_from_dict({}, ov)
    assert cfg.run.policy == "random" and cfg.upload.policy == "random"
    assert cfg.run.seed == 3 and cfg.selection.seed == 3      # the trial's seed, not always 0


def test_in_process_path_uploads_with_the_run_policy(tmp_path: Path) -> None:
    """run-trace.sh's NO_DOCKER path: the `adaptslam run` it issues sets upload.policy too
    (the binaries are recorders here; the real run is the smoke test's job)."""
    import os
    import subprocess

    log = tmp_path / "argv.log"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in ("adaptslam", "python"):
        exe = bin_dir / name
        exe.write_text(f'#!/bin/sh\necho "{name} $*" >> "{log}"\n')
        exe.chmod(0o755)
    env = dict(os.environ, NO_DOCKER="1", ADAPTSLAM_BIN=str(bin_dir), SEED="2",
               ADAPTSLAM_RESULTS=str(tmp_path / "results"), RUN_ID="t")
    p = subprocess.run(["scripts/run-trace.sh", "foot1", "V102", "orbbuf", "stereo"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    run = next(ln.split()[1:] for ln in log.read_text().splitlines()
               if ln.startswith("adaptslam run "))
    ov = [run[i + 1] for i, a in enumerate(run) if a == "--set"]
    ov.append(f"run.policy={run[run.index('--policy') + 1]}")
    cfg = config_from_dict({}, ov)
    assert cfg.run.policy == "orbbuf" and cfg.upload.policy == "orbbuf"
    assert cfg.run.seed == 2 and cfg.selection.seed == 2
