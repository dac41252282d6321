"""The load in progress (caller's ``check_array``, the current dict key): a context variable."""

from __future__ import annotations

import contextvars
from dataclasses import dataclass

from core.safe_pickle._limits import ArrayCheck


@dataclass
class _LoadState:
    """What the array builder needs to know about the load in progress."""

    check_array: ArrayCheck | None
    key: str | None = None


_LOAD: contextvars.ContextVar[_LoadState] = contextvars.ContextVar("safe_pickle_load")
