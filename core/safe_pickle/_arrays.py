"""Array reconstruction: shape, dtype and data-size checks, the caller's ``check_array`` before
the data is read, then ``np.frombuffer``; the allowed numpy callables return array proxies."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from core.safe_pickle._dtypes import _as_dtype
from core.safe_pickle._limits import MAX_NDIM
from core.safe_pickle._load_state import _LOAD
from core.safe_pickle._payload import _RAW_KINDS, _LazyPayload
from core.safe_pickle._refusal import _NDARRAY, _Refused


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
