"""Loaders with validation for every input the project reads, and safe output writing.

Inputs (see ``docs/inputs.md`` for the full rules):

* IMU (:func:`load_imu` -> :class:`core.data.RawImu`): a ``(7, N)`` float array (row 0 unix
  time in s, rows 1-6 raw 10-bit ADC counts) or a dict ``{'vals': (6, N), 'ts': (1, N)}``; in a
  pickle (``.p``), an ``.npz`` with the same keys (or one ``(7, N)`` array under ``data``) or a
  ``.npy`` holding the ``(7, N)`` array.
* VICON (:func:`load_vicon` -> :class:`core.data.Vicon`): dict ``rots`` ``(3, 3, M)``
  body -> world and ``ts`` ``(1, M)``; NaN or non-rotation frames are dropped and counted.
* Camera (:func:`load_camera` -> :class:`core.data.Camera`): dict ``cam`` uint8
  ``(H, W, 3, K)`` and ``ts`` ``(1, K)``; frames are a zero-copy ``(K, H, W, 3)`` view.
* BROAD trials (:func:`load_broad` -> :class:`core.data.BroadTrial`): MATLAB v5 ``.mat``.

The file type is decided by content (zip -> npz, ``\\x93NUMPY`` -> npy, MATLAB header -> mat,
anything else is tried as a pickle), never by trusting the suffix. Pickles go through
:mod:`core.safe_pickle`. Every failure is a :class:`core.errors.DataError` (or its subclass
:class:`core.errors.SizeLimitError`) whose one-line message names the file and the problem.

Outputs are written atomically (:func:`atomic_write_bytes`) and never overwrite without
``force``.
"""

from __future__ import annotations

import errno
import io
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.data import BroadTrial, Camera, ImuSamples, RawImu, Trajectory, Vicon
from core.errors import DataError, ImuPanoramaError, OutputExistsError, SizeLimitError
from core.safe_pickle import (
    DEFAULT_MAX_FILE_BYTES,
    MAX_FILE_BYTES_ENV,
    ArrayCheck,
    check_file,
    env_limit,
    load_pickle,
    max_file_bytes,
)

__all__ = [
    "BROAD_GRAVITY",
    "DEFAULT_MAX_CAMERA_FRAMES",
    "DEFAULT_MAX_FILE_BYTES",
    "DEFAULT_MAX_IMU_SAMPLES",
    "MAX_CAMERA_FRAMES_ENV",
    "MAX_FILE_BYTES_ENV",
    "MAX_IMU_SAMPLES_ENV",
    "CourseSet",
    "Limits",
    "atomic_write_bytes",
    "file_kind",
    "find_course_sets",
    "is_broad",
    "load_broad",
    "load_camera",
    "load_imu",
    "load_imu_any",
    "load_trajectory",
    "load_vicon",
    "save_trajectory",
]

#: Environment variable: largest number of IMU (and VICON) samples accepted.
MAX_IMU_SAMPLES_ENV = "IMU_PANORAMA_MAX_IMU_SAMPLES"
#: Default largest number of IMU samples (5 million, about 14 h at 100 Hz).
DEFAULT_MAX_IMU_SAMPLES = 5_000_000
#: Environment variable: largest number of camera frames accepted.
MAX_CAMERA_FRAMES_ENV = "IMU_PANORAMA_MAX_CAMERA_FRAMES"
#: Default largest number of camera frames.
DEFAULT_MAX_CAMERA_FRAMES = 20_000
#: m/s^2 per g used to convert BROAD accelerations to g (BROAD reads ~9.81-9.9 m/s^2 at rest).
BROAD_GRAVITY = 9.81
#: Largest ``max |R^T R - I|`` for a VICON matrix to count as a rotation.
ROTATION_TOLERANCE = 1e-3
#: Largest ``| |q| - 1 |`` accepted in a saved trajectory / BROAD reference (then renormalised).
UNIT_NORM_TOLERANCE = 1e-5
#: Largest ``|t|`` accepted for a timestamp, in seconds (about the year 5138 in unix time);
#: larger values are almost always milli/micro/nanoseconds.
MAX_ABS_TIME = 1e11
#: Largest number of arrays in an ``.npz`` input.
MAX_NPZ_MEMBERS = 64


@dataclass(frozen=True)
class Limits:
    """Input size limits, read from the environment at each load.

    Attributes:
        max_file_bytes: largest input file in bytes (``$IMU_PANORAMA_MAX_FILE_BYTES``,
            default 2 GiB); also bounds the uncompressed size of an ``.npz``.
        max_imu_samples: largest N of an IMU / VICON / BROAD recording
            (``$IMU_PANORAMA_MAX_IMU_SAMPLES``, default 5,000,000).
        max_camera_frames: largest K of a camera file (``$IMU_PANORAMA_MAX_CAMERA_FRAMES``,
            default 20,000).
    """

    max_file_bytes: int = DEFAULT_MAX_FILE_BYTES
    max_imu_samples: int = DEFAULT_MAX_IMU_SAMPLES
    max_camera_frames: int = DEFAULT_MAX_CAMERA_FRAMES

    @classmethod
    def from_env(cls) -> Limits:
        """The limits in force now (environment variables over the defaults)."""
        return cls(
            max_file_bytes=max_file_bytes(),
            max_imu_samples=env_limit(MAX_IMU_SAMPLES_ENV, DEFAULT_MAX_IMU_SAMPLES),
            max_camera_frames=env_limit(MAX_CAMERA_FRAMES_ENV, DEFAULT_MAX_CAMERA_FRAMES),
        )


# ----------------------------------------------------------------------------- file reading

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def file_kind(path: str | os.PathLike[str]) -> str:
    """The type of an input file by content: ``"npz"``, ``"npy"``, ``"mat"``, ``"hdf5"`` or
    ``"pickle"`` (anything else). Raises DataError if the file is missing, empty, not a regular
    file or above the size limit."""
    p = os.fspath(path)
    check_file(p)
    try:
        with open(p, "rb") as fh:
            head = fh.read(520)
    except OSError as err:
        raise DataError(p, f"cannot read: {err.strerror or err}") from None
    return _kind_of_head(head)


def _kind_of_head(head: bytes) -> str:
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "npz"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(_HDF5_MAGIC) or head[512:520] == _HDF5_MAGIC:
        return "hdf5"  # HDF5, e.g. MATLAB v7.3
    if head.startswith(b"MATLAB ") and b"MAT-file" in head[:128]:
        return "mat"
    return "pickle"


def _check_npy_header(source: str, fh: Any, limit: int, check: ArrayCheck | None = None,
                      key: str | None = None) -> None:
    """Check an .npy header before its data is read: no object dtype, bounded size, and the
    loader's ``check(key, shape, dtype)`` (sample / frame limits)."""
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        shape, _fortran, dtype = fmt.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, _fortran, dtype = fmt.read_array_header_2_0(fh)
    else:  # 3.0 is only written for structured dtypes with non-latin-1 names
        raise DataError(source, f"unsupported .npy format version {version[0]}.{version[1]}")
    if dtype.hasobject:
        raise DataError(source, "object arrays are not allowed (they would need pickle)")
    nbytes = math.prod(int(s) for s in shape) * max(dtype.itemsize, 1)
    if nbytes > limit:
        raise SizeLimitError(source, f"array of shape {tuple(shape)} ({nbytes} bytes) is above "
                             f"the limit of {limit} bytes (set {MAX_FILE_BYTES_ENV} to raise it)")
    if check is not None:
        check(key, tuple(int(s) for s in shape), dtype)


def _load_npy(source: str, limit: int, check: ArrayCheck | None = None) -> np.ndarray:
    with open(source, "rb") as fh:
        _check_npy_header(source, fh, limit, check)
        fh.seek(0)
        return np.lib.format.read_array(fh, allow_pickle=False)


def _load_npz(source: str, limit: int, check: ArrayCheck | None = None
              ) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(source) as zf:
        infos = zf.infolist()
        if len(infos) > MAX_NPZ_MEMBERS:
            raise DataError(source, f"{len(infos)} arrays in the .npz (at most {MAX_NPZ_MEMBERS})")
        total = sum(info.file_size for info in infos)
        if total > limit:
            raise SizeLimitError(
                source,
                f".npz holds {total} uncompressed bytes, above the limit of {limit} bytes "
                f"(set {MAX_FILE_BYTES_ENV} to raise it)",
            )
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            with zf.open(info) as member:
                _check_npy_header(source, member, limit, check, key)
            with zf.open(info) as member:
                out[key] = np.lib.format.read_array(member, allow_pickle=False)
    return out


def _read_container(path: str | os.PathLike[str], what: str,
                    check: ArrayCheck | None = None) -> Any:
    """Load a pickle / npz / npy input as plain Python + numpy objects (no validation beyond
    ``check(key, shape, dtype)``, called on every array before its data is read)."""
    source = os.fspath(path)
    kind = file_kind(source)
    limit = max_file_bytes()
    if kind == "mat":
        raise DataError(source, f"is a MATLAB .mat file (a BROAD trial?), not a course {what} "
                        "file; load it with load_broad (the CLI's --imu does so by itself)")
    if kind == "hdf5":
        raise DataError(source, "HDF5 / MATLAB v7.3 files are not supported")
    if kind == "pickle":
        return load_pickle(source, max_bytes=limit, check_array=check)
    try:
        if kind == "npz":
            return _load_npz(source, limit, check)
        return _load_npy(source, limit, check)
    except ImuPanoramaError:
        raise
    except MemoryError:
        raise SizeLimitError(source, "not enough memory to load this file") from None
    except Exception as err:  # noqa: BLE001 - zip / npy parse errors of any kind
        raise DataError(source, f"not a valid .{kind} file ({type(err).__name__}: "
                        f"{_short(err)})") from None


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python number it holds, for messages (numpy 2 reprs a scalar as
    ``np.float64(1.5)``); anything else unchanged."""
    return value.item() if isinstance(value, np.generic) else value


def _short(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
    import scipy.io

    source = os.fspath(path)
    limits = Limits.from_env()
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
    names = [*_BROAD_FIELDS, *(["info"] if "info" in listing else [])]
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
    rate_arr = _numeric(source, "sampling_rate", mat["sampling_rate"])
    rate = float(rate_arr.ravel()[0]) if rate_arr.size == 1 else float("nan")
    if not (np.isfinite(rate) and rate > 0):
        values = [_plain(v) for v in rate_arr.ravel()[:4]]
        shown = ", ".join(map(repr, values)) + (", ..." if rate_arr.size > 4 else "")
        shown = _short(ValueError(f"[{shown}]"), 60)
        raise DataError(source, f"sampling_rate must be one positive number, got {shown}")
    gyro = np.asarray(gyr, dtype=np.float64)
    acc_g = np.asarray(acc, dtype=np.float64) / BROAD_GRAVITY
    for name, arr in (("imu_gyr", gyro), ("imu_acc", acc_g)):
        row = _first_nonfinite_row(arr)
        if row is not None:
            raise DataError(source, f"{name} is not finite (NaN or inf) at sample {row}")
    move_f = np.asarray(move, dtype=np.float64).reshape(n)
    if not np.isfinite(move_f).all():
        raise DataError(source, "movement has NaN / inf values")
    ref = np.array(quat, dtype=np.float64)
    ok = np.isfinite(ref).all(axis=1)
    ref[~ok] = np.nan
    norms = np.linalg.norm(ref[ok], axis=1)
    far = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if far.size:
        raise DataError(source, f"opt_quat row {int(np.flatnonzero(ok)[far[0]])} has norm "
                        f"{norms[far[0]]:.6g}; expected unit quaternions (or NaN dropouts)")
    ref[ok] /= norms[:, None]
    ts = np.arange(n, dtype=np.float64) / rate
    samples = ImuSamples(source=source, ts=ts, gyro=gyro, acc=acc_g, gyro_saturated=None,
                         static_end=0)
    return BroadTrial(source=source, samples=samples, ref_quat=ref, movement=move_f != 0,
                      rate_hz=rate, info=_mat_info_text(mat.get("info")))


def load_imu_any(path: str | os.PathLike[str]) -> RawImu | BroadTrial:
    """Load an IMU file of any supported kind: a BROAD ``.mat`` trial (by content or suffix)
    -> :class:`BroadTrial`, anything else -> :func:`load_imu` (:class:`RawImu`)."""
    source = os.fspath(path)
    if file_kind(source) in ("mat", "hdf5") or Path(source).suffix.lower() == ".mat":
        return load_broad(source)
    return load_imu(source)


# ----------------------------------------------------------------------------- outputs


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()


def _write_all(fd: int, data: bytes | bytearray | memoryview) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes | bytearray | memoryview, *,
                       force: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same directory, fsync,
    then a rename, so readers see the old file or the whole new one, never a partial file.

    Without ``force`` an existing ``path`` is never replaced (also not one created meanwhile:
    the final step is a hard link, which fails if the name exists).

    Returns:
        The path written.

    Raises:
        OutputExistsError: ``path`` exists and ``force`` is False.
        DataError: the directory is missing, ``path`` is a directory, or the write failed
            (read-only directory, disk full ...); the temporary file is removed.
    """
    target = Path(path)
    dest = os.fspath(target)
    if target.is_dir():
        raise DataError(dest, "is a directory; cannot write a file there")
    if target.exists() and not force:
        raise OutputExistsError(dest)
    parent = target.parent
    if not parent.is_dir():
        raise DataError(dest, f"directory {os.fspath(parent)} does not exist")
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{target.name}.", suffix=".tmp")
        try:
            os.fchmod(fd, 0o666 & ~_UMASK)
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        if force:
            os.replace(tmp, dest)
        else:
            try:
                os.link(tmp, dest)
            except FileExistsError:
                raise OutputExistsError(dest) from None
            except OSError as err:
                if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
                    raise
                if target.exists():  # filesystem without hard links: check, then rename
                    raise OutputExistsError(dest) from None
                os.replace(tmp, dest)
            else:
                os.unlink(tmp)
        tmp = None
    except OutputExistsError:
        raise
    except OSError as err:
        reason = "no space left on device" if err.errno == errno.ENOSPC else (
            err.strerror or str(err))
        raise DataError(dest, f"cannot write: {reason}") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return target


def _check_trajectory(source: str, ts: Any, quat: Any) -> Trajectory:
    ts_arr = _numeric(source, "'ts'", ts)
    if ts_arr.ndim != 1:
        raise DataError(source, f"'ts' has shape {ts_arr.shape}; expected (N,)")
    n = ts_arr.shape[0]
    if n == 0:
        raise DataError(source, "trajectory is empty (no samples)")
    q = _numeric(source, "'quat'", quat)
    if q.shape != (n, 4):
        raise DataError(source, f"'quat' has shape {q.shape}; expected ({n}, 4) (w, x, y, z)")
    t = np.asarray(ts_arr, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise DataError(source, f"'ts' is not finite (NaN or inf) at sample {bad[0]}")
    _time_range(source, "'ts'", t)
    _strictly_increasing(source, "'ts'", t)
    qf = np.asarray(q, dtype=np.float64)
    row = _first_nonfinite_row(qf)
    if row is not None:
        raise DataError(source, f"'quat' is not finite (NaN or inf) at sample {row}")
    norms = np.linalg.norm(qf, axis=1)
    far = np.flatnonzero(np.abs(norms - 1.0) > UNIT_NORM_TOLERANCE)
    if far.size:
        raise DataError(source, f"'quat' row {int(far[0])} has norm {norms[far[0]]:.9g}; "
                        f"expected unit quaternions (tolerance {UNIT_NORM_TOLERANCE:g})")
    return Trajectory(ts=t, quat=qf / norms[:, None])


def save_trajectory(path: str | os.PathLike[str], traj: Trajectory, *,
                    force: bool = False) -> Path:
    """Save a trajectory as ``.npz`` with ``ts`` (N,) float64 seconds and ``quat`` (N, 4)
    float64 unit quaternions (w, x, y, z) body -> world, written atomically to exactly
    ``path`` (no suffix is added).

    Raises:
        DataError: the trajectory is invalid (shapes, NaN, non-increasing ts, not unit norm)
            or the write failed. OutputExistsError: ``path`` exists and ``force`` is False.
    """
    checked = _check_trajectory(f"trajectory for {os.fspath(path)}", traj.ts, traj.quat)
    buf = io.BytesIO()
    np.savez(buf, ts=checked.ts, quat=checked.quat)
    return atomic_write_bytes(path, buf.getvalue(), force=force)


def load_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Load a trajectory written by :func:`save_trajectory` (or ``imu-panorama estimate``).

    The ``.npz`` must hold ``ts`` (N,) and ``quat`` (N, 4); other arrays are ignored.
    ``ts`` must be finite and strictly increasing, ``quat`` finite with ``| |q| - 1 |`` at most
    :data:`UNIT_NORM_TOLERANCE` (rows are renormalised).

    Raises:
        DataError naming the file and the problem; SizeLimitError above the file-size limit.
    """
    source = os.fspath(path)
    if file_kind(source) != "npz":
        raise DataError(source, "not an .npz file (expected 'ts' and 'quat' arrays)")
    obj = _read_container(source, "trajectory")
    missing = [k for k in ("ts", "quat") if k not in obj]
    if missing:
        raise DataError(source, f"missing array(s) {', '.join(map(repr, missing))} "
                        "(expected 'ts' and 'quat')")
    return _check_trajectory(source, obj["ts"], obj["quat"])


# ----------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class CourseSet:
    """One dataset found on disk.

    Attributes:
        name: the set number as text for the course layout (``"1"`` for ``imuRaw1.p``), the
            file stem for a BROAD trial (``"01_undisturbed_slow_rotation_A"``).
        imu: IMU file (course ``.p`` / ``.npz``, or the BROAD ``.mat``).
        vicon: matching ``viconRotN`` file, or None.
        cam: matching ``camN`` file, or None.
    """

    name: str
    imu: Path
    vicon: Path | None = None
    cam: Path | None = None

    @property
    def is_broad(self) -> bool:
        """True for a BROAD ``.mat`` trial (load with :func:`load_broad`)."""
        return self.imu.suffix.lower() == ".mat"


_SET_PATTERNS = {
    "imu": re.compile(r"^imuRaw(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
    "vicon": re.compile(r"^viconRot(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
    "cam": re.compile(r"^cam(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
}


def find_course_sets(root: str | os.PathLike[str]) -> list[CourseSet]:
    """Find the datasets under ``root``.

    Course layout: ``root/imu/imuRawN.p``, ``root/vicon/viconRotN.p``, ``root/cam/camN.p``
    (``.npz`` / ``.pkl`` also accepted, files directly in ``root`` too), matched by N; a set
    needs its IMU file. BROAD: every ``root/*.mat`` is a set with ``imu`` = that file.

    Returns:
        Course sets sorted by N, then BROAD trials sorted by name; empty if none is found.

    Raises:
        DataError: ``root`` is not a directory.
    """
    base = Path(root)
    if not base.is_dir():
        raise DataError(os.fspath(base), "not a directory")
    found: dict[str, dict[int, Path]] = {k: {} for k in _SET_PATTERNS}
    for folder in (base, base / "imu", base / "vicon", base / "cam"):
        if not folder.is_dir():
            continue
        for entry in sorted(folder.iterdir()):
            if not entry.is_file():
                continue
            for kind, pattern in _SET_PATTERNS.items():
                match = pattern.match(entry.name)
                if match:
                    found[kind].setdefault(int(match.group(1)), entry)
    sets = [
        CourseSet(name=str(n), imu=found["imu"][n], vicon=found["vicon"].get(n),
                  cam=found["cam"].get(n))
        for n in sorted(found["imu"])
    ]
    broad = sorted(p for p in base.iterdir() if p.is_file() and p.suffix.lower() == ".mat")
    sets.extend(CourseSet(name=p.stem, imu=p) for p in broad)
    return sets
