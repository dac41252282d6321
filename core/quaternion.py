"""Batched unit-quaternion algebra for numpy and JAX arrays (one implementation for both).

Convention: Hamilton product, scalar first ``(w, x, y, z)``; a unit quaternion ``q`` maps body
vectors to world vectors, ``v_world = q v_body q^-1``. Arrays have the quaternion on the last
axis, ``(..., 4)``; vectors ``(..., 3)``; rotation matrices ``(..., 3, 3)``.

Every function takes numpy arrays (and returns numpy, float64 unless given float32) or JAX
arrays / tracers (returns JAX, jit- and grad-safe). ``exp``/``log`` and their gradients are
finite at the identity (zero rotation) and at 180 degrees; they use the "double where" trick so
that no NaN is produced in either branch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from core.hints import Array, Quat

#: Below this squared vector norm the series expansions of exp/log are used.
_SMALL2 = 1e-12


def xp_of(*arrays: Array) -> Any:
    """Array namespace (``numpy`` or ``jax.numpy``) of the given arrays; JAX wins if mixed."""
    for a in arrays:
        if hasattr(a, "__array_namespace__") and not isinstance(a, np.ndarray):
            return a.__array_namespace__()
    return np


def _as_array(a: Array) -> Array:
    return a if hasattr(a, "__array_namespace__") else np.asarray(a, dtype=np.float64)


def identity(shape: tuple[int, ...] = (), dtype: Any = np.float64) -> np.ndarray:
    """Identity quaternions ``(*shape, 4)`` = ``(1, 0, 0, 0)``."""
    q = np.zeros((*shape, 4), dtype=dtype)
    q[..., 0] = 1.0
    return q


def normalize(q: Array) -> Quat:
    """Project onto the unit sphere, ``q / |q|`` (the PGD projection)."""
    q = _as_array(q)
    xp = xp_of(q)
    return q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))


def multiply_wxyz(p: tuple[Array, Array, Array, Array],
                  q: tuple[Array, Array, Array, Array]) -> tuple[Array, Array, Array, Array]:
    """Hamilton product on quaternions given as component tuples ``(w, x, y, z)``.

    Each component is an array of any (broadcastable) shape; this is the structure-of-arrays
    form the fast PGD gradient uses (components contiguous along time). :func:`multiply` is
    this function applied to the last axis.
    """
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def multiply(p: Quat, q: Quat) -> Quat:
    """Hamilton product ``p o q`` (broadcast over leading axes)."""
    p, q = _as_array(p), _as_array(q)
    xp = xp_of(p, q)
    prod = multiply_wxyz((p[..., 0], p[..., 1], p[..., 2], p[..., 3]),
                         (q[..., 0], q[..., 1], q[..., 2], q[..., 3]))
    return xp.stack(prod, axis=-1)


def conjugate(q: Quat) -> Quat:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion."""
    q = _as_array(q)
    xp = xp_of(q)
    return xp.concat([q[..., :1], -q[..., 1:]], axis=-1)


def inverse(q: Array) -> Array:
    """Inverse ``conj(q) / |q|^2`` (valid for any non-zero quaternion)."""
    q = _as_array(q)
    xp = xp_of(q)
    return conjugate(q) / xp.sum(q * q, axis=-1, keepdims=True)


def exp(q: Array) -> Array:
    """Quaternion exponential of ``q = (s, v)``: ``e^s (cos|v|, v sin|v| / |v|)``.

    For a pure quaternion ``(0, phi / 2)`` this is the rotation by the rotation vector ``phi``
    (radians, axis * angle). Finite value and gradient at ``v = 0``.
    """
    q = _as_array(q)
    xp = xp_of(q)
    s, v = q[..., 0], q[..., 1:]
    n2 = xp.sum(v * v, axis=-1)
    small = n2 < _SMALL2
    n = xp.sqrt(xp.where(small, 1.0, n2))
    sinc = xp.where(small, 1.0 - n2 / 6.0, xp.sin(n) / n)
    cos = xp.where(small, 1.0 - n2 / 2.0, xp.cos(n))
    es = xp.exp(s)
    return xp.concat([(es * cos)[..., None], (es * sinc)[..., None] * v], axis=-1)


def log(q: Array) -> Array:
    """Quaternion logarithm ``(log|q|, v / |v| * atan2(|v|, w))`` of any non-zero quaternion.

    For a unit quaternion the vector part is half the rotation vector. Finite value and
    gradient at the identity (``v = 0``) and at 180 degrees (``w = 0``).
    """
    q = _as_array(q)
    xp = xp_of(q)
    w, v = q[..., 0], q[..., 1:]
    n2 = xp.sum(v * v, axis=-1)
    small = n2 < _SMALL2
    series = small & (w > 0)  # near the identity: atan2(|v|, w) / |v| ~ 1/w - |v|^2 / (3 w^3)
    n = xp.sqrt(xp.where(small, 1.0, n2))
    w_safe = xp.where(series, w, 1.0)
    ratio = xp.where(small, 1.0 / w_safe - n2 / (3.0 * w_safe**3), xp.atan2(n, w) / n)
    # Near -1 (a full turn, w < 0, |v| -> 0) the ratio ~ pi / |v| is large but exact; at v = 0
    # exactly the axis is undefined and x is used, so that exp(log q) = q still holds.
    flip = small & (w <= 0)
    nz = flip & (n2 > 0)
    n_f = xp.sqrt(xp.where(nz, n2, 1.0))
    ratio = xp.where(flip, xp.atan2(n_f, xp.where(nz, w, -1.0)) / n_f, ratio)
    norm2 = w * w + n2
    axis = xp.asarray([1.0, 0.0, 0.0], dtype=v.dtype)
    vec = xp.where((flip & ~nz)[..., None], xp.pi * axis, ratio[..., None] * v)
    scalar = 0.5 * xp.log(xp.where(norm2 > 0, norm2, 1.0))
    return xp.concat([scalar[..., None], vec], axis=-1)


def from_rotvec(phi: Array) -> Quat:
    """Unit quaternion of the rotation vector ``phi`` (radians, ``(..., 3)``): exp((0, phi/2))."""
    phi = _as_array(phi)
    xp = xp_of(phi)
    zeros = xp.zeros_like(phi[..., :1])
    return exp(xp.concat([zeros, 0.5 * phi], axis=-1))


def to_rotvec(q: Quat) -> Array:
    """Rotation vector (radians, ``(..., 3)``) of a unit quaternion: ``2 * log(q).vec``.

    The sign of ``q`` is chosen with ``w >= 0`` so the angle is in ``[0, pi]``.
    """
    q = _as_array(q)
    xp = xp_of(q)
    q = xp.where(q[..., :1] < 0, -q, q)
    return 2.0 * log(q)[..., 1:]


def cross(a: Array, b: Array) -> Array:
    """Cross product of 3-vectors on the last axis (broadcast over leading axes)."""
    a, b = _as_array(a), _as_array(b)
    xp = xp_of(a, b)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def rotate(q: Quat, v: Array) -> Array:
    """Rotate vectors ``v`` (``(..., 3)``) by unit quaternions ``q``: ``q v q^-1``."""
    q, v = _as_array(q), _as_array(v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def to_matrix(q: Quat) -> Array:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions (body -> world: ``v_w = R v_b``)."""
    q = _as_array(q)
    xp = xp_of(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def from_matrix(R: Array) -> np.ndarray:
    """Unit quaternions (``w >= 0``) of rotation matrices ``(..., 3, 3)`` (numpy, float64).

    Uses the numerically stable branch (largest diagonal element) per matrix. NaN matrices give
    NaN quaternions.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    nan_rows = ~np.isfinite(cand).all(axis=-1)
    k = np.argmax(np.where(nan_rows[:, None], 0.0, cand), axis=-1)
    q = np.empty((m.shape[0], 4))
    with np.errstate(invalid="ignore", divide="ignore"):
        for branch in range(4):
            sel = k == branch
            if not np.any(sel):
                continue
            a = m[sel]
            if branch == 0:
                s = 2.0 * np.sqrt(np.maximum(1.0 + tr[sel], 0.0))
                q[sel] = np.stack(
                    [0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                     (a[:, 1, 0] - a[:, 0, 1]) / s], axis=-1)
            elif branch == 1:
                s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2], 0.0))
                q[sel] = np.stack(
                    [(a[:, 2, 1] - a[:, 1, 2]) / s, 0.25 * s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                     (a[:, 0, 2] + a[:, 2, 0]) / s], axis=-1)
            elif branch == 2:
                s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2], 0.0))
                q[sel] = np.stack(
                    [(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s, 0.25 * s,
                     (a[:, 1, 2] + a[:, 2, 1]) / s], axis=-1)
            else:
                s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1], 0.0))
                q[sel] = np.stack(
                    [(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                     (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s], axis=-1)
        q[nan_rows] = np.nan
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def to_euler_zyx(q: Quat) -> np.ndarray:
    """ZYX Euler angles ``(..., 3)`` as ``(roll, pitch, yaw)`` in radians (numpy).

    ``R = Rz(yaw) Ry(pitch) Rx(roll)``; pitch in ``[-pi/2, pi/2]``.
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def from_euler_zyx(rpy: Array) -> np.ndarray:
    """Unit quaternions of ZYX Euler angles ``(..., 3)`` = ``(roll, pitch, yaw)`` radians."""
    rpy = np.asarray(rpy, dtype=np.float64)
    e = np.zeros(rpy.shape[:-1] + (3,))
    qx = from_rotvec(e + np.array([1.0, 0, 0]) * rpy[..., :1])
    qy = from_rotvec(e + np.array([0, 1.0, 0]) * rpy[..., 1:2])
    qz = from_rotvec(e + np.array([0, 0, 1.0]) * rpy[..., 2:3])
    return multiply(qz, multiply(qy, qx))


def angle_between(p: Quat, q: Quat) -> np.ndarray:
    """Geodesic angle (radians, ``[0, pi]``) between unit quaternions ``p`` and ``q``."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    d = np.abs(np.sum(p * q, axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(ts_src: np.ndarray, q_src: np.ndarray, ts_query: np.ndarray) -> np.ndarray:
    """Spherical-linear interpolation of a unit-quaternion trajectory at query times.

    ``ts_src`` (N,) increasing seconds, ``q_src`` (N, 4) wxyz; ``ts_query`` (K,). Queries outside
    ``[ts_src[0], ts_src[-1]]`` give NaN rows (callers skip them). Sign flips between samples
    are handled (shortest arc). Rows of ``q_src`` that are NaN propagate NaN to their
    neighbourhood only.
    """
    ts_src = np.asarray(ts_src, dtype=np.float64)
    q_src = np.asarray(q_src, dtype=np.float64)
    ts_query = np.asarray(ts_query, dtype=np.float64)
    out = np.full((ts_query.shape[0], 4), np.nan)
    if ts_src.shape[0] == 0:
        return out
    inside = (ts_query >= ts_src[0]) & (ts_query <= ts_src[-1])
    if ts_src.shape[0] == 1:
        out[inside] = q_src[0]
        return out
    tq = ts_query[inside]
    i = np.clip(np.searchsorted(ts_src, tq, side="right") - 1, 0, ts_src.shape[0] - 2)
    t0, t1 = ts_src[i], ts_src[i + 1]
    u = np.clip((tq - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0, 1.0)
    q0, q1 = q_src[i], q_src[i + 1]
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    rel = multiply(conjugate(q0), q1)
    step = from_rotvec(u[:, None] * to_rotvec(rel))
    out[inside] = normalize(multiply(q0, step))
    return out
