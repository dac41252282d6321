"""The estimator registry's value types: options in, result out (no estimator code).

They live below both :mod:`core.estimators` (the registry, which re-exports them) and the
estimators it runs (e.g. :mod:`core.smoother`), so neither imports the other at module level.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: progress(iterations_done, iterations_total, current_cost)
ProgressFn = Callable[[int, int, float], None]


@dataclass(frozen=True)
class EstimateOptions:
    """Options passed to an estimator's run function (None = the method's own default).

    Attributes:
        iters: maximum number of iterations (iterative methods only).
        learning_rate: step size of projected gradient descent (unitless step on the
            sphere; :attr:`core.optimizer.PGDConfig.learning_rate`).
        tol: stop when the relative cost decrease per iteration falls below ``tol``;
            0 runs all ``iters`` iterations.
        progress: called after each block of iterations as ``progress(done, total, cost)``.
        extra: method-specific options (e.g. cost weights), passed through unchanged.
    """

    iters: int | None = None
    learning_rate: float | None = None
    tol: float | None = None
    progress: ProgressFn | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EstimateResult:
    """What an estimator returns.

    Attributes:
        method: registry name.
        ts: (N,) the input's own timestamps, seconds.
        quat: (N, 4) wxyz body -> world, one row per IMU sample, unit norm.
        iterations: iterations run (0 for non-iterative methods).
        final_cost: cost of the returned trajectory (NaN if the method has no cost).
        cost_history: total cost of the initial estimate and after each iteration,
            (iterations + 1,) (empty for methods without a cost). PGD keeps a bounded
            history: beyond ``PGDConfig.history_limit // 2`` iterations it is decimated, and
            ``info["cost_history_iterations"]`` gives each entry's iteration.
        term_history: per-term weighted cost history, name -> same length as
            ``cost_history``.
        seconds: wall time of the whole estimate (set by :func:`estimate`).
        compile_seconds: JIT compilation time (0 if none).
        optimize_seconds: time of the iterations alone (or of the whole method if not
            iterative).
        info: method-specific facts (configuration used, divergence, ...), JSON-friendly.
    """

    method: str
    ts: np.ndarray
    quat: np.ndarray
    iterations: int = 0
    final_cost: float = math.nan
    cost_history: np.ndarray = field(default_factory=lambda: np.zeros(0))
    term_history: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: float = 0.0
    compile_seconds: float = 0.0
    optimize_seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
