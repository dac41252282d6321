"""numpy dtypes rebuilt from pickled arguments: only numeric and fixed-width string dtypes."""

from __future__ import annotations

from typing import Any

import numpy as np

from core.safe_pickle._limits import ALLOWED_DTYPE_KINDS
from core.safe_pickle._refusal import _Refused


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
