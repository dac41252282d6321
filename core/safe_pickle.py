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

Large byte strings (>= :data:`LAZY_PAYLOAD_BYTES`, i.e. array data) are not read while the
stream is parsed: the unpickler (the pure-Python ``pickle._Unpickler`` with these opcodes
replaced) records their offset, seeks past them, and reads them only when the array they
belong to is built, straight into the array's buffer (no ``bytes`` / ``str`` copies). Before
that read, the caller's ``check_array(key, shape, dtype)`` sees the array's shape (``key`` is
the dict key the array is stored under, None for a bare array): a loader refuses a camera
file above the frame limit there, before any frame is read. Every stream is also bounded in
opcodes (:data:`MAX_OPCODES`), since the Python unpickler is slower than the C one.

Errors are :class:`core.errors.DataError` (one line, ``"<file>: <problem>"``); a file above the
size limit raises :class:`core.errors.SizeLimitError` before anything is read.
"""

from __future__ import annotations

import codecs
import collections
import contextvars
import io
import math
import os
import pickle
import stat
import struct
from collections.abc import Callable
from dataclasses import dataclass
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
#: Byte strings at least this long are read lazily, when (and if) their array is built.
LAZY_PAYLOAD_BYTES = 1 << 20
#: Most pickle opcodes in one file (data files of arrays use a few hundred).
MAX_OPCODES = 4_000_000

#: ``check_array(key, shape, dtype)``: raise (e.g. SizeLimitError) to refuse an array before
#: its data is read; ``key`` is its dict key (str) or None.
ArrayCheck = Callable[[str | None, tuple[int, ...], np.dtype[Any]], None]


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


def _as_data_bytes(data: Any, size: int | None = None) -> bytes | bytearray:
    if isinstance(data, _LazyPayload):
        return data.read_as_bytes(size)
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
    load = _LOAD.get(None)
    if load is not None and load.check_array is not None:
        load.check_array(load.key, shape, dtype)  # before the data is read
    count = math.prod(shape)
    need = count * dtype.itemsize
    raw = data.n if isinstance(data, _LazyPayload) and data.kind in _RAW_KINDS else None
    buf = _as_data_bytes(data, need) if raw in (None, need) else b""
    if need != (raw if raw is not None else len(buf)):
        raise _Refused(f"array data has {raw if raw is not None else len(buf)} bytes, shape "
                       f"{shape} of {dtype.str} needs {need}")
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
    if isinstance(data, _LazyPayload):
        raise _Refused("malformed numpy scalar")
    buf = _as_data_bytes(data)
    if len(buf) != dt.itemsize:
        raise _Refused("malformed numpy scalar")
    return _ArrayProxy(np.frombuffer(buf, dtype=dt, count=1)[0])


# ----------------------------------------------------------------------------- builtins


def _codecs_encode(text: Any, encoding: Any = "utf-8", *rest: Any) -> Any:
    if isinstance(text, _LazyPayload) and text.kind in ("utf8", "latin1") and not rest \
            and encoding in ("latin1", "latin-1"):
        return text.encoded_latin1()  # still lazy: array data of a Python 3 protocol-2 pickle
    if rest or not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise _Refused("_codecs.encode is allowed only as encode(str, 'latin1')")
    try:
        return text.encode("latin1")
    except UnicodeEncodeError as err:
        raise _Refused("_codecs.encode of text that is not latin-1") from err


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
    args = tuple(_materialised(a) for a in args)
    if args == ():
        return bytearray()
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
        return bytearray(args[0], "latin1")
    raise _Refused("bytearray() is allowed only from bytes")  # never bytearray(int)


def _bytes(*args: Any) -> bytes:
    args = tuple(_materialised(a) for a in args)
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


def _materialised(value: Any) -> Any:
    return value.read_as_object() if isinstance(value, _LazyPayload) else value


class RestrictedUnpickler(pickle._Unpickler):  # noqa: SLF001 - the Python unpickler, on purpose
    """The pure-Python unpickler with ``find_class`` resolving only :data:`ALLOWED_GLOBALS`.

    Nothing is imported: the lookup is a dictionary of (module, name) pairs, so even the
    import side effects of a named module are avoided. Persistent ids and out-of-band buffers
    are refused by the base class (no ``persistent_load`` / ``buffers`` are given).

    Unlike ``pickle.Unpickler`` (C), this one lets byte strings of at least
    :data:`LAZY_PAYLOAD_BYTES` outside a frame stay in the file (:class:`_LazyPayload`) and
    tells the array builder under which dict key an array is stored, so a loader can refuse
    an array by its shape before its data is read (``check_array`` of :func:`load_pickle`).
    Streams are limited to :data:`MAX_OPCODES` opcodes.
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # noqa: SLF001

    def __init__(self, file: _BoundedReader, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self._source = file

    def find_class(self, module: str, name: str) -> Any:
        guard = ALLOWED_GLOBALS.get((module, name))
        if guard is None:
            raise _Refused(
                f"refused global {module}.{name} (only numpy arrays, numbers and plain "
                "containers may be unpickled)"
            )
        return guard

    def load(self) -> Any:
        """Read one pickled object (the base class's loop, with an opcode budget)."""
        self._unframer = pickle._Unframer(self._file_read, self._file_readline)  # noqa: SLF001
        self.read = self._unframer.read
        self.readinto = self._unframer.readinto
        self.readline = self._unframer.readline
        self.metastack = []
        self.stack: list[Any] = []
        self.append = self.stack.append
        self.proto = 0
        read, dispatch = self.read, self.dispatch
        budget = MAX_OPCODES
        try:
            while True:
                key = read(1)
                if not key:
                    raise EOFError
                budget -= 1
                if budget < 0:
                    raise _Refused(f"more than {MAX_OPCODES} pickle opcodes (not a data file "
                                   "of arrays)")
                op = dispatch.get(key[0])
                if op is None:
                    raise pickle.UnpicklingError(f"invalid load key {key!r}")
                op(self)
        except pickle._Stop as stop:  # noqa: SLF001
            return stop.value

    # -- the dict key an array is built under (stack: [..., key, target, state/args])

    def _note_key(self) -> None:
        load = _LOAD.get(None)
        if load is not None:
            st = self.stack
            load.key = st[-3] if len(st) >= 3 and isinstance(st[-3], str) else None

    def _load_build(self) -> None:
        self._note_key()
        pickle._Unpickler.load_build(self)  # noqa: SLF001

    def _load_reduce(self) -> None:
        self._note_key()
        pickle._Unpickler.load_reduce(self)  # noqa: SLF001

    # -- counted strings: lazy when long and outside a frame

    def _counted(self, width: int, kind: str) -> None:
        fmt = {4: "<i" if kind == "latin1" else "<I", 8: "<Q"}[width]
        head = self.read(width)
        if len(head) < width:
            raise EOFError
        (n,) = struct.unpack(fmt, head)
        if n < 0:
            raise pickle.UnpicklingError("negative byte count")
        if n >= LAZY_PAYLOAD_BYTES and self._outside_frame():
            self.append(_LazyPayload(self._source, self._source.skip(n), n, kind))
            return
        data = self.read(n)
        if len(data) < n:
            raise EOFError
        self.append(_LazyPayload.convert(bytes(data), kind))

    def _outside_frame(self) -> bool:
        frame = self._unframer.current_frame
        if frame is None:
            return True
        pos = frame.tell()
        end = frame.seek(0, io.SEEK_END)
        frame.seek(pos)
        if pos < end:
            return False  # the string is in the frame (or crosses its end: an error later)
        self._unframer.current_frame = None
        return True

    def _load_binstring(self) -> None:
        self._counted(4, "latin1")

    def _load_binbytes(self) -> None:
        self._counted(4, "bytes")

    def _load_binbytes8(self) -> None:
        self._counted(8, "bytes")

    def _load_bytearray8(self) -> None:
        self._counted(8, "bytearray")

    def _load_binunicode(self) -> None:
        self._counted(4, "utf8")

    def _load_binunicode8(self) -> None:
        self._counted(8, "utf8")

    def _load_newobj(self) -> None:
        if not isinstance(self.stack[-2] if len(self.stack) >= 2 else None, type):
            raise _Refused("NEWOBJ class argument must be a type (allowed globals are "
                           "functions)")
        pickle._Unpickler.load_newobj(self)  # noqa: SLF001

    def _load_newobj_ex(self) -> None:
        if not isinstance(self.stack[-3] if len(self.stack) >= 3 else None, type):
            raise _Refused("NEWOBJ_EX class argument must be a type (allowed globals are "
                           "functions)")
        pickle._Unpickler.load_newobj_ex(self)  # noqa: SLF001

    dispatch[pickle.NEWOBJ[0]] = _load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex
    dispatch[pickle.BUILD[0]] = _load_build
    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.BINSTRING[0]] = _load_binstring
    dispatch[pickle.BINBYTES[0]] = _load_binbytes
    dispatch[pickle.BINBYTES8[0]] = _load_binbytes8
    dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8
    dispatch[pickle.BINUNICODE[0]] = _load_binunicode
    dispatch[pickle.BINUNICODE8[0]] = _load_binunicode8


@dataclass
class _LoadState:
    """What the array builder needs to know about the load in progress."""

    check_array: ArrayCheck | None
    key: str | None = None


_LOAD: contextvars.ContextVar[_LoadState] = contextvars.ContextVar("safe_pickle_load")

#: lazy payload kinds whose file bytes are the array data as they stand
_RAW_KINDS = ("bytes", "bytearray", "latin1")
#: chunk of a lazy payload decoded at a time (UTF-8 text of a Python 3 protocol-2 pickle)
_DECODE_CHUNK = 1 << 22


class _LazyPayload:
    """A counted string still in the file: ``n`` bytes at ``offset``.

    ``kind``: ``"bytes"`` / ``"bytearray"`` (raw), ``"latin1"`` (Python 2 ``str``, read with
    encoding latin-1: the bytes are the text), ``"utf8"`` (``str``), ``"utf8-latin1"`` (the
    latin-1 encoding of UTF-8 text: ``_codecs.encode(text, 'latin1')`` of a Python 3
    protocol-2 pickle).
    """

    __slots__ = ("kind", "n", "offset", "source")

    def __init__(self, source: _BoundedReader, offset: int, n: int, kind: str) -> None:
        self.source, self.offset, self.n, self.kind = source, offset, n, kind

    @staticmethod
    def convert(data: bytes, kind: str) -> Any:
        if kind == "latin1":
            return data.decode("latin1")
        if kind == "utf8":
            return str(data, "utf-8", "surrogatepass")
        return bytearray(data) if kind == "bytearray" else data

    def encoded_latin1(self) -> _LazyPayload:
        kind = "bytes" if self.kind == "latin1" else "utf8-latin1"
        return _LazyPayload(self.source, self.offset, self.n, kind)

    def read_as_object(self) -> Any:
        """The Python object the pickle meant (``bytes``, ``bytearray`` or ``str``)."""
        if self.kind == "utf8-latin1":
            return bytes(self.read_as_bytes(None))
        buf = self.source.read_at(self.offset, self.n)
        return self.convert(bytes(buf), self.kind) if self.kind != "bytearray" else buf

    def read_as_bytes(self, size: int | None) -> bytearray:
        """The payload as array data (a fresh writable buffer). ``size``: the bytes the array
        needs; a payload of another size is refused without reading it (raw kinds)."""
        if self.kind in _RAW_KINDS:
            if size is not None and size != self.n:
                raise _Refused(f"array data has {self.n} bytes, the array needs {size}")
            return self.source.read_at(self.offset, self.n)
        if self.kind == "utf8":  # a str as array data: its latin-1 encoding
            return self.encoded_latin1().read_as_bytes(size)
        return self._utf8_to_latin1(size)

    def _utf8_to_latin1(self, size: int | None) -> bytearray:
        decoder = codecs.getincrementaldecoder("utf-8")("surrogatepass")
        out = bytearray(size if size is not None else 0)
        filled, pos, end = 0, self.offset, self.offset + self.n
        while pos < end:
            step = min(_DECODE_CHUNK, end - pos)
            chunk = self.source.read_at(pos, step)
            pos += step
            try:
                piece = decoder.decode(chunk, final=pos >= end).encode("latin1")
            except UnicodeError as err:
                raise _Refused("array data is not latin-1 text") from err
            if size is None:
                out += piece
            elif filled + len(piece) > size:
                raise _Refused(f"array data has more than the {size} bytes the array needs")
            else:
                out[filled : filled + len(piece)] = piece
            filled += len(piece)
        if size is not None and filled != size:
            raise _Refused(f"array data has {filled} bytes, the array needs {size}")
        return out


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
    if isinstance(obj, _LazyPayload):
        memo[key] = obj.read_as_object()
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

    def skip(self, n: int) -> int:
        """Move past ``n`` bytes without reading them; returns their file offset. Raises
        EOFError if the file holds fewer."""
        if n > self._left:
            raise EOFError
        offset = self._fh.tell()
        self._fh.seek(n, io.SEEK_CUR)
        self._left -= n
        return offset

    def read_at(self, offset: int, n: int) -> bytearray:
        """``n`` bytes at file ``offset`` into a new buffer; the stream position is kept."""
        out = bytearray(n)
        view = memoryview(out)
        here = self._fh.tell()
        try:
            self._fh.seek(offset)
            got = 0
            while got < n:
                k = self._fh.readinto(view[got:])
                if not k:
                    raise EOFError
                got += k
        finally:
            view.release()
            self._fh.seek(here)
        return out


def _short(err: BaseException, limit: int = 160) -> str:
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
