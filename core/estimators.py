"""One registry of orientation estimators, used by the CLI, ``compare`` and the app.

Every estimator maps calibrated samples (``ts`` s, gyro rad/s, acc g, body frame) and a fixed
initial orientation ``q0`` (wxyz body -> world; default :func:`core.initial.initial_orientation`)
to one quaternion per sample, wxyz body -> world (for BROAD: sensor -> ENU).

Add a method with a small edit at the bottom of this file::

    register(EstimatorSpec("name", "one line", run_fn, iterative=False))

or, for a plain ``fn(samples, q0) -> (N, 4)`` function, ``register(from_function(...))``.
Heavy imports (JAX, optional baseline packages) happen inside the run functions, so importing
this module is cheap.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.data import ImuSamples
from core.errors import DataError, EstimationError
from core.estimate_types import EstimateOptions, EstimateResult, ProgressFn  # re-exported

RunFn = Callable[[ImuSamples, np.ndarray, EstimateOptions], EstimateResult]


@dataclass(frozen=True)
class EstimatorSpec:
    """A registered estimator.

    Attributes:
        name: registry key (``--method`` value).
        description: one line for help texts and tables.
        run: ``run(samples, q0, options) -> EstimateResult``.
        iterative: True if it has iterations / a cost history the app can animate.
        uses_magnetometer: False for 6-D methods (gyro + accelerometer; heading unobservable).
    """

    name: str
    description: str
    run: RunFn
    iterative: bool = False
    uses_magnetometer: bool = False


ESTIMATORS: dict[str, EstimatorSpec] = {}


def register(spec: EstimatorSpec) -> EstimatorSpec:
    """Add (or replace) ``spec`` in :data:`ESTIMATORS`; returns it."""
    ESTIMATORS[spec.name] = spec
    return spec


def from_function(
    name: str, description: str, fn: Callable[[ImuSamples, np.ndarray], np.ndarray]
) -> EstimatorSpec:
    """Wrap a non-iterative ``fn(samples, q0) -> (N, 4)`` as an :class:`EstimatorSpec`."""

    def run(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions) -> EstimateResult:
        t = time.perf_counter()
        quat = np.asarray(fn(samples, q0), dtype=np.float64)
        return EstimateResult(method=name, ts=np.asarray(samples.ts), quat=quat,
                              optimize_seconds=time.perf_counter() - t)

    return EstimatorSpec(name=name, description=description, run=run)


def check_samples(samples: ImuSamples) -> None:
    """Raise :class:`DataError` unless ``samples`` can be estimated on.

    The containers do not validate (the loaders do), so samples built in memory are checked
    here: ``ts`` (N,) finite, ``|t| <= 1e11`` s and strictly increasing; ``gyro`` and ``acc``
    (N, 3) finite numbers.
    """
    src = samples.source
    ts = np.asarray(samples.ts)
    if ts.ndim != 1 or ts.dtype.kind not in "iuf":
        raise DataError(src, f"timestamps must be a (N,) numeric array, got {ts.shape} {ts.dtype}")
    n = ts.shape[0]
    for name in ("gyro", "acc"):
        a = np.asarray(getattr(samples, name))
        if a.shape != (n, 3) or a.dtype.kind not in "iuf":
            raise DataError(src, f"{name} must be ({n}, 3) numbers, got {a.shape} {a.dtype}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise DataError(src, f"{name} is not finite (NaN or inf) at sample {k}")
    ts = ts.astype(np.float64)
    bad = ~(np.isfinite(ts) & (np.abs(ts) <= 1e11))
    if bad.any():
        k = int(np.argmax(bad))
        # float(): numpy 2 would print the scalar as np.float64(...)
        raise DataError(src, f"timestamp {float(ts[k])!r} at sample {k} is not finite seconds "
                        f"(|t| <= 1e11)")
    step = np.diff(ts)
    if not np.all(step > 0):
        k = int(np.argmax(~(step > 0))) + 1
        raise DataError(src, f"timestamps not strictly increasing at sample {k} "
                        f"({float(ts[k])!r} after {float(ts[k - 1])!r})")


def estimate(
    samples: ImuSamples,
    method: str = "pgd",
    *,
    q0: np.ndarray | None = None,
    iters: int | None = None,
    learning_rate: float | None = None,
    tol: float | None = None,
    progress: ProgressFn | None = None,
    **extra: Any,
) -> EstimateResult:
    """Run the estimator ``method`` on ``samples``.

    Args:
        samples: calibrated IMU samples (``ts`` s, gyro rad/s, acc g, body frame).
        method: a key of :data:`ESTIMATORS`.
        q0: (4,) fixed initial orientation wxyz body -> world; default: tilt from the
            accelerometer over the static start, yaw 0 (:func:`core.initial.initial_orientation`).
        iters, learning_rate, tol, progress: see :class:`EstimateOptions` (None = method default).
        **extra: method-specific options.

    Returns:
        :class:`EstimateResult` with ``seconds`` the wall time of this call (q0 included).

    Raises:
        DataError: unknown method or unusable samples. EstimationError: non-finite result.
    """
    from core.initial import initial_orientation

    t_start = time.perf_counter()
    spec = ESTIMATORS.get(method)
    if spec is None:
        raise DataError("method", f"unknown estimator {method!r}; choose one of "
                        f"{', '.join(sorted(ESTIMATORS))}")
    if len(samples) < 2:
        raise DataError(samples.source, "need at least 2 IMU samples to estimate")
    check_samples(samples)
    q0 = initial_orientation(samples) if q0 is None else np.asarray(q0, dtype=np.float64)
    if q0.shape != (4,) or not np.all(np.isfinite(q0)) or np.linalg.norm(q0) == 0:
        raise DataError("q0", f"initial orientation must be a finite (4,) quaternion, got {q0}")
    q0 = q0 / np.linalg.norm(q0)
    options = EstimateOptions(iters=iters, learning_rate=learning_rate, tol=tol,
                              progress=progress, extra=dict(extra))
    res = spec.run(samples, q0, options)
    quat = np.asarray(res.quat, dtype=np.float64)
    if quat.shape != (len(samples), 4) or not np.all(np.isfinite(quat)):
        raise EstimationError(f"{samples.source}: estimator {method!r} produced no finite "
                              f"(N, 4) trajectory (got shape {quat.shape})")
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return EstimateResult(
        method=method,
        ts=np.asarray(samples.ts, dtype=np.float64),
        quat=quat,
        iterations=int(res.iterations),
        final_cost=float(res.final_cost),
        cost_history=np.asarray(res.cost_history, dtype=np.float64),
        term_history={k: np.asarray(v, dtype=np.float64) for k, v in res.term_history.items()},
        seconds=time.perf_counter() - t_start,
        compile_seconds=float(res.compile_seconds),
        optimize_seconds=float(res.optimize_seconds),
        info=dict(res.info),
    )


# --------------------------------------------------------------------------------------------
# Built-in methods


def _run_integrate(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions
                   ) -> EstimateResult:
    from core.integration import integrate

    t = time.perf_counter()
    quat = np.asarray(integrate(samples, q0), dtype=np.float64)
    return EstimateResult(method="integrate", ts=np.asarray(samples.ts), quat=quat,
                          optimize_seconds=time.perf_counter() - t)


def _run_pgd(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions) -> EstimateResult:
    """Projected gradient descent on the seed's cost (equal weights by default).

    ``iters``/``learning_rate``/``tol`` map to :class:`core.optimizer.PGDConfig`'s
    ``iterations``, ``learning_rate`` and ``tol``; ``extra`` may set any other ``PGDConfig``
    field (e.g. ``gravity_weight``). Without an explicit ``chunk``, a command fuses
    :func:`_command_chunk` iterations per call (it has no stop button or step-size slider to
    answer between chunks; only the progress callback runs there).

    The result's ``cost_history`` / ``term_history`` hold the optimizer's kept records
    (:class:`core.cost_history.CostHistory`: every iteration up to ``history_limit // 2``,
    then decimated); ``info["cost_history_iterations"]`` gives each entry's iteration.
    """
    import dataclasses

    from core.optimizer import PGDConfig, PGDOptimizer

    names = {f.name for f in dataclasses.fields(PGDConfig)}
    changes: dict[str, Any] = {"chunk": _command_chunk(len(samples))}
    for key, value in (("iterations", options.iters), ("learning_rate", options.learning_rate),
                       ("tol", options.tol)):
        if value is not None:
            changes[key] = value
    for key, value in options.extra.items():
        if key not in names:
            raise DataError("options", f"unknown PGD option {key!r}; known: "
                            f"{', '.join(sorted(names))}")
        changes[key] = value
    try:
        config = PGDConfig(**changes)
    except (TypeError, ValueError) as err:
        raise DataError("options", f"invalid PGD settings: {err}") from None
    total = int(config.iterations)
    callback = None
    if options.progress is not None:
        report = options.progress

        def callback(iteration: int, cost: float) -> None:
            report(iteration, total, cost)

    opt = PGDOptimizer(samples, q0, config, progress=callback)
    opt.run()
    trajectory, records = opt.snapshot()
    hist = np.array([r.total for r in records], dtype=np.float64)
    terms = {name: np.array([r.terms[name] for r in records], dtype=np.float64)
             for name in (records[0].terms if records else {})}
    return EstimateResult(
        method="pgd",
        ts=np.asarray(samples.ts),
        quat=trajectory,
        iterations=int(records[-1].iteration) if records else 0,
        final_cost=float(hist[-1]) if hist.size else math.nan,
        cost_history=hist,
        term_history=terms,
        compile_seconds=float(opt.compile_seconds),
        optimize_seconds=float(opt.optimize_seconds),
        info={"config": dataclasses.asdict(config), "status": opt.status,
              "converged": bool(opt.converged), "diverged": bool(opt.diverged),
              "cost_history_iterations": [int(r.iteration) for r in records]},
    )


#: PGD iterations fused per call by a command, by recording length: about 50 ms per call at
#: ~40 ns per sample and iteration (measured: 0.2 ms/iteration at T = 5645, 21 ms at 500k), so
#: the per-call cost (dispatch, cost-row transfer, records, progress) is amortised and the
#: progress bar still moves several times a second.
_COMMAND_CHUNKS = (10, 20, 50, 100, 200)


def _command_chunk(n_samples: int) -> int:
    """Chunk size for a non-interactive PGD run of ``n_samples`` samples (one of
    :data:`_COMMAND_CHUNKS`, so few executables are compiled)."""
    target = 0.05 / (40e-9 * max(n_samples, 1))
    return max([c for c in _COMMAND_CHUNKS if c <= target], default=_COMMAND_CHUNKS[0])


register(EstimatorSpec(
    "integrate", "plain gyro integration q_{t+1} = q_t o exp([0, tau_t w_t / 2])",
    _run_integrate))
register(EstimatorSpec(
    "pgd", "projected gradient descent on the seed's cost (motion + gravity, equal weights)",
    _run_pgd, iterative=True))


# --------------------------------------------------------------------------------------------
# The second-order smoother (the default method and the project's best estimator) and the
# comparators (third-party baselines): registered here too so that the CLI, `compare` and the
# app see one list; their code is imported lazily inside the run functions.


def _run_smoother(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions
                  ) -> EstimateResult:
    from core.smoother import run_estimator

    return run_estimator(samples, q0, options)


def _baseline_run(name: str) -> RunFn:
    def run(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions) -> EstimateResult:
        from core.baselines import run_baseline

        t = time.perf_counter()
        quat = np.asarray(run_baseline(name, samples, q0), dtype=np.float64)
        return EstimateResult(method=name, ts=np.asarray(samples.ts), quat=quat,
                              optimize_seconds=time.perf_counter() - t)

    return run


register(EstimatorSpec(
    "smoother", "Gauss-Newton smoother: gyro motion + velocity states (gravity), gyro bias, "
    "Huber; banded O(T) solve (core.smoother)", _run_smoother, iterative=True))

#: comparators (optional extra imu-panorama[baselines]); descriptions in core.baselines
BASELINE_METHODS: tuple[tuple[str, str], ...] = (
    ("vqf_offline", "offline VQF 6-D (vqf, default params) [baselines]"),
    ("vqf", "online VQF 6-D (vqf, default params) [baselines]"),
    ("madgwick", "Madgwick 6-D (ahrs, beta 0.033) [baselines]"),
    ("mahony", "Mahony 6-D (ahrs, k_P 1, k_I 0.3) [baselines]"),
    ("ekf", "quaternion EKF 6-D (ahrs, frame NED) [baselines]"),
    ("fusion", "x-io Fusion 6-D (imufusion, gain 0.5) [baselines]"),
)
for _name, _description in BASELINE_METHODS:
    register(EstimatorSpec(_name, _description, _baseline_run(_name)))
