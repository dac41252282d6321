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
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpbtrf, dpbtrs

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError, EstimationError
from core.estimate_types import EstimateOptions, EstimateResult
from core.so3 import hat, jacobians_inv, right_jacobian, right_jacobian_inv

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
    one sample only, so the normal equations stay block tridiagonal. (With ``M = 0`` the
    gauge prior stays: nothing else would fix the heading.)

    Attributes:
        index: (M,) int, IMU sample indices, ``0 <= index < T``; need not be unique.
        quat: (M, 4) target orientations, wxyz body -> world (any norm > 0; normalised).
        sigma_rad: (M,) or (M, 3) standard deviation of the body-frame tangent error, rad
            (a single number is used for all).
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
        if sig.ndim == 0:
            sig = np.full(m, float(sig))
        if sig.shape == (m,):
            sig = np.repeat(sig[:, None], 3, axis=1)
        if sig.shape != (m, 3) or not (np.isfinite(sig).all() and np.all(sig > 0)):
            raise DataError(src, f"sigma_rad must be a number, ({m},) or ({m}, 3) positive, "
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


# ----------------------------------------------------------------------------- fast quaternions
# Plain float64 numpy on (N, 4) wxyz arrays, the same formulas as core.quaternion without its
# array-API genericity (3-6x faster at these sizes; the smoother evaluates them every step).


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p o q`` of (N, 4) wxyz arrays."""
    pw, px, py, pz = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    qw, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[:, 0] = pw * qw - px * qx - py * qy - pz * qz
    out[:, 1] = pw * qx + px * qw + py * qz - pz * qy
    out[:, 2] = pw * qy - px * qz + py * qw + pz * qx
    out[:, 3] = pw * qz + px * qy - py * qx + pz * qw
    return out


def _qconj(q: np.ndarray) -> np.ndarray:
    out = -q
    out[:, 0] = q[:, 0]
    return out


def _qexp(phi: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) of rotation vectors ``phi`` (N, 3), rad."""
    th2 = np.einsum("ij,ij->i", phi, phi)
    small = th2 < 1e-12
    th = np.sqrt(th2)
    half = 0.5 * th
    k = np.where(small, 0.5 - th2 / 48.0, np.sin(half) / np.where(small, 1.0, th))
    out = np.empty((phi.shape[0], 4))
    out[:, 0] = np.cos(half)
    out[:, 1:] = phi * k[:, None]
    return out


def _qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3), rad, angle in [0, pi], of unit quaternions (N, 4)."""
    w = q[:, 0]
    sign = np.where(w < 0, -1.0, 1.0)
    w = w * sign
    v = q[:, 1:]
    n2 = np.einsum("ij,ij->i", v, v)
    small = n2 < 1e-12
    n = np.sqrt(np.where(small, 1.0, n2))
    ws = np.where(small, w, 1.0)
    ratio = np.where(small, 2.0 / ws - 2.0 * n2 / (3.0 * ws**3), 2.0 * np.arctan2(n, w) / n)
    return v * (ratio * sign)[:, None]


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors (N, 3) by unit quaternions (N, 4): ``q v q^-1``."""
    u = q[:, 1:]
    t = 2.0 * np.cross(u, v)
    return v + q[:, :1] * t + np.cross(u, t)


def _qmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4), body -> world."""
    w, x, y, z = np.ascontiguousarray(q.T)
    R = np.empty((9, q.shape[0]))
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    R[0] = 1 - 2 * (yy + zz)
    R[1] = 2 * (xy - wz)
    R[2] = 2 * (xz + wy)
    R[3] = 2 * (xy + wz)
    R[4] = 1 - 2 * (xx + zz)
    R[5] = 2 * (yz - wx)
    R[6] = 2 * (xz - wy)
    R[7] = 2 * (yz + wx)
    R[8] = 1 - 2 * (xx + yy)
    return np.ascontiguousarray(R.T).reshape(-1, 3, 3)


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
    acc_hat: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # (T-1,) [a]x
    acc_soa: np.ndarray = field(default_factory=lambda: np.zeros((3, 0)))  # acc.T, contiguous
    acc_cross2: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # [a]x^T [a]x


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
        extra = {"use_gauge": idx.size == 0, "prior_index": idx,
                 "prior_quat_inv": quat.conjugate(q_target), "prior_info": info,
                 "prior_k": float(priors.huber_k)}
    acc = np.asarray(samples.acc[:-1], dtype=np.float64)
    acc_cross2 = -acc[:, :, None] * acc[:, None, :]
    for k in range(3):
        acc_cross2[:, k, k] += np.sum(acc * acc, -1)
    return _Problem(
        acc_hat=hat(acc),
        acc_soa=np.ascontiguousarray(acc.T),
        acc_cross2=acc_cross2,
        tau=tau,
        gyro={"start": gyro[:-1], "mid": 0.5 * (gyro[:-1] + gyro[1:]),
              "end": gyro[1:]}[p.gyro_timing],  # (T-1, 3) rate of each step
        acc=acc,
        w_motion=w_motion,
        w_vel=1.0 / (p.acc_noise**2 * tau_r),
        w_vprior=w_vprior,
        w_bg_walk=1.0 / (p.gyro_bias_walk**2 * tau_r),
        yaw_axis0=quat.rotate(quat.conjugate(q0), _E3),
        **extra,  # type: ignore[arg-type]
    )


def _conj_mul(a: tuple, b: tuple) -> tuple:
    """``conj(a) o b`` of component-major quaternions (tuples of four (N,) arrays)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw + ax * bx + ay * by + az * bz,
            aw * bx - ax * bw - ay * bz + az * by,
            aw * by + ax * bz - ay * bw - az * bx,
            aw * bz - ax * by + ay * bx - az * bw)


def _log_soa(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotation vectors (3, N), rad, angle in [0, pi], of unit quaternions (w (N,), v (3, N))."""
    sign = np.where(w < 0, -1.0, 1.0)
    w = w * sign
    n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    small = n2 < 1e-12
    n = np.sqrt(np.where(small, 1.0, n2))
    ws = np.where(small, w, 1.0)
    ratio = np.where(small, 2.0 / ws - 2.0 * n2 / (3.0 * ws**3), 2.0 * np.arctan2(n, w) / n)
    return v * (ratio * sign)


def _residuals(pb: _Problem, st: SmootherState) -> dict[str, np.ndarray]:
    """Unwhitened residuals of the current state (and the step rotation vectors ``phi``), each
    (T-1, 3) (priors (M, 3)). Computed component-major (contiguous rows) and laid out once."""
    q = st.quat
    qc = np.ascontiguousarray(q.T)  # (4, T)
    a = tuple(qc[k, :-1] for k in range(4))
    b = tuple(qc[k, 1:] for k in range(4))
    rel = _conj_mul(a, b)  # q_t^-1 q_{t+1}
    phi = pb.tau[:, None] * (pb.gyro - st.gyro_bias[:-1])
    phT = np.ascontiguousarray(phi.T)
    th2 = phT[0] * phT[0] + phT[1] * phT[1] + phT[2] * phT[2]
    small = th2 < 1e-12
    th = np.sqrt(th2)
    k = np.where(small, 0.5 - th2 / 48.0, np.sin(0.5 * th) / np.where(small, 1.0, th))
    E = (np.cos(0.5 * th), phT[0] * k, phT[1] * k, phT[2] * k)
    m = _conj_mul(E, rel)  # Exp(phi)^-1 q_t^-1 q_{t+1}
    r_m = _log_soa(m[0], np.stack(m[1:]))
    # R_t a_t = a + 2 w (u x a) + 2 u x (u x a), u = vec(q_t)
    acc = pb.acc_soa
    w0, ux, uy, uz = a
    tx = 2.0 * (uy * acc[2] - uz * acc[1])
    ty = 2.0 * (uz * acc[0] - ux * acc[2])
    tz = 2.0 * (ux * acc[1] - uy * acc[0])
    aw = np.empty_like(acc)
    aw[0] = acc[0] + w0 * tx + (uy * tz - uz * ty)
    aw[1] = acc[1] + w0 * ty + (uz * tx - ux * tz)
    aw[2] = acc[2] - 1.0 + w0 * tz + (ux * ty - uy * tx)  # minus e3
    r_v = st.velocity[1:] - st.velocity[:-1] - (pb.tau * G0)[:, None] * aw.T
    return {
        "motion": np.ascontiguousarray(r_m.T),
        "phi": phi,
        "vel": r_v,
        "bg_walk": st.gyro_bias[1:] - st.gyro_bias[:-1],
        "prior": _qlog(_qmul(pb.prior_quat_inv, q[pb.prior_index])),
    }


def _huber_weights(z2: np.ndarray, k: float) -> np.ndarray:
    """IRLS weights of the Huber loss on squared whitened norms ``z2``."""
    z = np.sqrt(z2)
    return np.where(z <= k, 1.0, k / np.maximum(z, 1e-300))


def _huber_cost(z2: np.ndarray, k: float) -> np.ndarray:
    z = np.sqrt(z2)
    return np.where(z <= k, 0.5 * z2, k * z - 0.5 * k * k)


def _sq(a: np.ndarray) -> np.ndarray:
    """Row-wise squared norms of (N, 3)."""
    return np.einsum("ij,ij->i", a, a)


def _cost(pb: _Problem, st: SmootherState, p: SmootherParams, res=None) -> float:
    """Robust cost (sum of squared whitened residuals / 2, Huber on velocity and priors)."""
    r = _residuals(pb, st) if res is None else res
    # einsum, not np.dot: OpenBLAS threads a 57k-long ddot, which costs ms on a busy machine
    c = 0.5 * np.einsum("i,ij,ij->", pb.w_motion, r["motion"], r["motion"])
    c += np.sum(_huber_cost(pb.w_vel * _sq(r["vel"]), p.huber_k))
    c += 0.5 * np.einsum("i,ij,ij->", pb.w_vprior, st.velocity, st.velocity)
    c += 0.5 * np.einsum("i,ij,ij->", pb.w_bg_walk, r["bg_walk"], r["bg_walk"])
    c += 0.5 * np.sum(st.gyro_bias[0] ** 2) / p.gyro_bias_std**2
    if pb.prior_index.size:
        c += np.sum(_huber_cost(np.sum(pb.prior_info * r["prior"] ** 2, -1), pb.prior_k))
    return float(c)


# ----------------------------------------------------------------------------- normal equations
# The solver orders the unknowns of a sample as (velocity, orientation, bias) instead of the
# state's (orientation, velocity, bias): with that order every non-zero of H lies within 11 of
# the diagonal (14 in the state's order, 17 for a dense 9 x 9 block tridiagonal matrix), and
# a banded Cholesky costs ~ bandwidth^2 per unknown. Band d of the lower storage holds
# H[j + d, j]; in the solver order a sample's block starts at 9 t.

#: solver position -> state index within a sample's block (v, theta, bg)
_ORDER = np.array([3, 4, 5, 0, 1, 2, 6, 7, 8])
#: bandwidth (number of sub-diagonals) of H in the solver order
KD = 11
_PV, _PTH, _PBG = 0, 3, 6  # first solver position of v, theta, bg


@dataclass
class NormalEquations:
    """Gauss-Newton system ``H dx = -grad`` of one iteration.

    Attributes:
        band: (KD + 1, 9 T) Fortran-ordered LAPACK lower band of ``H`` in the solver order
            (per sample: velocity, orientation, bias); ``band[d, j] = H[j + d, j]``.
        grad: (T, 9) gradient ``J^T W r`` in the state order (orientation, velocity, bias).
    """

    band: np.ndarray
    grad: np.ndarray

    def solve(self, rhs: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """Solve ``H x = rhs`` (both (T, 9), state order) by banded Cholesky (LAPACK
        ``dpbtrf`` / ``dpbtrs``), O(T KD^2). ``overwrite`` lets it factorise ``band`` in place.

        Raises :class:`scipy.linalg.LinAlgError` if ``H`` is not positive definite."""
        T = rhs.shape[0]
        factor, info = dpbtrf(self.band, lower=1, overwrite_ab=int(overwrite))
        if info != 0:
            raise LinAlgError(f"banded Cholesky failed at row {info}")
        b = np.ascontiguousarray(rhs[:, _ORDER]).reshape(-1)
        y, info = dpbtrs(factor, b, lower=1, overwrite_b=1)
        if info != 0:  # pragma: no cover - only on malformed arguments
            raise LinAlgError(f"banded solve failed ({info})")
        x = np.empty((T, BLOCK))
        x[:, _ORDER] = y.reshape(T, BLOCK)
        return x

    def dense(self) -> np.ndarray:
        """``H`` as a dense (9 T, 9 T) matrix in the state order (tests and small T only)."""
        n = self.band.shape[1]
        H = np.zeros((n, n))
        for d in range(self.band.shape[0]):
            i = np.arange(n - d)
            H[i + d, i] = self.band[d, : n - d]
            H[i, i + d] = self.band[d, : n - d]
        T = n // BLOCK
        perm = (BLOCK * np.arange(T)[:, None] + np.argsort(_ORDER)[None, :]).reshape(-1)
        return H[np.ix_(perm, perm)]


def _band_view(panel: np.ndarray, d0: int, p_col: int, n: int) -> np.ndarray:
    """(n, 3, 3) view ``V`` of the band with ``V[t, j, i] = H[row p_col + j + d0 + i - j...]``:
    entry (i, j) of a 3 x 3 sub-block whose (0, 0) lies in band ``d0`` at solver column
    ``p_col`` of sample t lands in band ``d0 + i - j`` of column ``p_col + j``; so ``V`` is
    the sub-block *transposed* (axes: column j, row i). Only for blocks with
    ``1 <= d0 - 2`` and ``d0 + 2 <= KD`` (no entry outside the band)."""
    w = KD + 1
    base = panel[:n].reshape(n, BLOCK * w)[:, p_col * w + d0:]
    st = panel.strides[0], (w - 1) * panel.strides[2], panel.strides[2]
    return np.lib.stride_tricks.as_strided(base, shape=(n, 3, 3), strides=st, writeable=True)


def _put_lower(panel: np.ndarray, block: np.ndarray, p: int) -> None:
    """Write the lower triangle of diagonal sub-blocks ``block`` (T, 3, 3) at solver
    positions p..p+2 (band ``i - j`` of column ``p + j``)."""
    for j in range(3):
        panel[:, p + j, 0:3 - j] = block[:, j:, j]


#: steps per chunk of the assembly (its temporaries stay in the CPU caches)
_CHUNK = 4096


def _assemble_steps(pb: _Problem, p: SmootherParams, res: dict[str, np.ndarray],
                    q: np.ndarray, a: int, b: int, sub: np.ndarray, Dth: np.ndarray,
                    Dbg: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Add the motion and velocity residuals of steps ``a..b-1`` (t -> t+1): their blocks off
    the diagonal go into ``sub`` (the band rows of samples a..b-1, zeroed), the diagonal ones
    into ``Dth`` / ``Dbg`` (T, 3, 3), the gradient into ``g``. Returns the velocity
    residuals' IRLS information (b - a,)."""
    sl = slice(a, b)
    n = b - a
    # motion r = Log(E^T R_t^T R_{t+1}), E = Exp(tau (w - bg)): dr/dth_t = -Jl^-1(r) E^T,
    # dr/dbg_t = tau Jl^-1(r) Jr(phi), dr/dth_{t+1} = Jr^-1(r)
    r_m, phi = res["motion"][sl], res["phi"][sl]
    J1, jl_inv = jacobians_inv(r_m)
    J0 = np.matmul(jl_inv, _qmat(_qexp(-phi)))  # = -dr/dth_t
    Jb = np.matmul(jl_inv, right_jacobian(phi))
    Jb *= pb.tau[sl, None, None]
    wm = pb.w_motion[sl, None, None]
    wJ0, wJb, wJ1 = J0 * wm, Jb * wm, J1 * wm
    J0T, JbT = np.swapaxes(J0, 1, 2), np.swapaxes(Jb, 1, 2)
    # blocks off the diagonal, through band views V = H[row, col]^T = J_col^T w J_row
    # (J_th_t = -J0)
    np.negative(np.matmul(J0T, wJb), out=_band_view(sub, _PBG - _PTH, _PTH, n))  # H[bg, th]
    np.negative(np.matmul(J0T, wJ1), out=_band_view(sub, BLOCK, _PTH, n))  # H[th', th]
    np.copyto(_band_view(sub, BLOCK + _PTH - _PBG, _PBG, n), np.matmul(JbT, wJ1))  # H[th', bg]
    Dth[a:b] += np.matmul(J0T, wJ0)
    Dth[a + 1:b + 1] += np.matmul(np.swapaxes(J1, 1, 2), wJ1)
    Dbg[a:b] += np.matmul(JbT, wJb)
    g[a:b, _TH] -= np.einsum("tki,tk->ti", wJ0, r_m)
    g[a + 1:b + 1, _TH] += np.einsum("tki,tk->ti", wJ1, r_m)
    g[a:b, _BG] += np.einsum("tki,tk->ti", wJb, r_m)

    # velocity r = v_{t+1} - v_t - tau g0 (R_t a_t - e3) (Huber via IRLS):
    # dr/dth_t = tau g0 R_t [a]x = A, dr/dv_t = -I, dr/dv_{t+1} = I;
    # A^T A = (tau g0)^2 [a]x^T [a]x = (tau g0)^2 (|a|^2 I - a a^T) (R drops out)
    r_v = res["vel"][sl]
    w_v = pb.w_vel[sl] * _huber_weights(pb.w_vel[sl] * _sq(r_v), p.huber_k)
    s = pb.tau[sl] * G0
    wA = np.matmul(_qmat(q[sl]), pb.acc_hat[sl])
    wA *= (s * w_v)[:, None, None]
    np.copyto(_band_view(sub, BLOCK + _PV - _PTH, _PTH, n), np.swapaxes(wA, 1, 2))  # H[v',th]
    np.negative(wA, out=_band_view(sub, _PTH - _PV, _PV, n))  # H[th_t, v_t] = -w A^T
    Dth[a:b] += pb.acc_cross2[sl] * (w_v * s * s)[:, None, None]
    wr_v = w_v[:, None] * r_v
    g[a:b, _TH] += np.einsum("tki,tk->ti", wA, r_v)
    g[a:b, _V] -= wr_v
    g[a + 1:b + 1, _V] += wr_v
    return w_v


def _normal_equations(pb: _Problem, st: SmootherState, p: SmootherParams,
                      res: dict[str, np.ndarray] | None = None,
                      work: np.ndarray | None = None) -> NormalEquations:
    """Assemble the Gauss-Newton system at ``st`` straight into the banded layout.

    The band's memory is ``panel[t, p, d] = band[d, 9 t + p]`` (the Fortran-ordered
    (KD + 1, 9 T) band LAPACK reads). It is filled a chunk of samples at a time: every
    sub-block of the chunk is computed at once (batched 3 x 3 products) and written through
    strided views of a small zeroed scratch that stays in the CPU caches, which is then copied
    to the chunk's rows (each written once, in order). ``res`` are the residuals of ``st`` if
    already computed (the line search's); ``work`` an optional (T, 9, KD + 1) array to hold
    the band (overwritten; reusing one saves a fresh 0.9 KB-per-sample allocation)."""
    T = st.quat.shape[0]
    res = _residuals(pb, st) if res is None else res
    panel = np.empty((T, BLOCK, KD + 1)) if work is None else work
    Dth = np.zeros((T, 3, 3))
    Dbg = np.zeros((T, 3, 3))
    g = np.zeros((T, BLOCK))

    # unary terms: heading gauge, absolute-orientation priors, bias prior; bias walk diagonal
    if pb.use_gauge:  # heading gauge on sample 0
        u = pb.yaw_axis0
        Dth[0] += np.outer(u, u) / p.yaw_prior_std**2
    if pb.prior_index.size:  # absolute-orientation priors r = Log(target^-1 q_i), Huber
        r_p = res["prior"]
        info = pb.prior_info * _huber_weights(np.sum(pb.prior_info * r_p**2, -1),
                                              pb.prior_k)[:, None]
        J = right_jacobian_inv(r_p)
        np.add.at(g[:, _TH], pb.prior_index, np.einsum("kmi,km->ki", J, info * r_p))
        np.add.at(Dth, pb.prior_index, np.einsum("kmi,km,kmj->kij", J, info, J))
    walk = np.zeros(T)
    walk[:-1] += pb.w_bg_walk
    walk[1:] += pb.w_bg_walk
    walk[0] += 1.0 / p.gyro_bias_std**2  # prior on the initial bias
    for k in range(3):
        Dbg[:, k, k] += walk
    w_v = np.zeros(T)  # IRLS information of the velocity residual of step t (0 at T-1)
    w_b = np.zeros(T)
    w_b[:-1] = pb.w_bg_walk

    def finish_rows(sub: np.ndarray, a: int, b: int) -> None:
        """Diagonal blocks and scalar couplings of samples a..b-1 (complete by now)."""
        _put_lower(sub, Dth[a:b], _PTH)
        _put_lower(sub, Dbg[a:b], _PBG)
        dv = pb.w_vprior[a:b] + w_v[a:b]
        dv[1:] += w_v[a:b - 1]
        if a > 0:
            dv[0] += w_v[a - 1]
        sub[:, _PV:_PV + 3, 0] = dv[:, None]  # H[v_t, v_t] = dv I
        sub[:, _PV:_PV + 3, BLOCK] = -w_v[a:b, None]  # H[v_t+1, v_t] = -w I
        sub[:, _PBG:_PBG + 3, BLOCK] = -w_b[a:b, None]  # H[bg_t+1, bg_t]
        panel[a:b] = sub

    scratch = np.empty((min(_CHUNK, T), BLOCK, KD + 1))
    for a in range(0, T - 1, _CHUNK):
        b = min(a + _CHUNK, T - 1)
        sub = scratch[: b - a]
        sub.fill(0.0)
        w_v[a:b] = _assemble_steps(pb, p, res, st.quat, a, b, sub, Dth, Dbg, g)
        finish_rows(sub, a, b)
    sub = scratch[:1]
    sub.fill(0.0)
    finish_rows(sub, T - 1, T)

    # gradient of the priors and the bias walk
    g[:, _V] += pb.w_vprior[:, None] * st.velocity
    wr_b = pb.w_bg_walk[:, None] * res["bg_walk"]
    g[:-1, _BG] -= wr_b
    g[1:, _BG] += wr_b
    g[0, _BG] += st.gyro_bias[0] / p.gyro_bias_std**2
    # (T 9, KD + 1) C order is the (KD + 1, 9 T) Fortran-ordered band LAPACK reads
    return NormalEquations(band=panel.reshape(T * BLOCK, KD + 1).T, grad=g)


def _retract(st: SmootherState, dx: np.ndarray, step: float) -> SmootherState:
    q = _qmul(st.quat, _qexp(step * dx[:, _TH]))
    q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    return SmootherState(
        quat=q,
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
        if qi.shape != (T, 4) or not np.isfinite(qi).all():
            raise DataError("q_init", f"initial trajectory must be ({T}, 4) finite, got "
                            f"{qi.shape}")
        z = np.zeros((T, 3))
        self.state = SmootherState(quat=qi, velocity=z.copy(), gyro_bias=z.copy())
        self._res = _residuals(self._pb, self.state)  # residuals of self.state
        self._work: np.ndarray | None = None  # band storage, reused by every iteration
        self.cost_history: list[float] = [_cost(self._pb, self.state, self.params, self._res)]
        self.iterations = 0
        self.converged = False
        #: wall seconds spent so far in assembly, factorisation + solve, and line search
        self.timings: dict[str, float] = {"assembly": 0.0, "solve": 0.0, "line_search": 0.0}

    @property
    def trajectory(self) -> np.ndarray:
        """(T, 4) current orientation estimate, wxyz body -> world."""
        return self.state.quat

    def step(self) -> float:
        """One Gauss-Newton iteration (with step halving if the cost rises); returns the cost."""
        p = self.params
        t0 = time.perf_counter()
        if self._work is None:
            self._work = np.empty((self.state.quat.shape[0], BLOCK, KD + 1))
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
