"""Second-order (Gauss-Newton) orientation smoother on the tangent space of SO(3).

The smoother solves a batch least-squares problem over the whole recording, like the seed's
PGD cost, but with a better model and a solver that converges in a handful of steps:

State per sample ``t`` (``T`` samples), a block of ``n = 9`` tangent-space unknowns:

* ``q_t``: orientation, unit quaternion ``(w, x, y, z)`` body -> world; perturbed on the right,
  ``q_t <- q_t o exp([0, delta_t / 2])`` (``delta_t`` in radians, body frame).
* ``v_t``: world-frame velocity in m/s (world z up).
* ``bg_t``: gyroscope bias in rad/s (body frame); a slow random walk (nearly constant).

Residuals (each whitened by its standard deviation, so the weights are *noise densities* and
one setting carries across sampling rates, 100 Hz course rig and 286 Hz BROAD):

* motion (gyro), per step ``t -> t+1`` with ``tau_t = ts[t+1] - ts[t]`` and the step's rate
  ``w_t = (gyro(t) + gyro(t+1)) / 2`` read ``gyro_delay`` later (``gyro_timing``)::

      r_m = Log( Exp(tau_t (w_t - bg_t))^T R_t^T R_{t+1} ),     std = gyro_noise * sqrt(tau_t)

  down-weighted by ``saturated_weight`` on steps where a gyro channel is clipped or stuck
  (``ImuSamples.gyro_saturated``), where the reading is also replaced by the rate interpolated
  across the run (``fill_saturated``).
* velocity (accelerometer; gravity information that survives linear accelerations)::

      r_v = v_{t+1} - v_t - tau_t g0 (R_t a_t - e3),        std = acc_noise * sqrt(tau_t)

  with a Huber loss (threshold ``huber_k`` standard deviations) so tapping / vibration / shocks
  do not pull the tilt.
* velocity prior ``r_p = v_t`` with std ``velocity_std * sqrt(velocity_time / tau_t)``: keeps the
  velocity bounded (the mean linear acceleration over a window is the velocity change over its
  length, close to zero), so over long windows the world-frame mean of ``R_t a_t`` is ``e3``.
* gyro bias random walk ``bg_{t+1} - bg_t`` (std ``gyro_bias_walk * sqrt(tau_t)``) and a
  prior on ``bg_0``. (An accelerometer-bias state was tried and dropped: on the shared sets
  it traded tilt for bias and made roll/pitch worse.)
* gauge: the heading (rotation about world z) is unobservable without a magnetometer; a
  prior on the yaw component of ``delta_0`` keeps the initial heading of the initialisation.
* optional absolute-orientation priors (:class:`OrientationPriors`, e.g. camera rotations)
  ``r_i = Log(target_i^-1 q_i)`` (body frame), whitened by ``sigma_rad``, Huber loss; they fix
  the heading, so the gauge prior above is dropped when they are given. They are unary (one
  sample each), so they add to diagonal blocks only.

Every residual links at most two neighbouring samples (the priors one), so the Gauss-Newton
matrix is block tridiagonal. With the unknowns of a sample ordered (velocity, orientation,
bias) for the solver its non-zeros lie within ``KD = 11`` of the diagonal; it is assembled
straight into LAPACK's lower band storage (:class:`NormalEquations`) and solved by a banded
Cholesky factorisation (``dpbtrf`` / ``dpbtrs``): O(T KD^2) time, O(T) memory per
iteration (see ``docs/estimation.md`` for the design and the measured alternatives). The
near-constant bias is a slow random walk instead of single global variables, which keeps
the matrix banded (no arrowhead / Schur complement needed).

Initialisation: plain gyro integration (:func:`core.integration.integrate`) from ``q_0`` (the
caller's, usually :func:`core.initial.initial_orientation`: tilt from the accelerometer over
the static start), zero velocity and zero bias (the calibration already removed the
static-start gyro mean).

Units: seconds, rad/s, accelerations in g (``+1 g`` on the up axis at rest), velocities in m/s.

Modules: :mod:`core.smoother_model` (settings, priors, state, problem data, residuals, cost,
retraction), :mod:`core.smoother_band` (the banded Gauss-Newton system: assembly and solve),
this one (the iteration: :class:`Smoother`, :func:`smooth`, the registry adapter); the names
they share are re-exported here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import LinAlgError

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError, EstimationError
from core.estimate_types import EstimateOptions, EstimateResult
from core.smoother_band import KD, NormalEquations, _normal_equations
from core.smoother_model import (
    BLOCK,
    G0,
    OrientationPriors,
    SmootherParams,
    SmootherState,
    _build_problem,
    _cost,
    _residuals,
    _retract,
    add_band_terms,
)

__all__ = ["BLOCK", "G0", "KD", "NormalEquations", "OrientationPriors", "Smoother",
           "SmootherParams", "SmootherResult", "SmootherState", "run_estimator", "smooth"]


@dataclass
class SmootherResult:
    """Outcome of :meth:`Smoother.run`.

    Attributes:
        state: final :class:`SmootherState`.
        cost_history: cost (robust sum of squared whitened residuals / 2) before the first
            iteration and after each one.
        iterations: Gauss-Newton iterations done.
        seconds: wall time of the iterations.
    """

    state: SmootherState
    cost_history: list[float] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0

    @property
    def quat(self) -> np.ndarray:
        """(T, 4) wxyz body -> world."""
        return self.state.quat


#: problems with at least this many samples run the numba-compiled pass when numba is installed
#: (:mod:`core.smoother_jit`, imported on first use): the first use in a process costs
#: ~0.25 s to import numba and ~0.2-0.35 s to load the cached machine code (4-5 s to compile
#: it when the cache is empty), while it saves ~8 us per sample per solve (BROAD 01,
#: 56,940 samples: 0.27 s CPU instead of 0.74-0.94 s). Smaller problems stay on numpy.
JIT_MIN_SAMPLES = 20_000


def _jit_module():
    """:mod:`core.smoother_jit` if numba is importable (and not disabled), else None."""
    try:
        from core import smoother_jit
    except ImportError:  # pragma: no cover - smoother_jit itself guards the numba import
        return None
    return smoother_jit if smoother_jit.AVAILABLE else None


class Smoother:
    """Gauss-Newton smoother; step-wise like the PGD optimizer (``run(n)``, ``trajectory``).

    Args:
        samples: calibrated IMU samples (gyro rad/s, acc g, body frame), at least 2.
        q0: (4,) initial orientation wxyz body -> world (tilt from the accelerometer).
        params: :class:`SmootherParams` (defaults: the project's one setting).
        q_init: optional (T, 4) initial trajectory (default: gyro integration from ``q0``).
        priors: optional :class:`OrientationPriors` (absolute orientations at some samples,
            e.g. from the camera); when given, the heading-gauge prior is dropped.
        use_jit: run the numba-compiled pass (same model and result to rounding); default
            (None): when numba is installed and there are >= :data:`JIT_MIN_SAMPLES`
            samples. True without numba falls back to numpy.
    """

    def __init__(self, samples: ImuSamples, q0: np.ndarray,
                 params: SmootherParams | None = None, q_init: np.ndarray | None = None,
                 priors: OrientationPriors | None = None, use_jit: bool | None = None) -> None:
        self.params = params or SmootherParams()
        self.params.validate()
        T = len(samples)
        if T < 2:
            raise DataError(samples.source, "the smoother needs at least 2 samples")
        if not (np.isfinite(samples.gyro).all() and np.isfinite(samples.acc).all()):
            raise DataError(samples.source, "non-finite IMU samples")
        if np.any(np.diff(samples.ts) <= 0):
            raise DataError(samples.source, "timestamps must be strictly increasing")
        q0 = quat.normalize(np.asarray(q0, dtype=np.float64))
        if use_jit is None:
            use_jit = T >= JIT_MIN_SAMPLES
        self._jit = _jit_module() if use_jit else None
        # the compiled pass does not read the numpy assembly's per-sample 3 x 3 terms
        self._pb = _build_problem(samples, q0, self.params, priors,
                                  band_terms=self._jit is None)
        if q_init is None and self._jit is not None:
            qi = np.empty((T, 4))
            gyro = np.ascontiguousarray(samples.gyro, dtype=np.float64)  # as measured
            self._jit.integrate(np.ascontiguousarray(self._pb.tau), gyro, q0, qi)
        elif q_init is None:
            from core.integration import integrate

            qi = np.asarray(integrate(samples, q0), dtype=np.float64)
        else:
            qi = quat.normalize(np.asarray(q_init, dtype=np.float64))
        if qi.shape != (T, 4) or not np.isfinite(qi).all():
            raise DataError("q_init", f"initial trajectory must be ({T}, 4) finite, got "
                            f"{qi.shape}")
        z = np.zeros((T, 3))
        self.state = SmootherState(quat=qi, velocity=z.copy(), gyro_bias=z.copy())
        self._work: np.ndarray | None = None  # band storage, reused by every iteration
        #: whether the steps run the numba-compiled pass (:mod:`core.smoother_jit`); setting it
        #: to False switches to the numpy path
        self.use_jit = self._jit is not None
        if self.use_jit:
            self._res: dict[str, np.ndarray] | None = None
            # the assembly at the initial state gives its cost and serves the first step
            self.cost_history: list[float] = [self._jit_assemble()]
        else:
            self._res = _residuals(self._pb, self.state)  # residuals of self.state
            self.cost_history = [_cost(self._pb, self.state, self.params, self._res)]
        self.iterations = 0
        self.converged = False
        #: wall seconds spent so far in assembly, factorisation + solve, and line search (the
        #: compiled pass without priors factorises inside the assembly; its first assembly is
        #: done here, in __init__)
        self.timings: dict[str, float] = {"assembly": 0.0, "solve": 0.0, "line_search": 0.0}

    @property
    def trajectory(self) -> np.ndarray:
        """(T, 4) current orientation estimate, wxyz body -> world."""
        return self.state.quat

    def _jit_args(self) -> tuple:
        pb, p = self._pb, self.params
        if not hasattr(self, "_jargs"):
            c = np.ascontiguousarray
            self._jargs = (c(pb.tau), c(pb.gyro), c(pb.acc), c(pb.w_motion), c(pb.w_vel),
                           c(pb.w_vprior), c(pb.w_bg_walk), float(p.huber_k),
                           1.0 / p.gyro_bias_std**2)
        return self._jargs

    def _jit_cost(self, st: SmootherState) -> float:
        c = self._jit.cost(st.quat, st.velocity, st.gyro_bias, *self._jit_args())
        if self._pb.prior_index.size:
            c += self._jit.prior_terms(self._pb, st.quat)[3]
        return float(c)

    def _jit_assemble(self) -> float:
        """Assemble the compiled pass's band and gradient at ``self.state`` (with the priors);
        returns the cost there (== :meth:`_jit_cost`). The band then stays valid for the
        next :meth:`_jit_step` until the factorisation overwrites it."""
        p, pb, st = self.params, self._pb, self.state
        T = st.quat.shape[0]
        if not hasattr(self, "_jband"):  # band storage, gradient and step, reused
            self._jband = np.empty((T * BLOCK, KD + 1))
            self._jgrad = np.empty((T, BLOCK))
            self._jdx = np.empty((T, BLOCK))
        gauge = np.zeros((3, 3))
        if pb.use_gauge:
            gauge = np.outer(pb.yaw_axis0, pb.yaw_axis0) / p.yaw_prior_std**2
        # without priors the factorisation + forward substitution run inside the assembly
        self._jfactored = not pb.prior_index.size
        c, self._jinfo = self._jit.assemble(
            st.quat, st.velocity, st.gyro_bias, *self._jit_args(), gauge, self._jband,
            self._jgrad, self._jdx.reshape(-1), self._jfactored)
        if pb.prior_index.size:
            idx, Hp, gp, cp = self._jit.prior_terms(pb, st.quat)
            self._jit.add_priors(self._jband, self._jgrad, idx, Hp, gp)
            c += cp
        self._jassembled = True
        return float(c)

    def _jit_step(self) -> float:
        """:meth:`step` through the compiled pass (same model and solver order). The first
        step reuses the assembly done for the initial cost in ``__init__``."""
        st = self.state
        T = st.quat.shape[0]
        t0 = time.perf_counter()
        if not self._jassembled:
            self._jit_assemble()
        self._jassembled = False  # the factorisation below overwrites the band
        band, g = self._jband, self._jgrad
        t1 = time.perf_counter()
        dx = self._jdx  # the step, solved in place (used before the next assembly)
        if self._jfactored:  # factorised + forward-substituted by the assembly
            info = self._jinfo
            if info == 0:
                self._jit.back_substitute(band, dx.reshape(-1))
        else:
            np.negative(g, out=dx)
            info = self._jit.cholesky_solve(band, dx.reshape(-1))
        if info != 0:  # pragma: no cover - the priors keep H positive definite
            raise EstimationError("smoother: normal equations not positive definite "
                                  f"(banded Cholesky failed at row {info})")
        t2 = time.perf_counter()
        self.timings["assembly"] += t1 - t0
        self.timings["solve"] += t2 - t1
        c0 = self.cost_history[-1]
        step = 1.0
        qn, vn, bn = np.empty((T, 4)), np.empty((T, 3)), np.empty((T, 3))
        try:
            for _ in range(8):
                self._jit.retract(st.quat, st.velocity, st.gyro_bias, dx, step, qn, vn, bn)
                trial = SmootherState(quat=qn, velocity=vn, gyro_bias=bn)
                c = self._jit_cost(trial)
                if np.isfinite(c) and c <= c0:
                    break
                step *= 0.5
            else:
                self.converged = True
                return c0
        finally:
            self.timings["line_search"] += time.perf_counter() - t2
        self.state = SmootherState(quat=qn, velocity=vn, gyro_bias=bn)
        return self._accept(c0, c)

    def _accept(self, c0: float, c: float) -> float:
        """Book an accepted step from cost ``c0`` to ``c``; converged once the relative
        decrease is below ``params.tol``. Returns ``c``."""
        self.iterations += 1
        self.cost_history.append(c)
        if (c0 - c) <= self.params.tol * max(c0, 1e-300):
            self.converged = True
        return c

    def step(self) -> float:
        """One Gauss-Newton iteration (with step halving if the cost rises); returns the cost."""
        if self.use_jit and self._jit is not None:
            return self._jit_step()
        p = self.params
        t0 = time.perf_counter()
        if self._work is None:
            self._work = np.empty((self.state.quat.shape[0], BLOCK, KD + 1))
            add_band_terms(self._pb)  # left out when the problem was built for the jit path
        ne = _normal_equations(self._pb, self.state, p, self._res, self._work)
        t1 = time.perf_counter()
        try:
            dx = ne.solve(-ne.grad, overwrite=True)
        except LinAlgError as err:  # pragma: no cover - the priors keep H positive definite
            raise EstimationError(
                f"smoother: normal equations not positive definite ({err})") from err
        t2 = time.perf_counter()
        self.timings["assembly"] += t1 - t0
        self.timings["solve"] += t2 - t1
        c0 = self.cost_history[-1]
        step = 1.0
        try:
            for _ in range(8):
                trial = _retract(self.state, dx, step)
                res = _residuals(self._pb, trial)
                c = _cost(self._pb, trial, p, res)
                if np.isfinite(c) and c <= c0:
                    break
                step *= 0.5
            else:
                self.converged = True
                return c0
        finally:
            self.timings["line_search"] += time.perf_counter() - t2
        self.state = trial
        self._res = res
        return self._accept(c0, c)

    def run(self, n: int | None = None) -> SmootherResult:
        """Run up to ``n`` (default ``params.max_iterations``) iterations or until converged."""
        n = self.params.max_iterations if n is None else n
        t0 = time.perf_counter()
        for _ in range(n):
            if self.converged:
                break
            self.step()
        if not np.isfinite(self.state.quat).all():
            raise EstimationError("smoother: non-finite trajectory")
        return SmootherResult(state=self.state, cost_history=list(self.cost_history),
                              iterations=self.iterations, seconds=time.perf_counter() - t0)


def smooth(samples: ImuSamples, q0: np.ndarray, params: SmootherParams | None = None,
           **overrides: float) -> SmootherResult:
    """Run the smoother to convergence. ``overrides`` replace fields of ``params``."""
    params = params or SmootherParams()
    if overrides:
        params = replace(params, **overrides)
    return Smoother(samples, q0, params).run()


def run_estimator(samples: ImuSamples, q0: np.ndarray, options: EstimateOptions
                  ) -> EstimateResult:
    """Registry adapter (:mod:`core.estimators`): ``iters`` / ``tol`` of ``options`` map to
    ``max_iterations`` / ``tol`` and ``extra`` holds :class:`SmootherParams` fields."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(SmootherParams)}
    changes: dict[str, object] = {}
    if options.iters is not None:
        changes["max_iterations"] = int(options.iters)
    if options.tol is not None:
        changes["tol"] = float(options.tol) if options.tol > 0 else 1e-300
    for key, value in options.extra.items():
        if key not in names:
            raise DataError("options", f"unknown smoother option {key!r}; known: {sorted(names)}")
        changes[key] = value
    params = replace(SmootherParams(), **changes)
    sm = Smoother(samples, q0, params)
    total = params.max_iterations
    t0 = time.perf_counter()
    while sm.iterations < total and not sm.converged:
        sm.step()
        if options.progress is not None:
            options.progress(sm.iterations, total, sm.cost_history[-1])
    seconds = time.perf_counter() - t0
    hist = np.asarray(sm.cost_history, dtype=np.float64)
    return EstimateResult(
        method="smoother", ts=np.asarray(samples.ts), quat=np.asarray(sm.trajectory),
        iterations=sm.iterations, final_cost=float(hist[-1]), cost_history=hist,
        optimize_seconds=seconds,
        info={"params": dataclasses.asdict(params), "converged": bool(sm.converged),
              "gyro_bias_mean_rad_s": [float(x) for x in sm.state.gyro_bias.mean(axis=0)],
              "step_seconds": {k: float(v) for k, v in sm.timings.items()}},
    )
