"""SO(3) tangent-space helpers (numpy, float64, batched over leading axes).

Conventions: rotation vectors ``phi`` in radians (axis * angle), ``Exp(phi)`` the rotation
matrix, right perturbations ``R Exp(delta)``. The Jacobians are the standard ones:

* right Jacobian ``Jr(phi)``: ``Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d)``;
* its inverse ``Jr^-1(phi)``: ``Log(Exp(phi) Exp(d)) ~ phi + Jr^-1(phi) d``;
* the left inverse ``Jl^-1(phi) = Jr^-1(-phi) = Jr^-1(phi) Exp(phi)^T``:
  ``Log(Exp(d) Exp(phi)) ~ phi + Jl^-1(phi) d``.

With ``K = hat(phi)``, ``theta = |phi|`` they are ``I - a K + b K^2`` (``Jr``) and
``I +- K / 2 + c K^2`` (``Jr^-1`` / ``Jl^-1``), ``K^2 = phi phi^T - theta^2 I``; series
expansions below ``theta^2 < 1e-8`` keep them finite and exact to rounding near 0.
"""

from __future__ import annotations

import numpy as np

_SMALL2 = 1e-8


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrices ``[v]x`` (..., 3, 3) of vectors ``v`` (..., 3), ``[v]x u = v x u``."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros(v.shape[:-1] + (3, 3))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def _combine(phi: np.ndarray, c1: np.ndarray | float, c2: np.ndarray) -> np.ndarray:
    """``I + c1 hat(phi) + c2 hat(phi)^2`` (..., 3, 3) with per-vector scalars, using
    ``hat(phi)^2 = phi phi^T - |phi|^2 I`` (computed component-major, then laid out)."""
    shape = phi.shape[:-1]
    x, y, z = np.ascontiguousarray(np.moveaxis(phi.reshape(-1, 3), -1, 0))
    c1 = np.broadcast_to(np.asarray(c1, dtype=np.float64), shape).reshape(-1)
    c2 = np.asarray(c2, dtype=np.float64).reshape(-1)
    th2 = x * x + y * y + z * z
    out = np.empty((9, x.shape[0]))
    bx, by = c2 * x, c2 * y
    out[0] = 1.0 + c2 * (x * x - th2)
    out[4] = 1.0 + c2 * (y * y - th2)
    out[8] = 1.0 + c2 * (z * z - th2)
    cx, cy, cz = c1 * x, c1 * y, c1 * z
    xy, xz, yz = bx * y, bx * z, by * z
    out[1], out[3] = xy - cz, xy + cz
    out[2], out[6] = xz + cy, xz - cy
    out[5], out[7] = yz - cx, yz + cx
    return np.ascontiguousarray(out.T).reshape(shape + (3, 3))


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian ``Jr(phi)`` (..., 3, 3) of SO(3) at rotation vectors ``phi`` (..., 3), rad:
    ``Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d)``."""
    phi = np.asarray(phi, dtype=np.float64)
    th2 = np.sum(phi * phi, -1)
    small = th2 < _SMALL2
    th2s = np.where(small, 1.0, th2)
    th = np.sqrt(th2s)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / th2s)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - np.sin(th)) / (th2s * th))
    return _combine(phi, -a, b)


def _inv_coefficient(th2: np.ndarray) -> np.ndarray:
    """``c = 1/theta^2 - (1 + cos theta) / (2 theta sin theta)`` (series near 0)."""
    small = th2 < _SMALL2
    th2s = np.where(small, 1.0, th2)
    th = np.sqrt(th2s)
    big = 1.0 / th2s - (1.0 + np.cos(th)) / (2.0 * th * np.where(small, 1.0, np.sin(th)))
    return np.where(small, 1.0 / 12.0 + th2 / 720.0, big)


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse right Jacobian ``Jr^-1(phi)`` (..., 3, 3), rotation vectors ``phi`` (..., 3) in
    rad (|phi| < pi): ``Log(Exp(phi) Exp(d)) ~ phi + Jr^-1(phi) d``."""
    phi = np.asarray(phi, dtype=np.float64)
    return _combine(phi, 0.5, _inv_coefficient(np.sum(phi * phi, -1)))


def left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian ``Jl^-1(phi) = Jr^-1(-phi) = Jr^-1(phi) Exp(phi)^T`` (..., 3, 3):
    ``Log(Exp(d) Exp(phi)) ~ phi + Jl^-1(phi) d``."""
    phi = np.asarray(phi, dtype=np.float64)
    return _combine(phi, -0.5, _inv_coefficient(np.sum(phi * phi, -1)))


def jacobians_inv(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Jr^-1(phi), Jl^-1(phi))`` together (they share everything but the sign of the
    ``hat(phi) / 2`` term), each (..., 3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    c = _inv_coefficient(np.sum(phi * phi, -1))
    sym = _combine(phi, 0.0, c)  # I + c hat^2
    half = 0.5 * hat(phi)
    return sym + half, sym - half
