"""The course loaders: IMU counts, VICON rotations and camera frames (pickle, npz or npy)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from core.data import Camera, RawImu, Vicon
from core.errors import DataError
from core.io._checks import (
    _camera_array_check,
    _check_count,
    _check_frames,
    _first_nonfinite_row,
    _imu_array_check,
    _keys,
    _numeric,
    _strictly_increasing,
    _time_range,
    _timestamps,
    _vicon_array_check,
)
from core.io._files import _read_container
from core.io._limits import MAX_IMU_SAMPLES_ENV, ROTATION_TOLERANCE, Limits


def _imu_from_object(source: str, obj: Any, limits: Limits) -> RawImu:
    if isinstance(obj, Mapping) and set(obj) == {"data"}:
        obj = obj["data"]
    if isinstance(obj, np.ndarray):
        data = _numeric(source, "the IMU array", obj)
        if data.ndim != 2 or data.shape[0] != 7:
            hint = "; transposed? expected (7, N)" if data.ndim == 2 and data.shape[1] == 7 else ""
            raise DataError(source, f"IMU array has shape {data.shape}; expected (7, N) "
                            f"(time + 6 ADC channels){hint}")
        n = data.shape[1]
        _check_count(source, "IMU recording", n, 2, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)
        raw_ts, raw_vals = data[0], data[1:]
        ts_name = "IMU time row"
    elif isinstance(obj, Mapping):
        _keys(source, obj, ("vals", "ts"), "IMU")
        raw_vals = _numeric(source, "'vals'", obj["vals"])
        if raw_vals.ndim != 2 or raw_vals.shape[0] != 6:
            raise DataError(source, f"'vals' has shape {raw_vals.shape}; expected (6, N)")
        n = raw_vals.shape[1]
        _check_count(source, "IMU recording", n, 2, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)
        raw_ts = obj["ts"]
        ts_name = "'ts'"
    else:
        raise DataError(source, f"IMU data is a {type(obj).__name__}; expected a (7, N) array "
                        "or a dict with 'vals' (6, N) and 'ts' (1, N)")
    ts = _timestamps(source, ts_name, raw_ts, n)
    counts = np.ascontiguousarray(np.asarray(raw_vals, dtype=np.float64).T)
    row = _first_nonfinite_row(counts)
    if row is not None:
        raise DataError(source, f"IMU counts are not finite (NaN or inf) at sample {row}")
    _strictly_increasing(source, ts_name, ts)
    return RawImu(source=source, ts=ts, counts=counts)


def load_imu(path: str | os.PathLike[str]) -> RawImu:
    """Load a course-format IMU recording.

    Accepts a pickle / ``.npy`` of a ``(7, N)`` float array (row 0 unix time in seconds, rows
    1-6 raw 10-bit ADC counts in file channel order), a dict ``{'vals': (6, N), 'ts': (1, N)}``
    in a pickle or ``.npz``, or an ``.npz`` with one ``(7, N)`` array under ``data``.

    Returns:
        RawImu with ``ts`` (N,) float64 seconds (strictly increasing, as in the file) and
        ``counts`` (N, 6) float64.

    Raises:
        DataError naming the file: missing / unreadable file, a ``.mat`` (use
        :func:`load_broad`), refused pickle, unknown or missing keys, wrong shape or dtype,
        fewer than 2 samples, NaN / inf (first bad sample index), duplicate or decreasing
        timestamps (index). SizeLimitError above the file-size or sample limits.
    """
    source = os.fspath(path)
    limits = Limits.from_env()
    obj = _read_container(source, "IMU", _imu_array_check(source, limits))
    return _imu_from_object(source, obj, limits)


def _vicon_from_object(source: str, obj: Any, limits: Limits) -> Vicon:
    if not isinstance(obj, Mapping):
        raise DataError(source, f"VICON data is a {type(obj).__name__}; expected a dict with "
                        "'rots' (3, 3, M) and 'ts' (1, M)")
    _keys(source, obj, ("rots", "ts"), "VICON")
    rots = _numeric(source, "'rots'", obj["rots"])
    if rots.ndim != 3 or rots.shape[:2] != (3, 3):
        raise DataError(source, f"'rots' has shape {rots.shape}; expected (3, 3, M)")
    m = rots.shape[2]
    _check_count(source, "VICON recording", m, 1, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)
    raw_ts = _numeric(source, "'ts'", obj["ts"])
    if raw_ts.ndim > 2 or (raw_ts.ndim == 2 and min(raw_ts.shape) != 1) or raw_ts.size != m:
        raise DataError(source, f"'ts' has shape {raw_ts.shape}; expected (1, {m}) to match "
                        f"{m} frames")
    ts = np.asarray(raw_ts, dtype=np.float64).reshape(m)
    _time_range(source, "'ts'", ts, finite_only=True)
    mats = np.moveaxis(np.asarray(rots, dtype=np.float64), 2, 0)  # (M, 3, 3)
    valid = np.isfinite(mats).all(axis=(1, 2)) & np.isfinite(ts)
    with np.errstate(all="ignore"):
        safe = np.where(valid[:, None, None], mats, np.eye(3))
        ortho = np.abs(np.einsum("mji,mjk->mik", safe, safe) - np.eye(3)).max(axis=(1, 2))
        valid &= (ortho <= ROTATION_TOLERANCE) & (np.linalg.det(safe) > 0)
    index = np.flatnonzero(valid)
    if index.size < 2:
        raise DataError(source, f"only {index.size} valid frame(s) of {m} (the others are NaN "
                        "or not rotation matrices); need at least 2")
    ts_kept = ts[index]
    _strictly_increasing(source, "'ts'", ts_kept, index)
    return Vicon(source=source, ts=ts_kept, rots=np.ascontiguousarray(mats[index]),
                 n_dropped=int(m - index.size))


def load_vicon(path: str | os.PathLike[str]) -> Vicon:
    """Load VICON (or any motion-capture) reference orientations.

    Accepts a dict ``{'rots': (3, 3, M), 'ts': (1, M)}`` (pickle or ``.npz``); ``rots`` are
    rotation matrices body -> world, ``ts`` seconds.

    Frames with NaN / inf entries or timestamps, or matrices that are not rotations
    (``max |R^T R - I| > 1e-3`` or ``det R <= 0``), are dropped and counted in ``n_dropped``.

    Returns:
        Vicon with ``ts`` (M',) strictly increasing and ``rots`` (M', 3, 3) float64.

    Raises:
        DataError naming the file: unreadable / refused file, wrong keys / shape / dtype,
        fewer than 2 valid frames, duplicate or decreasing timestamps among the kept frames
        (reported with the file's frame indices). SizeLimitError above the limits.
    """
    source = os.fspath(path)
    limits = Limits.from_env()
    obj = _read_container(source, "VICON", _vicon_array_check(source, limits))
    return _vicon_from_object(source, obj, limits)


def _camera_from_object(source: str, obj: Any, limits: Limits) -> Camera:
    if not isinstance(obj, Mapping):
        raise DataError(source, f"camera data is a {type(obj).__name__}; expected a dict with "
                        "'cam' uint8 (H, W, 3, K) and 'ts' (1, K)")
    _keys(source, obj, ("cam", "ts"), "camera")
    cam = obj["cam"]
    if not isinstance(cam, np.ndarray):
        raise DataError(source, f"'cam' is a {type(cam).__name__}, expected a uint8 array")
    if cam.dtype != np.uint8:
        raise DataError(source, f"'cam' has dtype {cam.dtype}; expected uint8 RGB")
    if cam.ndim != 4 or cam.shape[2] != 3 or cam.shape[0] == 0 or cam.shape[1] == 0:
        raise DataError(source, f"'cam' has shape {cam.shape}; expected (H, W, 3, K)")
    k = cam.shape[3]
    if k == 0:
        raise DataError(source, "'cam' has no frames (K = 0)")
    _check_frames(source, k, limits)
    ts = _timestamps(source, "'ts'", obj["ts"], k)
    _strictly_increasing(source, "'ts'", ts)
    return Camera(source=source, ts=ts, frames=np.moveaxis(cam, 3, 0))


def load_camera(path: str | os.PathLike[str]) -> Camera:
    """Load camera frames.

    Accepts a dict ``{'cam': uint8 (H, W, 3, K), 'ts': (1, K)}`` (pickle or ``.npz``).

    Returns:
        Camera with ``ts`` (K,) float64 seconds (strictly increasing) and ``frames``
        (K, H, W, 3) uint8 RGB: a zero-copy ``np.moveaxis`` view of the file's array.

    Raises:
        DataError naming the file: wrong keys, dtype (not uint8), shape, K mismatch between
        ``cam`` and ``ts``, non-finite or non-increasing timestamps. SizeLimitError above the
        file-size or frame-count limits.
    """
    source = os.fspath(path)
    limits = Limits.from_env()
    obj = _read_container(source, "camera", _camera_array_check(source, limits))
    return _camera_from_object(source, obj, limits)
