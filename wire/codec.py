"""Low-level msgpack codec helpers: bounded unpacking, numpy arrays as raw little-endian bytes.

An array on the wire is the map {"d": dtype string (e.g. "<u2"), "s": [shape...], "b": bytes}.
Every reader checks the dtype against the field's allowed dtype, the rank and each dimension
against the field's bounds, and that the byte length equals prod(shape) × itemsize.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np


class WireError(ValueError):
    """A message failed to decode or validate (names the field)."""


class WireVersionError(WireError):
    """A message carries an unknown schema version."""


MAX_MESSAGE_BYTES = 16 * 1024 * 1024  # hard cap for any message


def pack(obj: dict[str, Any]) -> bytes:
    """msgpack-encode a map (bin type for bytes, str for text)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(data: bytes) -> dict[str, Any]:
    """Decode msgpack bytes into a map, bounding every length; WireError on anything else."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"message: expected bytes, got {type(data).__name__}")
    n = len(data)
    if n == 0:
        raise WireError("message: empty")
    if n > MAX_MESSAGE_BYTES:
        raise WireError(f"message: {n} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        obj = msgpack.unpackb(
            bytes(data), raw=False, strict_map_key=True, use_list=True,
            max_bin_len=n, max_str_len=min(n, 1 << 20), max_array_len=min(n, 1 << 20),
            max_map_len=min(n, 1 << 16), max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, msgpack.OutOfData) as e:
        raise WireError(f"message: not valid msgpack ({type(e).__name__}: {e})") from None
    except Exception as e:  # any other decoder failure is still a bad message
        raise WireError(f"message: undecodable ({type(e).__name__})") from None
    if not isinstance(obj, dict):
        raise WireError(f"message: top level must be a map, got {type(obj).__name__}")
    return obj


def arr(a: np.ndarray, dtype: str) -> dict[str, Any]:
    """Array → wire map with the given little-endian dtype (converted if needed)."""
    b = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"d": dtype, "s": list(b.shape), "b": b.tobytes()}


def field(obj: dict[str, Any], name: str, where: str) -> Any:
    """obj[name] or WireError naming the missing field."""
    if name not in obj:
        raise WireError(f"{where}.{name}: missing")
    return obj[name]


def get_int(obj: dict[str, Any], name: str, where: str, lo: int, hi: int) -> int:
    """Integer field within [lo, hi]."""
    v = field(obj, name, where)
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(f"{where}.{name}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise WireError(f"{where}.{name}: {v} outside [{lo}, {hi}]")
    return v


def get_float(obj: dict[str, Any], name: str, where: str, lo: float, hi: float) -> float:
    """Finite number field within [lo, hi]."""
    v = field(obj, name, where)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError(f"{where}.{name}: expected a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise WireError(f"{where}.{name}: {v} outside [{lo}, {hi}] or not finite")
    return v


def get_str(obj: dict[str, Any], name: str, where: str, max_len: int = 256) -> str:
    """String field of at most max_len characters."""
    v = field(obj, name, where)
    if not isinstance(v, str):
        raise WireError(f"{where}.{name}: expected a string, got {type(v).__name__}")
    if len(v) > max_len:
        raise WireError(f"{where}.{name}: {len(v)} characters exceeds {max_len}")
    return v


def get_bool(obj: dict[str, Any], name: str, where: str) -> bool:
    """Boolean field."""
    v = field(obj, name, where)
    if not isinstance(v, bool):
        raise WireError(f"{where}.{name}: expected true/false, got {type(v).__name__}")
    return v


def get_arr(
    obj: dict[str, Any], name: str, where: str, dtype: str,
    shape: tuple[int | tuple[int, int], ...],
) -> np.ndarray:
    """Array field: dtype must equal `dtype`; shape entries are exact ints or (min, max)."""
    v = field(obj, name, where)
    w = f"{where}.{name}"
    if not isinstance(v, dict) or set(v) != {"d", "s", "b"}:
        raise WireError(f"{w}: expected an array map {{d, s, b}}")
    d, s, b = v["d"], v["s"], v["b"]
    if d != dtype:
        raise WireError(f"{w}: dtype {d!r}, expected {dtype!r}")
    if not isinstance(s, list) or len(s) != len(shape):
        raise WireError(f"{w}: shape {s!r} must have rank {len(shape)}")
    for i, (dim, want) in enumerate(zip(s, shape, strict=True)):
        if isinstance(dim, bool) or not isinstance(dim, int):
            raise WireError(f"{w}: shape[{i}] is not an integer")
        lo, hi = (want, want) if isinstance(want, int) else want
        if not lo <= dim <= hi:
            raise WireError(f"{w}: shape[{i}] = {dim} outside [{lo}, {hi}]")
    if not isinstance(b, bytes):
        raise WireError(f"{w}: data must be bytes")
    dt = np.dtype(dtype)
    expect = int(np.prod(s, dtype=np.int64)) * dt.itemsize
    if len(b) != expect:
        raise WireError(f"{w}: {len(b)} bytes, expected {expect} for shape {s}")
    return np.frombuffer(b, dtype=dt).reshape(s).astype(dt.newbyteorder("="), copy=True)


def check_pose(T: np.ndarray, w: str, tol: float = 1e-3) -> np.ndarray:
    """A 4×4 rigid transform: finite, bottom row [0 0 0 1], rotation orthonormal, det +1."""
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise WireError(f"{w}: pose must be a finite 4x4 matrix")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise WireError(f"{w}: pose bottom row must be [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.max(np.abs(R)) > 1.0 + tol:
        raise WireError(f"{w}: pose rotation entries exceed 1")
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or np.linalg.det(R) < 0:
        raise WireError(f"{w}: pose rotation is not orthonormal with det +1")
    if np.max(np.abs(T[:3, 3])) > 1e5:
        raise WireError(f"{w}: pose translation exceeds 1e5 m")
    return T
