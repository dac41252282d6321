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

Every residual links at most two neighbouring samples, so the Gauss-Newton normal equations
are block tridiagonal: they are stored in LAPACK lower banded form (``9 T`` rows, bandwidth
``2 n - 1 = 17``) and solved by a banded Cholesky factorisation
(:func:`scipy.linalg.cholesky_banded` / :func:`scipy.linalg.cho_solve_banded`), O(T) time and
memory per iteration. The near-constant bias is a slow random walk instead of single global
variables, which keeps the matrix banded (no arrowhead / Schur complement needed).

Initialisation: plain gyro integration (:func:`core.integration.integrate`) from ``q_0`` (the
caller's, usually :func:`core.initial.initial_orientation`: tilt from the accelerometer over
the static start), zero velocity and zero bias (the calibration already removed the
static-start gyro mean).

Units: seconds, rad/s, accelerations in g (``+1 g`` on the up axis at rest), velocities in m/s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import LinAlgError, cho_solve_banded, cholesky_banded

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError, EstimationError

#: Standard gravity, m/s^2 (converts the accelerometer's g to the velocity's m/s).
G0 = 9.80665

#: Tangent-space unknowns per sample: orientation (3), velocity (3), gyro bias (3).
BLOCK = 9
_TH, _V, _BG = slice(0, 3), slice(3, 6), slice(6, 9)
_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SmootherParams:
    """Noise model and solver settings of :class:`Smoother` (one default for all data sets).

    The defaults were chosen once, on the shared ECE276A sets 1-6 (100 Hz) and a subset of the
    shared BROAD trials (286 Hz) together, by a coarse one-at-a-time grid over ``gyro_noise``,
    ``acc_noise``, ``velocity_std`` and the bias priors (see ``docs/benchmarks.md``); they are
    never changed per set.

    Attributes:
        gyro_noise: gyroscope noise density, rad/s/sqrt(Hz) (angle random walk); it also absorbs
            the gyro scale / axis errors and the sampling jitter of a real rig, so it is larger
            than a datasheet value. Default 0.03.
        acc_noise: accelerometer noise density driving the velocity states, m/s^2/sqrt(Hz)
            (velocity random walk); also absorbs calibration errors. Default 0.3.
        velocity_std: prior standard deviation of the world-frame velocity, m/s. Default 0.5.
        velocity_time: time constant of the velocity prior, s: the prior on one sample has
            weight ``tau_t / velocity_time``, so its total strength per second is rate
            independent. Default 1.0.
        gyro_bias_walk: gyro bias random walk, rad/s/sqrt(s). Default 1e-4.
        gyro_bias_std: prior std of the initial gyro bias (after calibration removed the
            static-start mean), rad/s. Default 0.003.
        huber_k: Huber threshold of the velocity residual, in standard deviations. Default 3.
            With the default (inflated) noise densities it is rarely reached on the shared
            sets (1.5, 3 and 100 give the same roll/pitch): robustness to tapping and
            vibration comes mostly from the velocity formulation (a shock integrates to a
            small velocity change); the Huber loss guards against gross outliers.
        saturated_weight: factor on the motion-residual information of steps where a gyro
            channel is saturated or stuck (the measured rate is wrong there). Default 1e-2.
        fill_saturated: replace the gyro reading of saturated / stuck samples by the rate
            interpolated linearly (in time) between the valid samples around the run, so the
            weak motion residual there pulls towards a plausible bridge. Default True.
        gyro_timing: which rate drives the step ``t -> t+1``: ``"end"`` the sample at ``t+1``
            (the convention of VQF, Madgwick, Mahony and Fusion: a sample drives the update
            into its own time stamp), ``"mid"`` the mean of both (trapezoid), ``"start"`` the
            sample at ``t`` (the seed's motion model). Default ``"mid"``.
        gyro_delay: s, how much the gyro signal lags the motion (the group delay of the IMU's
            internal low-pass filter); the rates are read at ``ts + gyro_delay`` (linear
            interpolation). Default 0.0035: chosen on the shared data, where it is worth
            0.4-0.8 deg of inclination on BROAD's fast trials (286 Hz) and changes roll/pitch
            on the course sets (100 Hz) by < 0.01 deg.
        yaw_prior_std: std of the heading gauge prior on the first sample, rad. Default 1e-3.
        max_iterations: Gauss-Newton iterations at most. Default 10.
        tol: stop when the relative cost decrease of an iteration is below this. Default 1e-4
            (the tilt has converged after 2-4 iterations; smaller values only let the
            unobservable heading creep for more iterations).
    """

    gyro_noise: float = 0.03
    acc_noise: float = 0.3
    velocity_std: float = 0.5
    velocity_time: float = 1.0
    gyro_bias_walk: float = 1e-4
    gyro_bias_std: float = 0.003
    huber_k: float = 3.0
    saturated_weight: float = 1e-2
    fill_saturated: bool = True
    gyro_timing: str = "mid"
    gyro_delay: float = 0.0035
    yaw_prior_std: float = 1e-3
    max_iterations: int = 10
    tol: float = 1e-4

    def validate(self) -> None:
        """Raise :class:`DataError` on a non-positive noise value or iteration count."""
        for name in ("gyro_noise", "acc_noise", "velocity_std", "velocity_time",
                     "gyro_bias_walk", "gyro_bias_std", "huber_k", "saturated_weight",
                     "yaw_prior_std"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise DataError("smoother parameters", f"{name} must be > 0, got {value}")
        if self.gyro_timing not in ("start", "mid", "end"):
            raise DataError("smoother parameters", "gyro_timing must be 'start', 'mid' or "
                            f"'end', got {self.gyro_timing!r}")
        if not (np.isfinite(self.gyro_delay) and abs(self.gyro_delay) < 1.0):
            raise DataError("smoother parameters", "gyro_delay must be finite, |d| < 1 s")
        if self.max_iterations < 0:
            raise DataError("smoother parameters", "max_iterations must be >= 0")


@dataclass(frozen=True)
class OrientationPriors:
    """Unary absolute-orientation factors on IMU samples (e.g. from the camera).

    Each prior adds the residual ``r_i = Log(target_i^-1 q_index_i)`` (rad, body frame: the
    right perturbation of the sample's orientation) whitened by ``sigma_rad`` and under a Huber
    loss with threshold ``huber_k`` on the whitened norm. When priors are given, the smoother
    drops its heading-gauge prior on sample 0 (the priors fix the heading). A prior touches
    one sample only, so the normal equations stay block tridiagonal.

    Attributes:
        index: (M,) int, IMU sample indices, ``0 <= index < T``; need not be unique.
        quat: (M, 4) target orientations, wxyz body -> world.
        sigma_rad: (M,) or (M, 3) standard deviation of the body-frame tangent error, rad.
        huber_k: Huber threshold on the whitened residual norm. Default 3.
    """

    index: np.ndarray
    quat: np.ndarray
    sigma_rad: np.ndarray
    huber_k: float = 3.0

    def checked(self, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate against ``T`` samples; returns ``(index (M,), unit quat (M, 4),
        information (M, 3) = 1 / sigma^2)``. Raises :class:`DataError` on bad input."""
        src = "orientation priors"
        idx = np.asarray(self.index)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise DataError(src, f"index must be a (M,) int array, got {idx.shape} {idx.dtype}")
        m = idx.shape[0]
        if m and (idx.min() < 0 or idx.max() >= T):
            raise DataError(src, f"index must lie in [0, {T}), got {int(idx.min())}.."
                            f"{int(idx.max())}")
        q = np.asarray(self.quat, dtype=np.float64)
        if q.shape != (m, 4) or not np.isfinite(q).all():
            raise DataError(src, f"quat must be ({m}, 4) finite numbers, got {q.shape}")
        nq = np.linalg.norm(q, axis=1)
        if np.any(nq < 1e-12):
            raise DataError(src, "quat has a zero row")
        sig = np.asarray(self.sigma_rad, dtype=np.float64)
        if sig.shape == (m,):
            sig = np.repeat(sig[:, None], 3, axis=1)
        if sig.shape != (m, 3) or not (np.isfinite(sig).all() and np.all(sig > 0)):
            raise DataError(src, f"sigma_rad must be ({m},) or ({m}, 3) positive numbers, "
                            f"got {np.shape(self.sigma_rad)}")
        k = float(self.huber_k)
        if not (np.isfinite(k) and k > 0):
            raise DataError(src, f"huber_k must be > 0, got {self.huber_k}")
        return idx.astype(np.int64), q / nq[:, None], 1.0 / sig**2


@dataclass
class SmootherState:
    """The current estimate (all arrays have one row per IMU sample).

    Attributes:
        quat: (T, 4) unit quaternions (w, x, y, z), body -> world.
        velocity: (T, 3) world-frame velocity, m/s.
        gyro_bias: (T, 3) gyro bias, rad/s, body frame.
    """

    quat: np.ndarray
    velocity: np.ndarray
    gyro_bias: np.ndarray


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


# ----------------------------------------------------------------------------- SO(3) helpers


def _hat(v: np.ndarray) -> np.ndarray:
    """Skew matrices ``[v]x`` (..., 3, 3) with ``[v]x u = v x u``."""
    z = np.zeros(v.shape[:-1])
    return np.stack([
        np.stack([z, -v[..., 2], v[..., 1]], -1),
        np.stack([v[..., 2], z, -v[..., 0]], -1),
        np.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def _jr(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3), ``Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d)``, (..., 3, 3)."""
    th2 = np.sum(phi * phi, -1)
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    th2s = np.where(small, 1.0, th2)
    a = np.where(small, 0.5 - th2 / 24.0, (1 - np.cos(th)) / th2s)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - np.sin(th)) / (th2s * th))
    K = _hat(phi)
    return np.eye(3) - a[..., None, None] * K + b[..., None, None] * (K @ K)


def _jr_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian of SO(3), ``Log(Exp(phi) Exp(d)) ~ phi + Jr^-1(phi) d``."""
    th2 = np.sum(phi * phi, -1)
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                 1.0 / np.where(small, 1.0, th2)
                 - (1 + np.cos(th)) / (2 * th * np.where(small, 1.0, np.sin(th))))
    K = _hat(phi)
    return np.eye(3) + 0.5 * K + c[..., None, None] * (K @ K)


# ----------------------------------------------------------------------------- the problem


@dataclass(frozen=True)
class _Problem:
    """Data of one smoothing problem, precomputed once."""

    tau: np.ndarray  # (T-1,) s
    gyro: np.ndarray  # (T-1, 3) rad/s used on step t
    acc: np.ndarray  # (T-1, 3) g used on step t
    w_motion: np.ndarray  # (T-1,) information of the motion residual, 1/rad^2
    w_vel: np.ndarray  # (T-1,) information of the velocity residual, (m/s)^-2
    w_vprior: np.ndarray  # (T,) information of the velocity prior, (m/s)^-2
    w_bg_walk: np.ndarray  # (T-1,)
    yaw_axis0: np.ndarray  # (3,) world z in the body frame of the initial sample
    use_gauge: bool = True  # heading-gauge prior on sample 0 (dropped when priors are given)
    prior_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (M,)
    prior_quat_inv: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (M, 4)
    prior_info: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) 1/rad^2
    prior_k: float = 3.0


def _build_problem(samples: ImuSamples, q0: np.ndarray, p: SmootherParams,
                   priors: OrientationPriors | None = None) -> _Problem:
    ts = np.asarray(samples.ts, dtype=np.float64)
    tau = np.diff(ts)
    T = ts.shape[0]
    tau_r = np.maximum(tau, 1e-6)
    w_motion = 1.0 / (p.gyro_noise**2 * tau_r)
    gyro = np.asarray(samples.gyro, dtype=np.float64)
    if samples.gyro_saturated is not None:
        sat = np.asarray(samples.gyro_saturated, dtype=bool).any(axis=-1)
        bad = sat[:-1] | sat[1:]
        w_motion = np.where(bad, w_motion * p.saturated_weight, w_motion)
        if p.fill_saturated and sat.any() and not sat.all():
            # the reading is wrong there: bridge with the rate interpolated from the edges
            gyro = gyro.copy()
            for k in range(3):
                gyro[sat, k] = np.interp(ts[sat], ts[~sat], gyro[~sat, k])
    if p.gyro_delay != 0.0:
        # the gyro signal lags the motion by gyro_delay: read it at ts + gyro_delay
        gyro = np.stack([np.interp(ts + p.gyro_delay, ts, gyro[:, k]) for k in range(3)], -1)
    tau_node = np.empty(T)
    tau_node[:-1] = tau
    tau_node[-1] = tau[-1]
    w_vprior = tau_node / (p.velocity_time * p.velocity_std**2)
    extra: dict[str, object] = {}
    if priors is not None:
        idx, q_target, info = priors.checked(T)
        extra = {"use_gauge": False, "prior_index": idx,
                 "prior_quat_inv": quat.conjugate(q_target), "prior_info": info,
                 "prior_k": float(priors.huber_k)}
    return _Problem(
        tau=tau,
        gyro={"start": gyro[:-1], "mid": 0.5 * (gyro[:-1] + gyro[1:]),
              "end": gyro[1:]}[p.gyro_timing],  # (T-1, 3) rate of each step
        acc=np.asarray(samples.acc[:-1], dtype=np.float64),
        w_motion=w_motion,
        w_vel=1.0 / (p.acc_noise**2 * tau_r),
        w_vprior=w_vprior,
        w_bg_walk=1.0 / (p.gyro_bias_walk**2 * tau_r),
        yaw_axis0=quat.rotate(quat.conjugate(q0), _E3),
        **extra,  # type: ignore[arg-type]
    )


def _residuals(pb: _Problem, st: SmootherState) -> dict[str, np.ndarray]:
    """Unwhitened residuals of the current state."""
    q = st.quat
    phi = pb.tau[:, None] * (pb.gyro - st.gyro_bias[:-1])
    rel = quat.multiply(quat.conjugate(q[:-1]), q[1:])
    r_m = quat.to_rotvec(quat.multiply(quat.conjugate(quat.from_rotvec(phi)), rel))
    a_world = quat.rotate(q[:-1], pb.acc)
    r_v = st.velocity[1:] - st.velocity[:-1] - pb.tau[:, None] * G0 * (a_world - _E3)
    return {
        "motion": r_m,
        "phi": phi,
        "vel": r_v,
        "bg_walk": st.gyro_bias[1:] - st.gyro_bias[:-1],
        "prior": quat.to_rotvec(quat.multiply(pb.prior_quat_inv, q[pb.prior_index])),
    }


def _huber_weights(z2: np.ndarray, k: float) -> np.ndarray:
    """IRLS weights of the Huber loss on squared whitened norms ``z2``."""
    z = np.sqrt(z2)
    return np.where(z <= k, 1.0, k / np.maximum(z, 1e-300))


def _huber_cost(z2: np.ndarray, k: float) -> np.ndarray:
    z = np.sqrt(z2)
    return np.where(z <= k, 0.5 * z2, k * z - 0.5 * k * k)


def _cost(pb: _Problem, st: SmootherState, p: SmootherParams, res=None) -> float:
    r = _residuals(pb, st) if res is None else res
    c = 0.5 * np.sum(pb.w_motion * np.sum(r["motion"] ** 2, -1))
    c += np.sum(_huber_cost(pb.w_vel * np.sum(r["vel"] ** 2, -1), p.huber_k))
    c += 0.5 * np.sum(pb.w_vprior * np.sum(st.velocity**2, -1))
    c += 0.5 * np.sum(pb.w_bg_walk * np.sum(r["bg_walk"] ** 2, -1))
    c += 0.5 * np.sum(st.gyro_bias[0] ** 2) / p.gyro_bias_std**2
    c += np.sum(_huber_cost(np.sum(pb.prior_info * r["prior"] ** 2, -1), pb.prior_k))
    return float(c)


def _normal_equations(pb: _Problem, st: SmootherState, p: SmootherParams):
    """Block-tridiagonal Gauss-Newton system: diagonal blocks D (T, n, n), sub-diagonal blocks
    O (T-1, n, n) (row block t+1, column block t) and gradient g (T, n) = J^T W r."""
    T = st.quat.shape[0]
    n = BLOCK
    D = np.zeros((T, n, n))
    O = np.zeros((T - 1, n, n))
    g = np.zeros((T, n))
    res = _residuals(pb, st)

    def pair(terms: list[tuple[int, slice, np.ndarray | float]], r: np.ndarray,
             w: np.ndarray) -> None:
        """Add a residual r (T-1, 3) of steps t -> t+1 with information w (T-1,); ``terms``
        are its non-zero Jacobian sub-blocks (side 0 = sample t, 1 = sample t+1; column
        slice; (T-1, 3, 3) array or a scalar c meaning c I)."""
        wc = w[:, None, None]
        for side1, s1, J1 in terms:
            g_blk = g[:-1] if side1 == 0 else g[1:]
            if np.isscalar(J1):
                g_blk[:, s1] += (J1 * w)[:, None] * r
            else:
                g_blk[:, s1] += np.einsum("kmi,km->ki", J1, w[:, None] * r)
            for side2, s2, J2 in terms:
                if side1 < side2:
                    continue  # upper triangle: the transpose of a stored block
                if side1 == side2:
                    target = D[:-1] if side1 == 0 else D[1:]
                else:
                    target = O
                if np.isscalar(J1) and np.isscalar(J2):
                    idx1 = np.arange(s1.start, s1.stop)
                    idx2 = np.arange(s2.start, s2.stop)
                    target[:, idx1, idx2] += (J1 * J2) * w[:, None]
                elif np.isscalar(J1):
                    target[:, s1, s2] += (J1 * wc) * J2
                elif np.isscalar(J2):
                    target[:, s1, s2] += (J2 * wc) * np.swapaxes(J1, 1, 2)
                else:
                    target[:, s1, s2] += np.swapaxes(J1, 1, 2) @ (wc * J2)

    # motion residual r = Log(E^T R_t^T R_{t+1}), E = Exp(tau (w - bg))
    r_m = res["motion"]
    Jinv = _jr_inv(r_m)
    Rr_T = np.swapaxes(quat.to_matrix(quat.from_rotvec(r_m)), -1, -2)
    E_T = np.swapaxes(quat.to_matrix(quat.from_rotvec(res["phi"])), -1, -2)
    JR = Jinv @ Rr_T
    pair([(0, _TH, -(JR @ E_T)),
          (0, _BG, (JR @ _jr(res["phi"])) * pb.tau[:, None, None]),
          (1, _TH, Jinv)], r_m, pb.w_motion)

    # velocity residual r = v_{t+1} - v_t - tau g0 (R_t a_t - e3)  (Huber via IRLS)
    r_v = res["vel"]
    w_v = pb.w_vel * _huber_weights(pb.w_vel * np.sum(r_v**2, -1), p.huber_k)
    R = quat.to_matrix(st.quat[:-1])
    pair([(0, _TH, (pb.tau * G0)[:, None, None] * (R @ _hat(pb.acc))),
          (0, _V, -1.0),
          (1, _V, 1.0)], r_v, w_v)

    # gyro bias random walk
    pair([(0, _BG, -1.0), (1, _BG, 1.0)], res["bg_walk"], pb.w_bg_walk)

    # unary priors: velocity, initial gyro bias, heading gauge
    idx = np.arange(3, 6)
    D[:, idx, idx] += pb.w_vprior[:, None]
    g[:, _V] += pb.w_vprior[:, None] * st.velocity
    idx = np.arange(6, 9)
    D[0, idx, idx] += 1.0 / p.gyro_bias_std**2
    g[0, _BG] += st.gyro_bias[0] / p.gyro_bias_std**2
    if pb.use_gauge:
        u = pb.yaw_axis0
        D[0, _TH, _TH] += np.outer(u, u) / p.yaw_prior_std**2
    # absolute-orientation priors r = Log(target^-1 q_i): dr/d(delta_i) = Jr^-1(r)  (Huber)
    if pb.prior_index.size:
        r_p = res["prior"]
        info = pb.prior_info * _huber_weights(np.sum(pb.prior_info * r_p**2, -1),
                                              pb.prior_k)[:, None]
        J = _jr_inv(r_p)
        np.add.at(g[:, _TH], pb.prior_index, np.einsum("kmi,km->ki", J, info * r_p))
        Dp = np.einsum("kmi,km,kmj->kij", J, info, J)
        np.add.at(D, (pb.prior_index, slice(0, 3), slice(0, 3)), Dp)
    return D, O, g


def to_banded(D: np.ndarray, O: np.ndarray) -> np.ndarray:
    """LAPACK lower banded storage ``ab[d, j] = H[j + d, j]`` of the symmetric block-tridiagonal
    matrix with diagonal blocks ``D`` (T, n, n) and sub-diagonal blocks ``O`` (T-1, n, n)
    (``O[t]`` = rows of block t+1, columns of block t). Shape ``(2 n, T n)``: memory and time
    O(T n^2)."""
    T, n, _ = D.shape
    # column c of block t holds rows c..2n-1 of the stacked [D_t; O_t] (2n, n) panel;
    # ab[d, t n + c] = panel[t, c + d, c] is the (-d)-th diagonal of the panel
    panel = np.zeros((T, 2 * n, n))
    panel[:, :n] = D
    panel[:-1, n:] = O
    ab = np.zeros((2 * n, T, n))
    for d in range(2 * n):
        diag = np.diagonal(panel, offset=-d, axis1=1, axis2=2)  # (T, min(n, 2n - d))
        ab[d, :, : diag.shape[1]] = diag
    return ab.reshape(2 * n, T * n)


def solve_block_tridiagonal(D: np.ndarray, O: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve ``H x = g`` for the symmetric positive-definite block-tridiagonal ``H`` (see
    :func:`to_banded`) by banded Cholesky, O(T n^3). Returns ``x`` shaped like ``g`` (T, n)."""
    T, n, _ = D.shape
    ab = to_banded(D, O)
    factor = cholesky_banded(ab, lower=True, check_finite=False)
    x = cho_solve_banded((factor, True), g.reshape(-1), check_finite=False)
    return x.reshape(T, n)


def _retract(st: SmootherState, dx: np.ndarray, step: float) -> SmootherState:
    dq = quat.from_rotvec(step * dx[:, _TH])
    return SmootherState(
        quat=quat.normalize(quat.multiply(st.quat, dq)),
        velocity=st.velocity + step * dx[:, _V],
        gyro_bias=st.gyro_bias + step * dx[:, _BG],
    )


class Smoother:
    """Gauss-Newton smoother; step-wise like the PGD optimizer (``run(n)``, ``trajectory``).

    Args:
        samples: calibrated IMU samples (gyro rad/s, acc g, body frame), at least 2.
        q0: (4,) initial orientation wxyz body -> world (tilt from the accelerometer).
        params: :class:`SmootherParams` (defaults: the project's one setting).
        q_init: optional (T, 4) initial trajectory (default: gyro integration from ``q0``).
        priors: optional :class:`OrientationPriors` (absolute orientations at some samples,
            e.g. from the camera); when given, the heading-gauge prior is dropped.
    """

    def __init__(self, samples: ImuSamples, q0: np.ndarray,
                 params: SmootherParams | None = None, q_init: np.ndarray | None = None,
                 priors: OrientationPriors | None = None) -> None:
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
        self._pb = _build_problem(samples, q0, self.params, priors)
        if q_init is None:
            from core.integration import integrate

            qi = np.asarray(integrate(samples, q0), dtype=np.float64)
        else:
            qi = quat.normalize(np.asarray(q_init, dtype=np.float64))
        z = np.zeros((T, 3))
        self.state = SmootherState(quat=qi, velocity=z.copy(), gyro_bias=z.copy())
        self.cost_history: list[float] = [_cost(self._pb, self.state, self.params)]
        self.iterations = 0
        self.converged = False

    @property
    def trajectory(self) -> np.ndarray:
        """(T, 4) current orientation estimate, wxyz body -> world."""
        return self.state.quat

    def step(self) -> float:
        """One Gauss-Newton iteration (with step halving if the cost rises); returns the cost."""
        p = self.params
        D, O, g = _normal_equations(self._pb, self.state, p)
        try:
            dx = solve_block_tridiagonal(D, O, -g)
        except LinAlgError as err:  # pragma: no cover - the priors keep H positive definite
            raise EstimationError(
                f"smoother: normal equations not positive definite ({err})") from err
        c0 = self.cost_history[-1]
        step = 1.0
        for _ in range(8):
            trial = _retract(self.state, dx, step)
            c = _cost(self._pb, trial, p)
            if np.isfinite(c) and c <= c0:
                break
            step *= 0.5
        else:
            self.converged = True
            return c0
        self.state = trial
        self.iterations += 1
        self.cost_history.append(c)
        if (c0 - c) <= p.tol * max(c0, 1e-300):
            self.converged = True
        return c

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


def run_estimator(samples: ImuSamples, q0: np.ndarray, options) -> object:
    """Registry adapter (:mod:`core.estimators`): ``options`` is an ``EstimateOptions``;
    ``iters`` / ``tol`` map to ``max_iterations`` / ``tol`` and ``extra`` holds
    :class:`SmootherParams` fields. Returns an ``EstimateResult``."""
    import dataclasses

    from core.estimators import EstimateResult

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
              "gyro_bias_mean_rad_s": [float(x) for x in sm.state.gyro_bias.mean(axis=0)]},
    )
