"""Restricted unpickling of files from strangers (course data, classmates' uploads).

``pickle.load`` executes whatever callable a file names, so a pickle is a program. This module
loads a pickle with an unpickler that can build only:

* plain data: ``dict``, ``list``, ``tuple``, ``str``, ``bytes``, ``int``, ``float``, ``bool``,
  ``None`` (these need no global at all), and through an allowlist ``set``, ``frozenset``,
  ``complex``, ``bytes``, ``bytearray``, ``collections.OrderedDict`` and ``_codecs.encode`` (latin-1
  only, used by Python 3 protocol 0-2 pickles to store ``bytes``);
* numpy arrays, numpy scalars and their dtypes, for bool, integer, unsigned, float, complex
  and fixed-width string dtypes.

Every other global (``os.system``, ``builtins.eval``, ``subprocess.Popen``, ``numpy.load``,
``numpy.testing...``, ``copyreg._reconstructor`` ...) is refused in ``find_class``, before it
is imported or called, so a refused file has no side effect.

Arrays are not built by numpy's own ``__setstate__``: the allowlisted names return small proxy
objects that record the pickled arguments, and the array is assembled here from validated plain
values (``np.frombuffer`` of the pickled bytes with a checked shape and dtype). So a crafted
state never reaches numpy's C code, object / structured / datetime dtypes are refused (an
object array would need pickled Python objects), and the memory an array takes is bounded by
the file's size.

Errors are :class:`core.errors.DataError` (one line, ``"<file>: <problem>"``); a file above the
size limit raises :class:`core.errors.SizeLimitError` before anything is read.
"""

from __future__ import annotations

import collections
import io
import math
import os
import pickle
import stat
from collections.abc import Callable
from typing import Any

import numpy as np

from core.errors import DataError, SizeLimitError

try:  # numpy >= 2
    from numpy._core import multiarray as _np_multiarray  # noqa: F401 (presence check)
    _NP_CORE = "numpy._core"
except ImportError:  # pragma: no cover - numpy 1.x
    _NP_CORE = "numpy.core"

#: Environment variable overriding the default input-file size limit (bytes).
MAX_FILE_BYTES_ENV = "IMU_PANORAMA_MAX_FILE_BYTES"
#: Default largest input file read, in bytes (2 GiB).
DEFAULT_MAX_FILE_BYTES = 2 * 1024**3
#: Deepest container nesting accepted in a pickle (the course files use depth 2).
MAX_NESTING = 64
#: Largest number of array dimensions accepted.
MAX_NDIM = 32
#: numpy dtype kinds an array may have: bool, signed, unsigned, float, complex, bytes, str.
ALLOWED_DTYPE_KINDS = frozenset("biufcSU")


def env_limit(name: str, default: int) -> int:
    """A positive integer limit from environment variable ``name``, else ``default``.

    Raises DataError (source = the variable) when the variable is set but is not a positive
    integer (underscores allowed, e.g. ``4_000_000_000``).
    """
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return default
    try:
        value = int(raw.strip().replace("_", ""))
    except ValueError:
        value = 0
    if value <= 0:
        raise DataError(f"${name}", f"{raw!r} is not a positive integer")
    return value


def max_file_bytes() -> int:
    """The input-file size limit in bytes: ``$IMU_PANORAMA_MAX_FILE_BYTES`` or 2 GiB."""
    return env_limit(MAX_FILE_BYTES_ENV, DEFAULT_MAX_FILE_BYTES)


class _Refused(Exception):
    """Raised inside the unpickler; load_pickle turns it into a DataError naming the file."""


class _Guard:
    """An allowlisted global as the unpickler sees it: callable, not modifiable.

    ``BUILD`` on a guard (a pickle trying to set attributes of the allowed callable, e.g. its
    ``__defaults__``) is refused; ``NEWOBJ`` is refused because a guard is not a class.
    """

    __slots__ = ("_fn", "_name")

    def __init__(self, name: str, fn: Callable[..., Any]) -> None:
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_fn", fn)

    def __call__(self, *args: Any) -> Any:
        return self._fn(*args)

    def __setattr__(self, key: str, value: Any) -> None:
        raise _Refused(f"refused to modify global {self._name}")

    def __setstate__(self, state: Any) -> None:
        raise _Refused(f"refused to modify global {self._name}")

    def __reduce__(self) -> Any:
        raise TypeError("guards are not picklable")

    def __repr__(self) -> str:
        return f"<allowed global {self._name}>"


_NDARRAY = _Guard("numpy.ndarray", lambda *a: _refuse("numpy.ndarray called directly"))


def _refuse(problem: str) -> Any:
    raise _Refused(problem)


# ----------------------------------------------------------------------------- dtypes


class _DTypeProxy:
    """Records ``numpy.dtype(*args)`` and its ``BUILD`` state; resolved by :meth:`dtype`."""

    __slots__ = ("args", "resolved", "state")

    def __init__(self, args: tuple[Any, ...]) -> None:
        self.args = args
        self.state: tuple[Any, ...] | None = None
        self.resolved: np.dtype[Any] | None = None

    def __setstate__(self, state: Any) -> None:
        if self.state is not None or not isinstance(state, tuple):
            raise _Refused("malformed numpy dtype state")
        self.state = state
        self.resolved = None

    def dtype(self) -> np.dtype[Any]:
        if self.resolved is None:
            self.resolved = _resolve_dtype(self.args, self.state)
        return self.resolved


def _make_dtype(*args: Any) -> _DTypeProxy:
    if not 1 <= len(args) <= 3:
        raise _Refused("malformed numpy dtype arguments")
    if isinstance(args[0], bytes):
        args = (args[0].decode("latin1"), *args[1:])
    if not isinstance(args[0], str) or len(args[0]) > 16:
        raise _Refused("malformed numpy dtype arguments")
    return _DTypeProxy(tuple(args))


def _resolve_dtype(args: tuple[Any, ...], state: tuple[Any, ...] | None) -> np.dtype[Any]:
    code = args[0]
    byteorder = "="
    elsize = -1
    if state is not None:
        # (version, byteorder, subarray, names, fields, elsize, alignment, flags[, metadata])
        if len(state) not in (8, 9) or state[0] not in (3, 4):
            raise _Refused("unsupported numpy dtype state")
        if state[2] is not None or state[3] is not None or state[4] is not None:
            raise _Refused("structured / subarray dtypes are not allowed")
        if len(state) == 9 and state[8] not in (None, {}):
            raise _Refused("dtypes with metadata (e.g. datetime) are not allowed")
        byteorder = state[1].decode("latin1") if isinstance(state[1], bytes) else state[1]
        if byteorder not in ("<", ">", "|", "="):
            raise _Refused("malformed numpy dtype byte order")
        if not isinstance(state[5], int):
            raise _Refused("malformed numpy dtype item size")
        elsize = state[5]
    if code[:1] == "O":
        raise _Refused("object arrays are not allowed (they would need pickled Python objects)")
    if code[:1] in ("V", "M", "m") or not code[:1].isalpha():
        raise _Refused(f"dtype {code!r} is not allowed (numeric and string dtypes only)")
    if code in ("U", "S") and elsize > 0:  # flexible type with the size in the state
        code = f"{code}{elsize // 4 if code == 'U' else elsize}"
    try:
        dt = np.dtype(code if byteorder in ("|", "=") else byteorder + code)
    except (TypeError, ValueError) as err:
        raise _Refused(f"unknown dtype {code!r}") from err
    if dt.kind not in ALLOWED_DTYPE_KINDS or dt.hasobject or dt.fields is not None:
        raise _Refused(f"dtype {dt.str!r} is not allowed (numeric and string dtypes only)")
    if dt.itemsize == 0 or (elsize > 0 and dt.itemsize != elsize):
        raise _Refused(f"inconsistent item size for dtype {dt.str!r}")
    return dt


def _as_dtype(value: Any) -> np.dtype[Any]:
    if isinstance(value, _DTypeProxy):
        return value.dtype()
    raise _Refused("expected a numpy dtype in the array state")


# ----------------------------------------------------------------------------- arrays


def _as_data_bytes(data: Any) -> bytes | bytearray:
    if isinstance(data, (bytes, bytearray)):
        return data
    if isinstance(data, str):  # Python 2 pickle loaded with encoding='latin1'
        try:
            return bytearray(data, "latin1")  # mutable: the array needs no further copy
        except UnicodeEncodeError as err:
            raise _Refused("array data is not latin-1 bytes") from err
    if isinstance(data, list):
        raise _Refused("object arrays are not allowed (they would need pickled Python objects)")
    raise _Refused("malformed numpy array data")


def _checked_shape(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, int) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, (tuple, list)) or len(shape) > MAX_NDIM:
        raise _Refused("malformed numpy array shape")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise _Refused("malformed numpy array shape")
    return tuple(shape)


def _build_array(shape: Any, dtype: np.dtype[Any], fortran: Any, data: Any) -> np.ndarray:
    shape = _checked_shape(shape)
    buf = _as_data_bytes(data)
    count = math.prod(shape)
    if count * dtype.itemsize != len(buf):
        raise _Refused(
            f"array data has {len(buf)} bytes, shape {shape} of {dtype.str} needs "
            f"{count * dtype.itemsize}"
        )
    flat = np.frombuffer(buf, dtype=dtype, count=count)
    if not flat.flags.writeable:  # immutable bytes: copy so the result behaves like numpy's
        flat = flat.copy()
    return flat.reshape(shape, order="F" if fortran else "C")


class _ArrayProxy:
    """Stands for a numpy array or scalar during unpickling.

    ``_reconstruct(ndarray, ...)`` returns an empty proxy whose ``BUILD`` state makes the real
    array; ``_frombuffer`` and ``scalar`` return a filled one. A filled proxy refuses any
    further ``BUILD``, so numpy's own ``__setstate__`` never sees pickled data.
    """

    __slots__ = ("array",)

    def __init__(self, array: Any = None) -> None:
        self.array: Any = array

    def __setstate__(self, state: Any) -> None:
        if self.array is not None or not isinstance(state, tuple):
            raise _Refused("malformed numpy array state")
        if len(state) == 5:
            _version, shape, dtype, fortran, data = state
        elif len(state) == 4:
            shape, dtype, fortran, data = state
        else:
            raise _Refused("malformed numpy array state")
        if not isinstance(fortran, (bool, int)):
            raise _Refused("malformed numpy array state")
        self.array = _build_array(shape, _as_dtype(dtype), fortran, data)


def _reconstruct(subtype: Any, shape: Any, typecode: Any) -> _ArrayProxy:
    if subtype is not _NDARRAY:
        raise _Refused("_reconstruct is allowed only for numpy.ndarray")
    _checked_shape(shape)
    return _ArrayProxy()


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> _ArrayProxy:
    if order not in ("C", "F"):
        raise _Refused("malformed numpy array order")
    return _ArrayProxy(_build_array(shape, _as_dtype(dtype), order == "F", buf))


def _scalar(dtype: Any, data: Any = None) -> _ArrayProxy:
    dt = _as_dtype(dtype)
    buf = _as_data_bytes(data)
    if len(buf) != dt.itemsize:
        raise _Refused("malformed numpy scalar")
    return _ArrayProxy(np.frombuffer(buf, dtype=dt, count=1)[0])


# ----------------------------------------------------------------------------- builtins


def _codecs_encode(text: Any, encoding: Any = "utf-8", *rest: Any) -> bytes:
    if rest or not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise _Refused("_codecs.encode is allowed only as encode(str, 'latin1')")
    return text.encode("latin1")


def _plain_iterable(value: Any) -> Any:
    if not isinstance(value, (list, tuple, set, frozenset)):
        raise _Refused("set/frozenset of a non-container")
    return value


def _set(items: Any = ()) -> set[Any]:
    return set(_plain_iterable(items))


def _frozenset(items: Any = ()) -> frozenset[Any]:
    return frozenset(_plain_iterable(items))


def _complex(real: Any = 0.0, imag: Any = 0.0) -> complex:
    for v in (real, imag):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _Refused("complex() of a non-number")
    return complex(real, imag)


def _bytearray(*args: Any) -> bytearray:
    if args == ():
        return bytearray()
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
        return bytearray(args[0], "latin1")
    raise _Refused("bytearray() is allowed only from bytes")  # never bytearray(int)


def _bytes(*args: Any) -> bytes:
    if args == ():
        return b""  # Python 3 protocol 0-2 pickles of b"" call bytes()
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytes(args[0])
    raise _Refused("bytes() is allowed only from bytes")  # never bytes(int)


def _ordered_dict(*args: Any) -> collections.OrderedDict[Any, Any]:
    if args:
        raise _Refused("OrderedDict() with arguments")
    return collections.OrderedDict()


def _allowlist() -> dict[tuple[str, str], _Guard]:
    table: dict[tuple[str, str], Callable[..., Any]] = {}
    for core in ("numpy.core", "numpy._core"):  # files from numpy 1.x and 2.x
        table[(f"{core}.multiarray", "_reconstruct")] = _reconstruct
        table[(f"{core}.multiarray", "scalar")] = _scalar
        table[(f"{core}.numeric", "_frombuffer")] = _frombuffer
    table[("numpy", "dtype")] = _make_dtype
    table[("_codecs", "encode")] = _codecs_encode
    for builtins in ("builtins", "__builtin__"):
        table[(builtins, "set")] = _set
        table[(builtins, "frozenset")] = _frozenset
        table[(builtins, "complex")] = _complex
        table[(builtins, "bytearray")] = _bytearray
        table[(builtins, "bytes")] = _bytes
    table[("collections", "OrderedDict")] = _ordered_dict
    guards = {key: _Guard(f"{key[0]}.{key[1]}", fn) for key, fn in table.items()}
    guards[("numpy", "ndarray")] = _NDARRAY
    return guards


#: (module, name) of every global a pickle may name -> the guarded callable that replaces it.
ALLOWED_GLOBALS: dict[tuple[str, str], _Guard] = _allowlist()


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` resolves only :data:`ALLOWED_GLOBALS`.

    Nothing is imported: the lookup is a dictionary of (module, name) pairs, so even the
    import side effects of a named module are avoided. Persistent ids and out-of-band buffers
    are refused by the base class (no ``persistent_load`` / ``buffers`` are given).
    """

    def find_class(self, module: str, name: str) -> Any:
        guard = ALLOWED_GLOBALS.get((module, name))
        if guard is None:
            raise _Refused(
                f"refused global {module}.{name} (only numpy arrays, numbers and plain "
                "containers may be unpickled)"
            )
        return guard


def _finish(obj: Any, memo: dict[int, Any], depth: int) -> Any:
    """Replace array / dtype proxies by real objects, check nesting depth."""
    if depth > MAX_NESTING:
        raise _Refused(f"containers nested deeper than {MAX_NESTING} levels")
    key = id(obj)
    if key in memo:
        return memo[key]
    if isinstance(obj, _ArrayProxy):
        if obj.array is None:
            raise _Refused("numpy array without data (no state)")
        memo[key] = obj.array
        return obj.array
    if isinstance(obj, _DTypeProxy):
        memo[key] = obj.dtype()
        return memo[key]
    if isinstance(obj, _Guard):
        raise _Refused(f"bare global {obj._name} in the data")
    if isinstance(obj, list):
        memo[key] = obj
        for i, item in enumerate(obj):
            obj[i] = _finish(item, memo, depth + 1)
        return obj
    if isinstance(obj, dict):  # dict and OrderedDict
        memo[key] = obj
        items = [(_finish(k, memo, depth + 1), _finish(v, memo, depth + 1)) for k, v in obj.items()]
        obj.clear()
        for k, v in items:
            if isinstance(k, np.ndarray):
                raise _Refused("numpy array used as a dict key")
            obj[k] = v
        return obj
    if isinstance(obj, (tuple, set, frozenset)):
        memo[key] = obj  # provisional (cycles through tuples keep the original)
        items = [_finish(item, memo, depth + 1) for item in obj]
        if any(isinstance(item, np.ndarray) for item in items) and not isinstance(obj, tuple):
            raise _Refused("numpy array inside a set")
        new = type(obj)(items) if isinstance(obj, (set, frozenset)) else tuple(items)
        memo[key] = new
        return new
    return obj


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


def load_pickle(path: str | os.PathLike[str], *, max_bytes: int | None = None) -> object:
    """Load a pickle file with the restricted unpickler.

    Args:
        path: the pickle file (course ``.p`` files are Python-2 era; strings are decoded as
            latin-1, which is what numpy needs for their array data).
        max_bytes: refuse larger files with SizeLimitError before reading; default
            ``$IMU_PANORAMA_MAX_FILE_BYTES`` or 2 GiB.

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
        try:
            unpickler = RestrictedUnpickler(stream, encoding="latin1", errors="strict")
            obj = unpickler.load()
            if os.fstat(fh.fileno()).st_size != size:
                raise DataError(p, "file changed while it was being read")
            return _finish(obj, {}, 0)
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


#: read buffer of the pickle stream (the unpickler prefetches 128 KiB at a time through peek)
_READ_BUFFER = 1 << 20


class _BoundedReader:
    """The unpickler's input: the open file, never read past the size checked when it was
    opened, so no length field inside a hostile stream makes a read ask for more than the
    file holds (a short read is then a truncated pickle)."""

    def __init__(self, fh: io.BufferedReader, size: int) -> None:
        self._fh = fh
        self._left = size

    def _cap(self, n: int | None) -> int:
        return self._left if n is None or n < 0 or n > self._left else n

    def _took(self, data: bytes) -> bytes:
        self._left -= len(data)
        return data

    def read(self, n: int | None = -1) -> bytes:
        return self._took(self._fh.read(self._cap(n)))

    def readline(self, limit: int | None = -1) -> bytes:
        return self._took(self._fh.readline(self._cap(limit)))

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf).cast("B")
        n = self._fh.readinto(view[: self._cap(len(view))]) or 0
        self._left -= n
        return n

    def peek(self, n: int = 0) -> bytes:
        return self._fh.peek(n)[: self._left]


def _short(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
