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

The package re-exports every name; import from ``core.safe_pickle``. One module per job:

* ``_limits``: the size limits (:data:`MAX_OPCODES`, :data:`LAZY_PAYLOAD_BYTES`, ...),
  :data:`ArrayCheck`, :func:`env_limit`, :func:`max_file_bytes`.
* ``_refusal``: ``_Refused`` (raised inside the unpickler) and ``_Guard`` (an allowed global).
* ``_reader``: ``_BoundedReader``, the stream never read past the size checked at open.
* ``_payload``: ``_LazyPayload``, a large counted string still in the file.
* ``_load_state``: the load in progress (``check_array`` and the current dict key).
* ``_dtypes``: dtype proxies and the dtype checks.
* ``_arrays``: array reconstruction, shape / size checks and ``check_array`` before the data.
* ``_builtins``: the allowed builtins, accepting plain values only.
* ``_allowlist``: :data:`ALLOWED_GLOBALS`.
* ``_unpickler``: :class:`RestrictedUnpickler`, the opcode loop.
* ``_finish``: proxies replaced by real objects, nesting bounded.
* ``_files``: :func:`check_file` (and the open used by the loader).
* ``_load``: :func:`load_pickle` and its one-line errors.
"""

from core.safe_pickle._allowlist import ALLOWED_GLOBALS
from core.safe_pickle._files import check_file
from core.safe_pickle._limits import (
    ALLOWED_DTYPE_KINDS,
    DEFAULT_MAX_FILE_BYTES,
    LAZY_PAYLOAD_BYTES,
    MAX_FILE_BYTES_ENV,
    MAX_NDIM,
    MAX_NESTING,
    MAX_OPCODES,
    ArrayCheck,
    env_limit,
    max_file_bytes,
)
from core.safe_pickle._load import load_pickle
from core.safe_pickle._unpickler import RestrictedUnpickler

__all__ = [
    "ALLOWED_DTYPE_KINDS",
    "ALLOWED_GLOBALS",
    "DEFAULT_MAX_FILE_BYTES",
    "LAZY_PAYLOAD_BYTES",
    "MAX_FILE_BYTES_ENV",
    "MAX_NDIM",
    "MAX_NESTING",
    "MAX_OPCODES",
    "ArrayCheck",
    "RestrictedUnpickler",
    "check_file",
    "env_limit",
    "load_pickle",
    "max_file_bytes",
]
