"""Reading input files: the kind by content (npz, npy, MATLAB, HDF5, pickle), npy / npz
with their array headers checked before the data is read, and the one container reader."""

from __future__ import annotations

import math
import os
import zipfile
from typing import Any

import numpy as np

from core.errors import DataError, ImuPanoramaError, SizeLimitError
from core.io._limits import MAX_NPZ_MEMBERS
from core.safe_pickle import (
    MAX_FILE_BYTES_ENV,
    ArrayCheck,
    check_file,
    load_pickle,
    max_file_bytes,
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
