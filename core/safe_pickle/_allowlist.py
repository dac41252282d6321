"""The allowed globals: (module, name) -> the guarded callable that replaces it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from core.safe_pickle._arrays import _frombuffer, _reconstruct, _scalar
from core.safe_pickle._builtins import (
    _bytearray,
    _bytes,
    _codecs_encode,
    _complex,
    _frozenset,
    _ordered_dict,
    _set,
)
from core.safe_pickle._dtypes import _make_dtype
from core.safe_pickle._refusal import _NDARRAY, _Guard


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
