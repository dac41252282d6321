"""The unpickled object made real: proxies replaced by arrays, dtypes and bytes; nesting bounded."""

from __future__ import annotations

from typing import Any

import numpy as np

from core.safe_pickle._arrays import _ArrayProxy
from core.safe_pickle._dtypes import _DTypeProxy
from core.safe_pickle._limits import MAX_NESTING
from core.safe_pickle._payload import _LazyPayload
from core.safe_pickle._refusal import _Guard, _Refused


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
