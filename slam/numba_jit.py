"""The one switch for the compiled kernels (slam.track_kernels, slam.selection.kernel_core):
`njit` = `numba.njit(cache=True, nogil=True, error_model="numpy")`, or the identity when numba
cannot be imported or ADAPTSLAM_NO_NUMBA is set; `AVAILABLE` says which (callers then use
their numpy paths)."""

from __future__ import annotations

import os

try:
    if os.environ.get("ADAPTSLAM_NO_NUMBA"):
        raise ImportError("ADAPTSLAM_NO_NUMBA set")
    import numba

    njit = numba.njit(cache=True, nogil=True, error_model="numpy")
    AVAILABLE = True
except ImportError:   # pragma: no cover - exercised by the fallback tests via the env var
    AVAILABLE = False

    def njit(f):      # type: ignore[no-redef]
        return f
