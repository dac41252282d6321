"""Safe output writing: atomic writes that never overwrite without ``force``, and saving /
loading estimated trajectories."""

from __future__ import annotations

import errno
import io
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from core.data import Trajectory
from core.errors import DataError, OutputExistsError
from core.io._checks import _first_nonfinite_row, _numeric, _strictly_increasing, _time_range
from core.io._files import _read_container, file_kind
from core.io._limits import UNIT_NORM_TOLERANCE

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
