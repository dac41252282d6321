"""Opening an input file: a non-empty regular file within the size limit, checked before reading."""

from __future__ import annotations

import os
import stat

from core.errors import DataError, SizeLimitError
from core.safe_pickle._limits import MAX_FILE_BYTES_ENV, max_file_bytes


def _open_regular(path: str, limit: int) -> tuple[int, int]:
    """Open ``path`` for reading without blocking; return (fd, size). Raises DataError."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except IsADirectoryError:
        raise DataError(path, "is a directory, not a file") from None
    except PermissionError:
        raise DataError(path, "permission denied") from None
    except OSError as err:
        raise DataError(path, f"cannot open: {err.strerror or err}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise DataError(path, "is a directory, not a file")
        if not stat.S_ISREG(st.st_mode):
            raise DataError(path, "not a regular file")
        if st.st_size > limit:
            raise SizeLimitError(
                path,
                f"file is {st.st_size} bytes, above the limit of {limit} bytes "
                f"(set {MAX_FILE_BYTES_ENV} to raise it)",
            )
        if st.st_size == 0:
            raise DataError(path, "file is empty")
    except BaseException:
        os.close(fd)
        raise
    return fd, st.st_size


def check_file(path: str | os.PathLike[str], *, max_bytes: int | None = None) -> int:
    """Check that ``path`` is a readable, non-empty regular file within the size limit.

    Returns its size in bytes. Raises DataError / SizeLimitError (before reading anything).
    ``max_bytes`` defaults to :func:`max_file_bytes`.
    """
    p = os.fspath(path)
    fd, size = _open_regular(p, max_file_bytes() if max_bytes is None else max_bytes)
    os.close(fd)
    return size
