"""The seed's orientation cost as a sum of weighted residual terms (JAX).

For samples ``t = 0 .. N-1`` (times ``ts``, gyro ``w_t`` rad/s body, accelerometer ``a_t`` in g
body) and unit quaternions ``q_t`` (w, x, y, z), body -> world, with ``q_0`` fixed::

    c(q_{1:N-1}) = w_m * sum_{t=0}^{N-2} || 2 log(q_{t+1}^{-1} o f(q_t, tau_t w_t)) ||^2
                 + w_g * sum_{t=1}^{N-1} || [0, a_t] - h(q_t) ||^2

with ``f(q, tau w) = q o exp([0, tau w / 2])`` (``tau_t = ts[t+1] - ts[t]`` and the gyro sample at
the *start* of the interval, as :mod:`core.integration`), and ``h(q) = q^{-1} o [0, 0, 0, 1] o q``:
gravity points *up* in g, so at rest ``a = R^T e_z`` (+1 g on the up axis; the seed's ``-g``
is the other sign convention of the accelerometer).

Each term is a :class:`ResidualTerm` (name, weight, residual function, optional closed-form
value-and-gradient). :class:`SeedCost` combines any tuple of terms; new terms (gyro bias,
windowed gravity, robust losses) are added by appending a term, not by changing the optimizer.
Term values are reported separately (unweighted sums of squares times their weight).

Two gradient paths:

* ``autodiff``: ``jax.value_and_grad`` of the sum of squared residuals, built from the
  :mod:`core.quaternion` functions on ``(N, 4)`` arrays — the reference.
* ``analytic``: the closed-form gradient on the structure-of-arrays layout ``(4, N)``
  (components contiguous in time, so XLA vectorises along ``t``). It equals the autodiff
  gradient on the unit sphere, where projected gradient descent evaluates it (terms that
  vanish at ``|q| = 1`` are dropped; see ``docs/estimation.md`` for the derivation).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError
from core.hints import Array

Soa = tuple[Array, Array, Array, Array]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CostInputs:
    """Device arrays the cost terms read (a JAX pytree; pass it to jitted functions).

    Attributes:
        dq_pad: (4, N) motion increments ``d_t = exp([0, tau_t w_t / 2])`` (wxyz rows) for
            t = 0..N-2, plus an identity column at N-1 (padding; see ``pair_mask``).
        pair_mask: (N,) 1 for the N-1 real pairs (q_t, q_{t+1}), 0 for the padding pair (and
            for any padding samples appended by the optimizer: identity increments, acc =
            +e_z, which leave identity padding nodes at zero cost and zero gradient).
        acc: (3, N) accelerometer, g, body frame, xyz rows.
        q0: (4,) the fixed first orientation, wxyz, body -> world.
    """

    dq_pad: Array
    pair_mask: Array
    acc: Array
    q0: Array

    @property
    def n(self) -> int:
        """Number of samples N (the trajectory has N quaternions, q_0 included)."""
        return int(self.acc.shape[1])

    @property
    def dq(self) -> Array:
        """(4, N-1) the real motion increments."""
        return self.dq_pad[:, : self.n - 1]


def motion_increments(ts: np.ndarray, gyro: np.ndarray) -> np.ndarray:
    """(N-1, 4) float64 ``d_t = exp([0, tau_t w_t / 2])``, ``tau_t = ts[t+1] - ts[t]`` (s),
    ``w_t`` = gyro (rad/s, body) at the *start* of each interval."""
    ts = np.asarray(ts, dtype=np.float64)
    gyro = np.asarray(gyro, dtype=np.float64)
    return quat.from_rotvec(np.diff(ts)[:, None] * gyro[:-1])


def prepare_inputs(samples: ImuSamples, q0: Array, dtype: Any = jnp.float32) -> CostInputs:
    """Precompute the cost inputs from calibrated samples.

    Args:
        samples: ``ts`` (N,) s, ``gyro`` (N, 3) rad/s body, ``acc`` (N, 3) g body; N >= 2.
        q0: (4,) fixed initial orientation wxyz body -> world (normalised here).
        dtype: device dtype (float32 is the fast default; float64 needs x64 enabled).
    """
    ts = np.asarray(samples.ts, dtype=np.float64)
    gyro = np.asarray(samples.gyro, dtype=np.float64)
    acc = np.asarray(samples.acc, dtype=np.float64)
    n = ts.shape[0]
    if ts.ndim != 1 or n < 2 or gyro.shape != (n, 3) or acc.shape != (n, 3):
        raise DataError(samples.source, f"need N >= 2 samples with gyro/acc (N, 3); got ts "
                        f"{ts.shape}, gyro {gyro.shape}, acc {acc.shape}")
    if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(acc)) and np.all(np.isfinite(ts))):
        raise DataError(samples.source, "non-finite IMU samples")
    if np.any(np.diff(ts) <= 0):
        raise DataError(samples.source, "timestamps are not strictly increasing")
    q0 = np.asarray(q0, dtype=np.float64).reshape(4)
    if not np.all(np.isfinite(q0)) or np.linalg.norm(q0) == 0:
        raise DataError(samples.source, f"invalid initial quaternion {q0}")
    d = np.concatenate([motion_increments(ts, gyro), [[1.0, 0.0, 0.0, 0.0]]], axis=0)
    mask = np.ones(n)
    mask[-1] = 0.0
    return CostInputs(
        dq_pad=jnp.asarray(d.T, dtype=dtype),
        pair_mask=jnp.asarray(mask, dtype=dtype),
        acc=jnp.asarray(acc.T, dtype=dtype),
        q0=jnp.asarray(q0 / np.linalg.norm(q0), dtype=dtype),
    )


# --------------------------------------------------------------------------------------------
# Residuals (autodiff path, (N, 4) layout, core.quaternion functions)


def motion_residuals(q: Array, inputs: CostInputs) -> Array:
    """(N-1, 4) motion residuals ``2 log(q_{t+1}^{-1} o q_t o d_t)``, t = 0 .. N-2.

    ``q``: (N, 4) wxyz body -> world, q_0 included. The vector part is the rotation vector
    (radians) between the prediction and the next estimate; the scalar part is ``2 log|.|``,
    zero on the unit sphere.
    """
    d = inputs.dq.T
    pred = quat.multiply(q[:-1], d)
    r = 2.0 * quat.log(quat.multiply(quat.inverse(q[1:]), pred))
    return r * inputs.pair_mask[:-1, None]  # 0 for padding pairs (see CostInputs)


GRAVITY_WORLD = (0.0, 0.0, 0.0, 1.0)  #: [0, g] with g = +e_z (1 g, up), wxyz


def gravity_residuals(q: Array, inputs: CostInputs) -> Array:
    """(N-1, 4) gravity residuals ``[0, a_t] - q_t^{-1} o [0, 0, 0, 1] o q_t``, t = 1 .. N-1 (g)."""
    qt = q[1:]
    xp = quat.xp_of(qt)
    g = xp.asarray(GRAVITY_WORLD, dtype=qt.dtype)
    h = quat.multiply(quat.multiply(quat.inverse(qt), g), qt)
    a = inputs.acc.T[1:]
    a4 = xp.concat([xp.zeros_like(a[:, :1]), a], axis=-1)
    return a4 - h


# --------------------------------------------------------------------------------------------
# Closed-form value and gradient (analytic path, padded structure-of-arrays state)
#
# The analytic path works on the *padded state* ``Q`` (4, N+1): columns 0..N-1 are q_0..q_{N-1}
# (wxyz rows) and column N is a dummy identity, so that the N "pairs" (Q[:, t], Q[:, t+1]),
# t = 0..N-1, all exist (pair N-1 has weight 0 through ``pair_mask``). Every array an iteration
# touches is then a plain slice of a materialised buffer (no pad / concatenate inside the hot
# loop), which lets XLA vectorise each fusion along time. Gradients are returned for the free
# nodes 1..N-1 only (q_0 is fixed), as 4-tuples of (N-1,) arrays.


def _fit_atan_series(degree: int = 10) -> tuple[float, ...]:
    """Coefficients (highest first) of P with P(z) ~ atan(sqrt z) / sqrt z for z in [0, 1].

    Chebyshev least squares at import time (deterministic); max error ~4e-10, i.e. float32
    rounding. XLA's ``atan2`` is a scalar libm call on CPU (~10 ns/element); this polynomial
    vectorises.
    """
    from numpy.polynomial import chebyshev, polynomial

    z = 0.5 + 0.5 * np.cos(np.linspace(0.0, np.pi, 2000))
    rz = np.sqrt(z)
    f = np.where(z > 0, np.arctan(rz) / np.where(z > 0, rz, 1.0), 1.0)
    fit = chebyshev.Chebyshev.fit(z, f, degree, domain=[0.0, 1.0])
    coef = fit.convert(kind=polynomial.Polynomial, domain=[0.0, 1.0], window=[0.0, 1.0]).coef
    return tuple(float(c) for c in coef[::-1])


_ATAN_COEFFS = _fit_atan_series()


def _atan_over_x(z: Array) -> Array:
    """``atan(x) / x`` for ``z = x^2`` in [0, 1] (Horner; vectorisable)."""
    a = jnp.full_like(z, _ATAN_COEFFS[0])
    for c in _ATAN_COEFFS[1:]:
        a = a * z + c
    return a


def half_angle_over_norm(w: Array, n2: Array) -> Array:
    """``atan2(|v|, w) / |v|`` for a quaternion ``(w, v)`` with ``n2 = |v|^2`` (elementwise).

    This is the factor of ``log`` (``log(q).vec = ratio * v`` for a unit ``q``); finite at
    ``v = 0`` (-> ``1 / w``) and at ``w = 0`` (-> ``pi / 2 / |v|``). Branch-free polynomial
    arctangent (octant reduction), accurate to float32 rounding.
    """
    aw = jnp.abs(w)
    n = jnp.sqrt(n2)
    lo = n2 <= w * w  # |v| <= |w|: atan(|v| / |w|) directly
    tiny = jnp.asarray(1e-12, dtype=n.dtype)  # |v| floor (only reached near q = -1)
    r = jnp.where(lo, n, aw) / jnp.maximum(jnp.where(lo, aw, n), tiny)
    poly = _atan_over_x(r * r)
    t = r * poly  # atan(r), r in [0, 1]
    t = jnp.where(lo, t, 0.5 * np.pi - t)
    t = jnp.where(w < 0, np.pi - t, t)
    easy = lo & (w > 0)
    return jnp.where(easy, poly / jnp.maximum(aw, tiny), t / jnp.maximum(n, tiny))


def _conj(q: Soa) -> Soa:
    return (q[0], -q[1], -q[2], -q[3])


def _rows(a: Array, start: int, stop: int) -> Soa:
    return (a[0, start:stop], a[1, start:stop], a[2, start:stop], a[3, start:stop])


def motion_value_and_grad(Q: Array, inputs: CostInputs) -> tuple[Array, Soa]:
    """Sum of squared motion residuals and its gradient for nodes 1..N-1 (closed form).

    ``Q``: padded state (4, N+1). With ``p_t = q_t o d_t``, ``e_t = q_{t+1}^* o p_t = (w, v)``
    (unit) and ``phi = atan2(|v|, w)``, the squared residual is ``|2 log e|^2 = 4 phi^2`` and
    ``dC/de = G = 8 phi/|v| (-|v|^2, w v)``; the adjoints of the Hamilton product give
    ``dC/dq_t = q_{t+1} o G o d_t^*`` and ``dC/dq_{t+1} = p_t o G^*``. Node ``j`` collects the
    first from pair ``j`` and the second from pair ``j-1``.
    """
    n = inputs.n
    d = _rows(inputs.dq_pad, 0, n)
    qa = _rows(Q, 0, n)
    qb = _rows(Q, 1, n + 1)
    p = quat.multiply_wxyz(qa, d)
    ew, ex, ey, ez = quat.multiply_wxyz(_conj(qb), p)
    n2 = ex * ex + ey * ey + ez * ez
    ratio = half_angle_over_norm(ew, n2)
    s = (8.0 * ratio) * inputs.pair_mask
    ge = (-s * n2, s * ew * ex, s * ew * ey, s * ew * ez)
    ga = quat.multiply_wxyz(quat.multiply_wxyz(qb, ge), _conj(d))  # pair t -> node t
    gb = quat.multiply_wxyz(p, _conj(ge))  # pair t -> node t+1
    grad = tuple(ga[i][1:n] + gb[i][0 : n - 1] for i in range(4))
    # The last pair (into the column after the nodes) enters the gradient but not the value:
    # for a whole trajectory it is the padding pair (mask 0); for a time block of a longer
    # one (core.optimizer) it belongs to the next block, which counts it.
    value = 4.0 * jnp.sum((ratio * ratio * n2 * inputs.pair_mask)[: n - 1])
    return value, grad


def gravity_value_and_grad(Q: Array, inputs: CostInputs) -> tuple[Array, Soa]:
    """Sum of squared gravity residuals (t = 1..N-1) and its gradient for nodes 1..N-1.

    On the unit sphere ``h(q) = (0, u(q))``, ``u = (2(xz - wy), 2(yz + wx), w^2 - x^2 - y^2 +
    z^2) = R^T e_z``; ``h`` is scale invariant, so the gradient is the tangent projection of
    ``2 J_u^T (u - a)``.
    """
    n = inputs.n
    w, x, y, z = _rows(Q, 1, n)
    acc = inputs.acc
    rx = 2.0 * (x * z - w * y) - acc[0, 1:]
    ry = 2.0 * (y * z + w * x) - acc[1, 1:]
    rz = (w * w - x * x - y * y + z * z) - acc[2, 1:]
    gw = 4.0 * (-y * rx + x * ry + w * rz)
    gx = 4.0 * (z * rx + w * ry - x * rz)
    gy = 4.0 * (-w * rx + z * ry - y * rz)
    gz = 4.0 * (x * rx + y * ry + z * rz)
    radial = gw * w + gx * x + gy * y + gz * z
    grad = (gw - radial * w, gx - radial * x, gy - radial * y, gz - radial * z)
    return jnp.sum(rx * rx + ry * ry + rz * rz), grad


def pack(q: Array) -> Array:
    """(N, 4) trajectory -> padded state (4, N+1) (wxyz rows, identity dummy last column)."""
    xp = quat.xp_of(q)
    pad = xp.asarray([[1.0], [0.0], [0.0], [0.0]], dtype=q.dtype)
    return xp.concat([q.T, pad], axis=1)


def unpack(Q: Array) -> Array:
    """Padded state (4, N+1) -> (N, 4) trajectory."""
    return Q[:, :-1].T


# --------------------------------------------------------------------------------------------
# Terms and their sum


@dataclass(frozen=True)
class ResidualTerm:
    """One weighted least-squares term of the cost.

    Attributes:
        name: label used in cost records and plots (e.g. ``"motion"``).
        weight: default weight (dimensionless); the optimizer passes weights as traced
            values, so they can change without recompiling.
        residual: ``(q (N, 4), CostInputs) -> (M, k)`` residuals (the reference definition);
            the term's value is ``weight * sum(residual**2)``.
        value_and_grad: optional closed form ``(Q padded (4, N+1), CostInputs) -> (sum of
            squares, gradient for nodes 1..N-1 as a 4-tuple of (N-1,))``, valid on the unit
            sphere; terms without one are differentiated by autodiff in the analytic path too.
    """

    name: str
    weight: float
    residual: Callable[[Array, CostInputs], Array]
    value_and_grad: Callable[[Array, CostInputs], tuple[Array, Soa]] | None = None


def motion_term(weight: float = 1.0) -> ResidualTerm:
    """The seed's motion-model term (residual in radians; weight 1 in the seed)."""
    return ResidualTerm("motion", weight, motion_residuals, motion_value_and_grad)


def gravity_term(weight: float = 1.0) -> ResidualTerm:
    """The seed's accelerometer-vs-gravity term (residual in g; weight 1 in the seed)."""
    return ResidualTerm("gravity", weight, gravity_residuals, gravity_value_and_grad)


GRADIENTS = ("analytic", "autodiff")


@dataclass(frozen=True)
class SeedCost:
    """A cost ``sum_i weight_i * sum ||residual_i||^2`` over a tuple of :class:`ResidualTerm`.

    The default is the seed's cost (motion + gravity, equal weights). The jittable methods
    take the padded state ``Q`` (4, N+1) (see :func:`pack`) and a ``weights`` array
    (n_terms,); ``None`` means the terms' own weights.
    """

    terms: tuple[ResidualTerm, ...] = field(default_factory=lambda: (motion_term(), gravity_term()))

    @classmethod
    def with_weights(cls, motion: float = 1.0, gravity: float = 1.0) -> SeedCost:
        """The seed cost with the given term weights."""
        return cls((motion_term(motion), gravity_term(gravity)))

    @property
    def names(self) -> tuple[str, ...]:
        """Term names, in order."""
        return tuple(t.name for t in self.terms)

    def default_weights(self) -> np.ndarray:
        """(n_terms,) float64 weights of the terms."""
        return np.array([t.weight for t in self.terms], dtype=np.float64)

    def _w(self, weights: Array | None, dtype: Any) -> Array:
        w = self.default_weights() if weights is None else weights
        return jnp.asarray(w, dtype=dtype)

    def term_values(self, Q: Array, inputs: CostInputs, weights: Array | None = None) -> Array:
        """(n_terms,) weighted term values at the padded state ``Q``, from the residuals."""
        q = unpack(Q)
        sums = jnp.stack([jnp.sum(t.residual(q, inputs) ** 2) for t in self.terms])
        return self._w(weights, Q.dtype) * sums

    def value_and_grad(
        self, Q: Array, inputs: CostInputs, weights: Array | None = None,
        gradient: str = "analytic",
    ) -> tuple[Array, Soa]:
        """(term values (n_terms,), gradient for nodes 1..N-1 as a 4-tuple of (N-1,)).

        ``gradient="autodiff"``: reverse-mode autodiff of :meth:`term_values` (reference);
        ``"analytic"``: the closed forms (valid for unit quaternions, the PGD iterates).
        """
        if gradient not in GRADIENTS:
            raise ValueError(f"gradient must be one of {GRADIENTS}, got {gradient!r}")
        w = self._w(weights, Q.dtype)
        n = inputs.n
        if gradient == "autodiff":
            def total(Qv: Array) -> tuple[Array, Array]:
                vals = self.term_values(Qv, inputs, w)
                return jnp.sum(vals), vals

            (_, vals), g = jax.value_and_grad(total, has_aux=True)(Q)
            return vals, _rows(g, 1, n)
        vals = []
        grad: list[Array] | None = None
        for i, t in enumerate(self.terms):
            if t.value_and_grad is not None:
                v, g = t.value_and_grad(Q, inputs)
            else:
                def ss(Qv: Array, t: ResidualTerm = t) -> Array:
                    return jnp.sum(t.residual(unpack(Qv), inputs) ** 2)

                v, gq = jax.value_and_grad(ss)(Q)
                g = _rows(gq, 1, n)
            vals.append(w[i] * v)
            g = [w[i] * gk for gk in g]
            grad = g if grad is None else [grad[k] + g[k] for k in range(4)]
        assert grad is not None
        return jnp.stack(vals), tuple(grad)

    def evaluate(
        self, trajectory: np.ndarray, samples: ImuSamples, weights: Sequence[float] | None = None
    ) -> dict[str, float]:
        """Weighted term values (float64 numpy) of a trajectory (N, 4) wxyz, q_0 = its first row.

        Returns ``{name: value, ..., "total": sum}``.
        """
        traj = np.asarray(trajectory, dtype=np.float64)
        if traj.shape != (len(samples), 4):
            raise DataError(samples.source, f"trajectory shape {traj.shape} != ({len(samples)}, 4)")
        d = np.concatenate([motion_increments(samples.ts, samples.gyro), [[1.0, 0, 0, 0]]])
        mask = np.ones(len(samples))
        mask[-1] = 0.0
        inputs = CostInputs(dq_pad=d.T, pair_mask=mask,
                            acc=np.asarray(samples.acc, dtype=np.float64).T, q0=traj[0])
        w = self.default_weights() if weights is None else np.asarray(weights, dtype=np.float64)
        out = {t.name: float(w[i] * np.sum(t.residual(traj, inputs) ** 2))
               for i, t in enumerate(self.terms)}
        out["total"] = float(sum(out.values()))
        return out
