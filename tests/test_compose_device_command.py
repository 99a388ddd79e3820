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
    argv = _device_argv({"ADAPTSLAM_POLICY": "random"})
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    ov = [s for s in sets if s.startswith(("upload.", "run.", "link."))]
    i = argv.index("--policy")
    ov.append(f"run.policy={argv[i + 1]}")
    cfg = config_from_dict({}, ov)
    assert cfg.run.policy == "random" and cfg.upload.policy == "random"
