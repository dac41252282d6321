"""The public :func:`load_pickle`: every failure of the load turned into one DataError line."""

from __future__ import annotations

import os

from core.errors import DataError
from core.safe_pickle._files import _open_regular
from core.safe_pickle._finish import _finish
from core.safe_pickle._limits import ArrayCheck, max_file_bytes
from core.safe_pickle._load_state import _LOAD, _LoadState
from core.safe_pickle._reader import _READ_BUFFER, _BoundedReader
from core.safe_pickle._refusal import _Refused
from core.safe_pickle._unpickler import RestrictedUnpickler


def load_pickle(path: str | os.PathLike[str], *, max_bytes: int | None = None,
                check_array: ArrayCheck | None = None) -> object:
    """Load a pickle file with the restricted unpickler.

    Args:
        path: the pickle file (course ``.p`` files are Python-2 era; strings are decoded as
            latin-1, which is what numpy needs for their array data).
        max_bytes: refuse larger files with SizeLimitError before reading; default
            ``$IMU_PANORAMA_MAX_FILE_BYTES`` or 2 GiB.
        check_array: ``check_array(key, shape, dtype)`` is called for every array before its
            data is read (``key``: the dict key it is stored under, or None); whatever
            :class:`core.errors.DataError` it raises (e.g. a SizeLimitError for too many
            frames) propagates unchanged, so refusing a large array costs neither the time
            nor the memory of reading it.

    Returns:
        The unpickled object: nested dict / list / tuple / numbers / strings and numpy arrays
        (always writable, never object dtype), scalars and dtypes.

    Raises:
        DataError: missing, empty, truncated or corrupt file, a refused global
            (``"refused global posix.system"``) or a refused array dtype; one line, naming
            the file. SizeLimitError: the file is above ``max_bytes``.
    """
    p = os.fspath(path)
    limit = max_file_bytes() if max_bytes is None else max_bytes
    fd, size = _open_regular(p, limit)
    with os.fdopen(fd, "rb", buffering=_READ_BUFFER) as fh:
        # Streamed from the file (the file is never held in memory whole: a 400 MB camera
        # pickle costs its array data, not that plus a copy of the file), through a reader
        # that never reads past the size checked at open.
        stream = _BoundedReader(fh, size)
        token = _LOAD.set(_LoadState(check_array))
        try:
            unpickler = RestrictedUnpickler(stream, encoding="latin1", errors="strict")
            obj = _finish(unpickler.load(), {}, 0)
            if os.fstat(fh.fileno()).st_size != size:
                raise DataError(p, "file changed while it was being read")
            return obj
        except DataError:
            raise
        except _Refused as err:
            raise DataError(p, str(err)) from None
        except EOFError:
            raise DataError(p, "truncated pickle (ran out of data)") from None
        except MemoryError:  # a length field asking for more than memory: corrupt or hostile
            raise DataError(p, "not a valid pickle (a length field exceeds available memory)"
                            ) from None
        except RecursionError:
            raise DataError(p, "pickle nested too deeply") from None
        except OSError as err:
            raise DataError(p, f"cannot read: {err.strerror or err}") from None
        except Exception as err:  # noqa: BLE001 - every malformed stream becomes one DataError
            problem = f"not a valid pickle ({type(err).__name__}: {_short(err)})"
            raise DataError(p, problem) from None
        finally:
            _LOAD.reset(token)


def _short(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
