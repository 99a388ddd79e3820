"""Selection presets: named sets of `SelectionConfig` overrides.

`authors-code` reproduces, as far as our config can express it, the values of the authors'
released code (i3tyc/AdaptSLAM, simulator tree "Sim AdaptSLAM"; DESIGN §3), which differ from
the paper (our defaults follow the paper):

| paper (default here)           | authors' code                   | override               |
|--------------------------------|---------------------------------|------------------------|
| beam H = 5                     | KeepNum = 5                     | H = 5                  |
| l_thr = 30 (beam → greedy)     | no l_thr: the beam is kept      | l_thr = 1_000_000      |
| IMU edge weight 500            | IMU weights as ratios 25/50     | imu_weight = 50.0      |
| V-SLAM l_loc = 10, l_f = 9     | LocalMapSize 10, LocalAnchor 9  | l_loc/l_f_stereo 10/9  |
| VI-SLAM l_f = 10               | maxFixKF = 10                   | l_f_inertial = 10      |
| Cholesky log det, Alg. 3 reuse | dense float determinant         | reuse = "off"          |

Not expressible in SelectionConfig (left to the upload/run configuration): the authors' upload
budget is a keyframe count (N/8 + 1) rather than bytes, and their global (upload) selection is
disabled. The IMU ratio is 25 or 50 depending on the code path; 50 is used here (override
`selection.imu_weight=25` for the other).
"""

from __future__ import annotations

import json
from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "authors-code": {
        "H": 5,
        "l_thr": 1_000_000,
        "imu_weight": 50.0,
        "l_loc_stereo": 10,
        "l_f_stereo": 9,
        "l_f_inertial": 10,
        "reuse": "off",
    },
}


def preset_overrides(name: str) -> dict[str, Any]:
    """SelectionConfig field overrides of preset `name` (a copy). ValueError if unknown."""
    if name not in PRESETS:
        raise ValueError(f"unknown selection preset {name!r}; expected one of {sorted(PRESETS)}")
    return dict(PRESETS[name])


def authors_code() -> dict[str, Any]:
    """Overrides reproducing the authors' released-code values (module docstring)."""
    return preset_overrides("authors-code")


def as_cli_overrides(name: str) -> list[str]:
    """The preset as `selection.<field>=<value>` strings for adaptslam.config.load_config
    (strings are quoted: the override parser reads values as YAML, where bare off = false)."""
    return [f"selection.{k}={json.dumps(v)}" for k, v in preset_overrides(name).items()]
