"""Refusal inside the unpickler (:class:`_Refused`) and the guard wrapping every allowed global."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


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
