"""The cost records of an iterative estimator, kept in bounded memory.

A :class:`CostRecord` is the cost of one iterate; a :class:`CostHistory` holds them for a run
of any length in at most ``limit`` records (about 0.5 KB each):

* the first ``limit // 2`` iterations are kept verbatim (iterations ``0 .. limit//2 - 1``);
* after them, a reservoir keeps every ``stride``-th iteration (``iteration % stride == 0``);
  whenever it is full, ``stride`` doubles and every other kept record is dropped, so the
  reservoir always spans the whole run at an even spacing;
* the latest record is always kept (it is the cost of the current estimate).

So the records are increasing in ``iteration``, start with iteration 0, end with the latest,
and a run of 10^6 iterations uses the same memory as one of 10^4.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

#: Default number of records kept (about 2 MB).
DEFAULT_HISTORY_LIMIT = 4096


@dataclass(frozen=True)
class CostRecord:
    """Cost of the estimate after ``iteration`` updates.

    Attributes:
        iteration: number of updates applied (0 = initial estimate).
        total: weighted total cost.
        terms: weighted value of each term by name (e.g. ``{"motion": ..., "gravity": ...}``).
        learning_rate: the step size of the update that produced this estimate (for record 0,
            the configured one).
    """

    iteration: int
    total: float
    terms: Mapping[str, float]
    learning_rate: float


class CostHistory:
    """Bounded, decimated sequence of :class:`CostRecord` (see the module docstring).

    Not thread-safe by itself: the optimizer guards it with its lock and hands out
    :meth:`records` snapshots (tuples).

    Args:
        limit: most records held at any time (>= 4).
    """

    def __init__(self, limit: int = DEFAULT_HISTORY_LIMIT) -> None:
        if limit < 4:
            raise ValueError(f"history limit must be >= 4, got {limit}")
        self.limit = int(limit)
        self._head_size = self.limit // 2  # iterations kept verbatim
        self._reservoir_size = self.limit - self._head_size - 1  # one slot for the latest
        self._head: list[CostRecord] = []
        self._reservoir: list[CostRecord] = []
        self._latest: CostRecord | None = None
        self._latest_extra = False  # the latest is held only because it is the latest
        self._stride = 1

    @property
    def stride(self) -> int:
        """Spacing (iterations) of the records kept after the verbatim head."""
        return self._stride

    def keeps(self, iteration: int) -> bool:
        """True if a record of ``iteration`` would stay once it is no longer the latest (so a
        caller can skip building records that would be dropped)."""
        return iteration < self._head_size or iteration % self._stride == 0

    def append(self, record: CostRecord) -> None:
        """Add the record of a new iterate; ``record.iteration`` must exceed the latest's."""
        if self._latest is not None and record.iteration <= self._latest.iteration:
            raise ValueError(f"iteration {record.iteration} after {self._latest.iteration}: "
                             "records must increase in iteration")
        self._latest = record
        self._latest_extra = False
        if record.iteration < self._head_size:
            self._head.append(record)
            return
        if record.iteration % self._stride != 0:
            self._latest_extra = True
            return
        self._reservoir.append(record)
        if len(self._reservoir) > self._reservoir_size:
            self._stride *= 2
            self._reservoir = [r for r in self._reservoir if r.iteration % self._stride == 0]
            self._latest_extra = not self._reservoir or self._reservoir[-1] is not record

    def truncate(self, iteration: int) -> None:
        """Drop every record after ``iteration`` (the optimizer's divergence restore); the
        latest is then the last record kept (it may be older than ``iteration``)."""
        self._head = [r for r in self._head if r.iteration <= iteration]
        self._reservoir = [r for r in self._reservoir if r.iteration <= iteration]
        if self._latest is not None and self._latest.iteration > iteration:
            kept = self._reservoir or self._head
            self._latest = kept[-1] if kept else None
            self._latest_extra = False

    @property
    def latest(self) -> CostRecord | None:
        """The record of the current estimate (None when empty)."""
        return self._latest

    def records(self) -> tuple[CostRecord, ...]:
        """Snapshot: the kept records, increasing in iteration, the latest last."""
        extra = (self._latest,) if self._latest_extra and self._latest is not None else ()
        return (*self._head, *self._reservoir, *extra)

    def __len__(self) -> int:
        return len(self._head) + len(self._reservoir) + int(self._latest_extra)

    def __iter__(self) -> Iterator[CostRecord]:
        return iter(self.records())
