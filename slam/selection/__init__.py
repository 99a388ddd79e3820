"""Keyframe-selection policies (paper §VII–§VIII) behind one interface (base.py).

`get_policy(name, cfg)` with name in adaptslam, random, drop_oldest, orbbuf, bruteforce,
orbslam3; `LocalSelection`; `FIXED_RULE_ORBSLAM3`.
"""

from slam.selection.base import (
    FIXED_RULE_ORBSLAM3,
    POLICY_MODULES,
    LocalSelection,
    SelectionPolicy,
    get_policy,
)

__all__ = ["FIXED_RULE_ORBSLAM3", "POLICY_MODULES", "LocalSelection", "SelectionPolicy",
           "get_policy"]
