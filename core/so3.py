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


def _combine(phi: np.ndarray, *coefs: tuple) -> list[np.ndarray]:
    """``I + c1 hat(phi) + c2 hat(phi)^2`` (..., 3, 3) for each ``(c1, c2)`` pair of
    per-vector scalars, using ``hat(phi)^2 = phi phi^T - |phi|^2 I`` (computed
    component-major, the shared products once, then laid out)."""
    shape = phi.shape[:-1]
    x, y, z = np.ascontiguousarray(np.moveaxis(phi.reshape(-1, 3), -1, 0))
    th2 = x * x + y * y + z * z
    sq = (x * x - th2, y * y - th2, z * z - th2)
    xy, xz, yz = x * y, x * z, y * z
    outs = []
    for c1, c2 in coefs:
        c1 = np.broadcast_to(np.asarray(c1, dtype=np.float64), shape).reshape(-1)
        c2 = np.asarray(c2, dtype=np.float64).reshape(-1)
        out = np.empty((9, x.shape[0]))
        out[0] = 1.0 + c2 * sq[0]
        out[4] = 1.0 + c2 * sq[1]
        out[8] = 1.0 + c2 * sq[2]
        cx, cy, cz = c1 * x, c1 * y, c1 * z
        bxy, bxz, byz = c2 * xy, c2 * xz, c2 * yz
        out[1], out[3] = bxy - cz, bxy + cz
        out[2], out[6] = bxz + cy, bxz - cy
        out[5], out[7] = byz - cx, byz + cx
        outs.append(np.ascontiguousarray(out.T).reshape(shape + (3, 3)))
    return outs


def _trig(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3)``, ``t = |phi|`` (series near 0)."""
    th2 = np.sum(phi * phi, -1)
    small = th2 < _SMALL2
    th2s = np.where(small, 1.0, th2)
    th = np.sqrt(th2s)
    sin = np.sin(th)
    a = np.where(small, 1.0 - th2 / 6.0, sin / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / th2s)
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - sin) / (th2s * th))
    return a, b, c


def exp_matrix(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Exp(phi)`` (..., 3, 3) of rotation vectors ``phi`` (..., 3), rad
    (Rodrigues: ``I + sin t / t K + (1 - cos t) / t^2 K^2``)."""
    phi = np.asarray(phi, dtype=np.float64)
    a, b, _ = _trig(phi)
    return _combine(phi, (a, b))[0]


def exp_inv_and_right_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Exp(phi)^T, Jr(phi))`` together (they share the trigonometry), each (..., 3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    a, b, c = _trig(phi)
    e_inv, jr = _combine(phi, (-a, b), (-b, c))
    return e_inv, jr


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian ``Jr(phi)`` (..., 3, 3) of SO(3) at rotation vectors ``phi`` (..., 3), rad:
    ``Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d)``."""
    phi = np.asarray(phi, dtype=np.float64)
    _, b, c = _trig(phi)
    return _combine(phi, (-b, c))[0]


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
    return _combine(phi, (0.5, _inv_coefficient(np.sum(phi * phi, -1))))[0]


def left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian ``Jl^-1(phi) = Jr^-1(-phi) = Jr^-1(phi) Exp(phi)^T`` (..., 3, 3):
    ``Log(Exp(d) Exp(phi)) ~ phi + Jl^-1(phi) d``."""
    phi = np.asarray(phi, dtype=np.float64)
    return _combine(phi, (-0.5, _inv_coefficient(np.sum(phi * phi, -1))))[0]


def jacobians_inv(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Jr^-1(phi), Jl^-1(phi))`` together (they share everything but the sign of the
    ``hat(phi) / 2`` term), each (..., 3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    c = _inv_coefficient(np.sum(phi * phi, -1))
    jr_inv, jl_inv = _combine(phi, (0.5, c), (-0.5, c))
    return jr_inv, jl_inv
