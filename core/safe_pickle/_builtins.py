"""The allowed builtins (``set``, ``frozenset``, ``complex``, ``bytes``, ``bytearray``,
``OrderedDict``, ``_codecs.encode``), each accepting plain values only."""

from __future__ import annotations

import collections
from typing import Any

from core.safe_pickle._payload import _LazyPayload
from core.safe_pickle._refusal import _Refused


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


def _materialised(value: Any) -> Any:
    return value.read_as_object() if isinstance(value, _LazyPayload) else value
