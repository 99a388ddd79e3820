"""device.bench helpers (the full benchmark runs under `make bench`, not here)."""

from __future__ import annotations

import pytest

from device.bench import _mean_jaccard


def test_kloc_overlap_is_mean_jaccard_over_shared_keyframes() -> None:
    a = {1: frozenset({1, 2, 3}), 2: frozenset({4, 5}), 3: frozenset({9})}
    ref = {"sets": {1: frozenset({2, 3, 4}), 2: frozenset({4, 5})}}
    assert _mean_jaccard(a, ref) == pytest.approx((2 / 4 + 1.0) / 2)   # kf 3 not shared
    assert _mean_jaccard(a, {"sets": a}) == 1.0
    assert _mean_jaccard(a, {}) is None
