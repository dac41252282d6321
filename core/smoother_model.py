"""The smoother's problem: settings, priors, state, the precomputed problem data, residuals,
cost and the retraction (numpy, float64). The model itself is described in
:mod:`core.smoother`; the Gauss-Newton system is assembled in :mod:`core.smoother_band`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError
from core.so3 import hat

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
                   priors: OrientationPriors | None = None, band_terms: bool = True
                   ) -> _Problem:
    """The fixed data of the problem. ``band_terms=False`` leaves out the per-sample 3 x 3
    accelerometer matrices that only the numpy assembly reads (:func:`add_band_terms`)."""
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
    pb = _Problem(
        acc_soa=np.ascontiguousarray(acc.T),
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
    if band_terms:
        add_band_terms(pb)
    return pb


def add_band_terms(pb: _Problem) -> None:
    """Fill ``pb.acc_hat`` ([a]x) and ``pb.acc_cross2`` ([a]x^T [a]x), (T-1, 3, 3) each, used
    by the numpy assembly (:mod:`core.smoother_band`); no-op when already there."""
    acc = pb.acc
    if pb.acc_hat.shape[0] == acc.shape[0]:
        return
    acc_cross2 = -acc[:, :, None] * acc[:, None, :]
    for k in range(3):
        acc_cross2[:, k, k] += np.sum(acc * acc, -1)
    object.__setattr__(pb, "acc_hat", hat(acc))  # frozen dataclass: filled once, lazily
    object.__setattr__(pb, "acc_cross2", acc_cross2)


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


def _retract(st: SmootherState, dx: np.ndarray, step: float) -> SmootherState:
    """``q <- q o Exp(step dtheta)`` (normalised), ``v``, ``bg`` += step d(.); component-major."""
    pw, px, py, pz = np.ascontiguousarray(st.quat.T)
    d = np.ascontiguousarray(dx[:, _TH].T) * step
    th2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    small = th2 < 1e-12
    th = np.sqrt(th2)
    k = np.where(small, 0.5 - th2 / 48.0, np.sin(0.5 * th) / np.where(small, 1.0, th))
    rw, rx, ry, rz = np.cos(0.5 * th), d[0] * k, d[1] * k, d[2] * k
    q = np.empty((4, pw.shape[0]))
    q[0] = pw * rw - px * rx - py * ry - pz * rz
    q[1] = pw * rx + px * rw + py * rz - pz * ry
    q[2] = pw * ry - px * rz + py * rw + pz * rx
    q[3] = pw * rz + px * ry - py * rx + pz * rw
    q /= np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return SmootherState(
        quat=np.ascontiguousarray(q.T),
        velocity=st.velocity + step * dx[:, _V],
        gyro_bias=st.gyro_bias + step * dx[:, _BG],
    )

