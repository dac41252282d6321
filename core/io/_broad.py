"""BROAD trials (MATLAB v5 ``.mat``): detection, loading with validation, and the loader of
an IMU file of any supported kind."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from core.data import BroadTrial, ImuSamples, RawImu
from core.errors import DataError, SizeLimitError
from core.io._checks import _check_count, _first_nonfinite_row, _numeric
from core.io._course import load_imu
from core.io._files import _kind_of_head, _plain, _short, file_kind
from core.io._limits import BROAD_GRAVITY, MAX_IMU_SAMPLES_ENV, Limits
from core.safe_pickle import (
    MAX_FILE_BYTES_ENV,
)

# ----------------------------------------------------------------------------- BROAD

_BROAD_FIELDS = ("imu_gyr", "imu_acc", "opt_quat", "movement", "sampling_rate")


def is_broad(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` looks like a BROAD trial: a MATLAB ``.mat`` file (by suffix or by its
    header). Never raises; a missing or unreadable file is simply False unless named ``.mat``."""
    p = Path(path)
    if p.suffix.lower() == ".mat":
        return True
    try:
        with open(p, "rb") as fh:
            head = fh.read(520)
    except OSError:
        return False
    return _kind_of_head(head) == "mat"


def _mat_info_text(value: Any) -> str:
    try:
        if isinstance(value, np.ndarray) and value.dtype.kind in "US":
            return " ".join(str(v) for v in value.ravel())[:10_000]
    except Exception:  # noqa: BLE001 - info is optional free text
        pass
    return ""


def load_broad(path: str | os.PathLike[str]) -> BroadTrial:
    """Load one BROAD trial (MATLAB v5 ``.mat``, read with ``scipy.io.loadmat``).

    Fields used: ``imu_gyr`` (N, 3) rad/s, ``imu_acc`` (N, 3) m/s^2 (divided by
    :data:`BROAD_GRAVITY` = 9.81 to give g), ``opt_quat`` (N, 4) reference (w, x, y, z) sensor ->
    ENU, ``movement`` (N, 1), ``sampling_rate`` (Hz), ``info`` (optional text). Others (e.g.
    ``imu_mag``, ``opt_pos``) are not read.

    Returns:
        BroadTrial whose ``samples`` have ``ts = arange(N) / rate`` seconds, gyro in rad/s and
        acc in g (``gyro_saturated`` None: unknown, ``static_end`` 0: not detected here);
        ``ref_quat`` rows that are not finite are NaN (dropouts), the others renormalised;
        ``movement`` (N,) bool.

    Raises:
        DataError naming the file: not a MATLAB v5 file, missing fields, wrong shapes,
        non-finite IMU samples (first bad index), a bad sampling rate, reference quaternions far
        from unit norm. SizeLimitError above the file-size or sample limits.
    """
    source = os.fspath(path)
    limits = Limits.from_env()
    listing = _broad_listing(source, limits)
    mat = _read_mat(source, [*_BROAD_FIELDS, *(["info"] if "info" in listing else [])])
    gyr, acc, quat, move = _broad_arrays(source, mat, limits)
    rate = _broad_rate(source, mat["sampling_rate"])
    gyro, acc_g, move_f = _broad_imu_values(source, gyr, acc, move)
    n = gyro.shape[0]
    ref = _broad_reference(source, quat)
    ts = np.arange(n, dtype=np.float64) / rate
    samples = ImuSamples(source=source, ts=ts, gyro=gyro, acc=acc_g, gyro_saturated=None,
                         static_end=0)
    return BroadTrial(source=source, samples=samples, ref_quat=ref, movement=move_f != 0,
                      rate_hz=rate, info=_mat_info_text(mat.get("info")))


def _broad_listing(source: str, limits: Limits) -> dict[str, tuple[int, ...]]:
    """The variables of a MATLAB v5 file by name -> declared shape, read from its headers
    (``scipy.io.whosmat``) before any data: DataError if it is not a BROAD trial,
    SizeLimitError if the BROAD fields declare more than the file-size or sample limits."""
    import scipy.io

    kind = file_kind(source)
    if kind == "hdf5":
        raise DataError(source, "MATLAB v7.3 (HDF5) files are not supported; save with -v7")
    if kind != "mat":
        raise DataError(source, "not a MATLAB .mat file (expected a BROAD trial)")
    try:
        listing = {name: shape for name, shape, _cls in scipy.io.whosmat(source)}
    except Exception as err:  # noqa: BLE001 - any parse error of a hostile file
        raise DataError(source, f"not a readable .mat file ({type(err).__name__}: "
                        f"{_short(err)})") from None
    missing = [f for f in _BROAD_FIELDS if f not in listing]
    if missing:
        raise DataError(source, f"missing field(s) {', '.join(missing)} (not a BROAD trial?)")
    declared = sum(int(np.prod(listing[f], dtype=np.float64)) * 8 for f in _BROAD_FIELDS)
    if declared > limits.max_file_bytes:
        raise SizeLimitError(source, f"fields declare {declared} bytes, above the limit of "
                             f"{limits.max_file_bytes} bytes (set {MAX_FILE_BYTES_ENV})")
    n_declared = listing["imu_gyr"][0] if len(listing["imu_gyr"]) else 0
    if n_declared > limits.max_imu_samples:
        raise SizeLimitError(source, f"{n_declared} samples, above the limit of "
                             f"{limits.max_imu_samples} (set {MAX_IMU_SAMPLES_ENV})")
    return listing


def _read_mat(source: str, names: list[str]) -> dict[str, Any]:
    """The named variables of a MATLAB v5 file (``scipy.io.loadmat``); DataError if it cannot
    be parsed or lacks a BROAD field, SizeLimitError on running out of memory."""
    import scipy.io

    try:
        mat = scipy.io.loadmat(source, variable_names=names)
    except MemoryError:
        raise SizeLimitError(source, "not enough memory to load this file") from None
    except Exception as err:  # noqa: BLE001 - any parse error of a hostile file
        raise DataError(source, f"not a readable .mat file ({type(err).__name__}: "
                        f"{_short(err)})") from None
    for f in _BROAD_FIELDS:
        if f not in mat:
            raise DataError(source, f"missing field {f}")
    return mat


def _broad_arrays(
    source: str, mat: dict[str, Any], limits: Limits
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The BROAD arrays ``imu_gyr`` (N, 3), ``imu_acc`` (N, 3), ``opt_quat`` (N, 4) and
    ``movement`` (N, 1) or (N,), numeric and of matching shapes (DataError otherwise; N within
    the sample limit)."""
    gyr = _numeric(source, "imu_gyr", mat["imu_gyr"])
    if gyr.ndim != 2 or gyr.shape[1] != 3:
        raise DataError(source, f"imu_gyr has shape {gyr.shape}; expected (N, 3)")
    n = gyr.shape[0]
    _check_count(source, "imu_gyr", n, 2, limits.max_imu_samples, MAX_IMU_SAMPLES_ENV)
    acc = _numeric(source, "imu_acc", mat["imu_acc"])
    if acc.shape != (n, 3):
        raise DataError(source, f"imu_acc has shape {acc.shape}; expected ({n}, 3)")
    quat = _numeric(source, "opt_quat", mat["opt_quat"])
    if quat.shape != (n, 4):
        raise DataError(source, f"opt_quat has shape {quat.shape}; expected ({n}, 4)")
    move = _numeric(source, "movement", mat["movement"], kinds="biuf")
    if move.size != n or (move.ndim == 2 and min(move.shape) != 1) or move.ndim > 2:
        raise DataError(source, f"movement has shape {move.shape}; expected ({n}, 1)")
    return gyr, acc, quat, move


def _broad_imu_values(
    source: str, gyr: np.ndarray, acc: np.ndarray, move: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gyro (N, 3) rad/s, accelerometer (N, 3) in g (m/s^2 / :data:`BROAD_GRAVITY`) and
    movement (N,) as float64, all finite (DataError naming the field and the first bad sample
    otherwise)."""
    gyro = np.asarray(gyr, dtype=np.float64)
    acc_g = np.asarray(acc, dtype=np.float64) / BROAD_GRAVITY
    for name, arr in (("imu_gyr", gyro), ("imu_acc", acc_g)):
        row = _first_nonfinite_row(arr)
        if row is not None:
            raise DataError(source, f"{name} is not finite (NaN or inf) at sample {row}")
    move_f = np.asarray(move, dtype=np.float64).reshape(gyro.shape[0])
    if not np.isfinite(move_f).all():
        raise DataError(source, "movement has NaN / inf values")
    return gyro, acc_g, move_f


def _broad_rate(source: str, value: Any) -> float:
    """The trial's sampling rate in Hz: one finite positive number, else DataError."""
    rate_arr = _numeric(source, "sampling_rate", value)
    rate = float(rate_arr.ravel()[0]) if rate_arr.size == 1 else float("nan")
    if not (np.isfinite(rate) and rate > 0):
        values = [_plain(v) for v in rate_arr.ravel()[:4]]
        shown = ", ".join(map(repr, values)) + (", ..." if rate_arr.size > 4 else "")
        shown = _short(ValueError(f"[{shown}]"), 60)
        raise DataError(source, f"sampling_rate must be one positive number, got {shown}")
    return rate


def _broad_reference(source: str, quat: np.ndarray) -> np.ndarray:
    """(N, 4) reference quaternions (w, x, y, z): rows that are not finite become NaN
    (dropouts), the others are renormalised; DataError on a row far from unit norm."""
    ref = np.array(quat, dtype=np.float64)
    ok = np.isfinite(ref).all(axis=1)
    ref[~ok] = np.nan
    norms = np.linalg.norm(ref[ok], axis=1)
    far = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if far.size:
        raise DataError(source, f"opt_quat row {int(np.flatnonzero(ok)[far[0]])} has norm "
                        f"{norms[far[0]]:.6g}; expected unit quaternions (or NaN dropouts)")
    ref[ok] /= norms[:, None]
    return ref


def load_imu_any(path: str | os.PathLike[str]) -> RawImu | BroadTrial:
    """Load an IMU file of any supported kind: a BROAD ``.mat`` trial (by content or suffix)
    -> :class:`BroadTrial`, anything else -> :func:`load_imu` (:class:`RawImu`)."""
    source = os.fspath(path)
    if file_kind(source) in ("mat", "hdf5") or Path(source).suffix.lower() == ".mat":
        return load_broad(source)
    return load_imu(source)
