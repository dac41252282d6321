"""Validation helpers shared by the loaders: required keys, numeric arrays, count limits,
per-array header checks (IMU, VICON, camera) and timestamps (finite, in range, increasing)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from core.errors import DataError, SizeLimitError
from core.io._files import _plain
from core.io._limits import MAX_ABS_TIME, MAX_CAMERA_FRAMES_ENV, MAX_IMU_SAMPLES_ENV, Limits
from core.safe_pickle import (
    ArrayCheck,
)

# ----------------------------------------------------------------------------- validation


def _keys(source: str, obj: Mapping[Any, Any], required: Iterable[str], what: str) -> None:
    required = list(required)
    unknown = [k for k in obj if k not in required]
    missing = [k for k in required if k not in obj]
    expected = " and ".join(repr(k) for k in required)
    if unknown:
        names = ", ".join(repr(_plain(k)) for k in unknown[:5])
        names += " ..." if len(unknown) > 5 else ""
        raise DataError(source, f"unknown key(s) {names} in the {what} dict (expected {expected})")
    if missing:
        raise DataError(source, f"missing key(s) {', '.join(map(repr, missing))} in the {what} "
                        f"dict (expected {expected})")


def _numeric(source: str, name: str, value: Any, *, kinds: str = "iuf") -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise DataError(source, f"{name} is a {type(value).__name__}, expected a numeric array")
    if value.dtype.kind not in kinds:
        raise DataError(source, f"{name} has dtype {value.dtype}, expected a numeric array")
    return value


def _check_count(source: str, name: str, n: int, minimum: int, limit: int, env: str) -> None:
    if n == 0:
        raise DataError(source, f"{name} is empty (no samples)")
    if n < minimum:
        raise DataError(source, f"{name} has only {n} sample(s); need at least {minimum}")
    _check_limit(source, name, n, limit, env)


def _check_limit(source: str, name: str, n: int, limit: int, env: str) -> None:
    if n > limit:
        raise SizeLimitError(source, f"{name} has {n} samples, above the limit of {limit} "
                             f"(set {env} to raise it)")


# Limits checked on each array's header, before its data is read (the pickle / npz / npy
# readers call these with the dict key and the shape); the checks after loading stay.


def _imu_array_check(source: str, limits: Limits) -> ArrayCheck:
    """Refuse an IMU array with more than ``max_imu_samples`` samples: a (7, N) / (6, N) /
    (1, N) / (N, 1) array has N = its longer side, any other array N = its size."""

    def check(key: str | None, shape: tuple[int, ...], dtype: Any) -> None:
        if key not in (None, "data", "vals", "ts"):
            return
        n = max(shape) if len(shape) == 2 and min(shape) <= 7 else math.prod(shape)
        _check_limit(source, "IMU recording", n, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)

    return check


def _vicon_array_check(source: str, limits: Limits) -> ArrayCheck:
    """Refuse VICON ``rots`` (3, 3, M) / ``ts`` with M above ``max_imu_samples``."""

    def check(key: str | None, shape: tuple[int, ...], dtype: Any) -> None:
        if key == "rots" and len(shape) == 3:
            m = shape[2]
        elif key == "ts":
            m = math.prod(shape)
        else:
            return
        _check_limit(source, "VICON recording", m, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)

    return check


def _camera_array_check(source: str, limits: Limits) -> ArrayCheck:
    """Refuse ``cam`` (H, W, 3, K) / ``ts`` with K above ``max_camera_frames``."""

    def check(key: str | None, shape: tuple[int, ...], dtype: Any) -> None:
        if key == "cam" and len(shape) == 4:
            k = shape[3]
        elif key == "ts":
            k = math.prod(shape)
        else:
            return
        _check_frames(source, k, limits)

    return check


def _check_frames(source: str, k: int, limits: Limits) -> None:
    if k > limits.max_camera_frames:
        raise SizeLimitError(source, f"{k} camera frames, above the limit of "
                             f"{limits.max_camera_frames} (set {MAX_CAMERA_FRAMES_ENV} to raise "
                             "it)")


def _timestamps(source: str, name: str, value: Any, n: int) -> np.ndarray:
    """(n,) float64 from a (1, n), (n, 1) or (n,) numeric array; finite (no order check)."""
    arr = _numeric(source, name, value)
    if arr.ndim > 2 or (arr.ndim == 2 and min(arr.shape) != 1) or arr.size != n:
        raise DataError(source, f"{name} has shape {arr.shape}; expected (1, {n}) to match "
                        f"{n} samples")
    ts = np.asarray(arr, dtype=np.float64).reshape(n)
    bad = np.flatnonzero(~np.isfinite(ts))
    if bad.size:
        raise DataError(source, f"{name} is not finite (NaN or inf) at sample {bad[0]}")
    _time_range(source, name, ts)
    return ts


def _time_range(source: str, name: str, ts: np.ndarray, finite_only: bool = False) -> None:
    t = ts[np.isfinite(ts)] if finite_only else ts
    big = np.flatnonzero(np.abs(t) > MAX_ABS_TIME)
    if big.size:
        raise DataError(source, f"{name} has |t| = {abs(t[big[0]]):.3g} s at sample {big[0]}, "
                        f"above {MAX_ABS_TIME:.0e} s; timestamps must be seconds (ms / us / ns?)")


def _strictly_increasing(source: str, name: str, ts: np.ndarray,
                         index: np.ndarray | None = None) -> None:
    bad = np.flatnonzero(~(np.diff(ts) > 0))
    if bad.size:
        i = int(bad[0])
        a, b = (i, i + 1) if index is None else (int(index[i]), int(index[i + 1]))
        kind = "duplicate" if ts[i + 1] == ts[i] else "decreasing"
        raise DataError(source, f"{name} not strictly increasing: sample {b} "
                        f"({_plain(ts[i + 1])!r}) after sample {a} ({_plain(ts[i])!r}) "
                        f"({kind} timestamp)")


def _first_nonfinite_row(arr: np.ndarray) -> int | None:
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    return int(bad[0]) if bad.size else None
