"""The smoother's Gauss-Newton step compiled with numba (float64): the initial gyro
integration; one pass over the samples that evaluates the residuals, Jacobians and cost and
writes the band rows, with the banded Cholesky factorisation + forward substitution following
a few rows behind (or, with priors, run after them are added); the back substitution; and a
retraction and a cost pass for the line search.

Same model, same band layout and the same solver order as :mod:`core.smoother_band` (the
numpy path, used when numba is not importable or the environment variable
``IMU_PANORAMA_NO_NUMBA`` is set: :data:`AVAILABLE`). The absolute-orientation
priors (few samples) are evaluated in numpy and added to the band afterwards.

Band storage here is C-ordered ``(9 T, KD + 1)``: ``band[j, d] = H[j + d, j]`` (the transpose
of LAPACK's Fortran-ordered lower band, the same memory); the unknowns of a sample are ordered
(velocity, orientation, bias) and the gradient / step are kept in that order (``(T, 9)``)
until :func:`to_state_order`.
"""

from __future__ import annotations

import math
import os

import numpy as np

from core.smoother_model import G0, _huber_cost, _huber_weights, _qlog, _qmul
from core.so3 import right_jacobian_inv

try:  # pragma: no cover - depends on the installation
    if os.environ.get("IMU_PANORAMA_NO_NUMBA"):
        raise ImportError("IMU_PANORAMA_NO_NUMBA is set")
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover
    AVAILABLE = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        """Stand-in: the functions stay plain Python (never called: AVAILABLE is False)."""
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

#: solver position -> state index within a sample's block (v, theta, bg)
ORDER = np.array([3, 4, 5, 0, 1, 2, 6, 7, 8])
KD = 11
_V, _TH, _BG = 0, 3, 6
_JIT = {"cache": True, "fastmath": False, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def _combine(x, y, z, c1, c2, out):  # pragma: no cover - compiled
    """out = I + c1 hat(phi) + c2 hat(phi)^2 (3 x 3), phi = (x, y, z)."""
    th2 = x * x + y * y + z * z
    out[0, 0] = 1.0 + c2 * (x * x - th2)
    out[1, 1] = 1.0 + c2 * (y * y - th2)
    out[2, 2] = 1.0 + c2 * (z * z - th2)
    bxy, bxz, byz = c2 * (x * y), c2 * (x * z), c2 * (y * z)
    cx, cy, cz = c1 * x, c1 * y, c1 * z
    out[0, 1], out[1, 0] = bxy - cz, bxy + cz
    out[0, 2], out[2, 0] = bxz + cy, bxz - cy
    out[1, 2], out[2, 1] = byz - cx, byz + cx


@njit(**_JIT)
def _step_residuals(t, q, v, bg, tau, gyro, acc):  # pragma: no cover - compiled
    """Motion residual r_m, step rotation vector phi, velocity residual r_v of step t."""
    aw, ax, ay, az = q[t, 0], q[t, 1], q[t, 2], q[t, 3]
    bw, bx, by, bz = q[t + 1, 0], q[t + 1, 1], q[t + 1, 2], q[t + 1, 3]
    # rel = conj(a) o b
    rw = aw * bw + ax * bx + ay * by + az * bz
    rx = aw * bx - ax * bw - ay * bz + az * by
    ry = aw * by + ax * bz - ay * bw - az * bx
    rz = aw * bz - ax * by + ay * bx - az * bw
    ta = tau[t]
    p0 = ta * (gyro[t, 0] - bg[t, 0])
    p1 = ta * (gyro[t, 1] - bg[t, 1])
    p2 = ta * (gyro[t, 2] - bg[t, 2])
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    th = math.sqrt(th2)
    if th2 < 1e-12:
        k = 0.5 - th2 / 48.0
    else:
        k = math.sin(0.5 * th) / th
    ew, ex, ey, ez = math.cos(0.5 * th), p0 * k, p1 * k, p2 * k
    # m = conj(E) o rel
    mw = ew * rw + ex * rx + ey * ry + ez * rz
    mx = ew * rx - ex * rw - ey * rz + ez * ry
    my = ew * ry + ex * rz - ey * rw - ez * rx
    mz = ew * rz - ex * ry + ey * rx - ez * rw
    sign = -1.0 if mw < 0 else 1.0
    mw = mw * sign
    n2 = mx * mx + my * my + mz * mz
    if n2 < 1e-12:
        ratio = 2.0 / mw - 2.0 * n2 / (3.0 * mw**3)
    else:
        n = math.sqrt(n2)
        ratio = 2.0 * math.atan2(n, mw) / n
    ratio *= sign
    r0, r1, r2 = mx * ratio, my * ratio, mz * ratio
    # R_t a_t - e3
    a0, a1, a2 = acc[t, 0], acc[t, 1], acc[t, 2]
    tx = 2.0 * (ay * a2 - az * a1)
    ty = 2.0 * (az * a0 - ax * a2)
    tz = 2.0 * (ax * a1 - ay * a0)
    w0 = acc[t, 0] + aw * tx + (ay * tz - az * ty)
    w1 = acc[t, 1] + aw * ty + (az * tx - ax * tz)
    w2 = acc[t, 2] - 1.0 + aw * tz + (ax * ty - ay * tx)
    s = ta * G0
    v0 = v[t + 1, 0] - v[t, 0] - s * w0
    v1 = v[t + 1, 1] - v[t, 1] - s * w1
    v2 = v[t + 1, 2] - v[t, 2] - s * w2
    return r0, r1, r2, p0, p1, p2, v0, v1, v2


@njit(**_JIT)
def _huber_w(z2, k):  # pragma: no cover - compiled
    z = math.sqrt(z2)
    if z <= k:
        return 1.0
    return k / max(z, 1e-300)


@njit(**_JIT)
def _huber_c(z2, k):  # pragma: no cover - compiled
    z = math.sqrt(z2)
    if z <= k:
        return 0.5 * z2
    return k * z - 0.5 * k * k


@njit(**_JIT)
def cost(q, v, bg, tau, gyro, acc, w_motion, w_vel, w_vprior, w_bg_walk, huber_k,
         bias_info):  # pragma: no cover - compiled
    """Robust cost without the orientation priors (same terms as ``_cost``)."""
    T = q.shape[0]
    cm = 0.0
    cv = 0.0
    cp = 0.0
    cb = 0.0
    for t in range(T - 1):
        r0, r1, r2, _, _, _, v0, v1, v2 = _step_residuals(t, q, v, bg, tau, gyro, acc)
        cm += w_motion[t] * (r0 * r0 + r1 * r1 + r2 * r2)
        cv += _huber_c(w_vel[t] * (v0 * v0 + v1 * v1 + v2 * v2), huber_k)
        d0 = bg[t + 1, 0] - bg[t, 0]
        d1 = bg[t + 1, 1] - bg[t, 1]
        d2 = bg[t + 1, 2] - bg[t, 2]
        cb += w_bg_walk[t] * (d0 * d0 + d1 * d1 + d2 * d2)
    for t in range(T):
        cp += w_vprior[t] * (v[t, 0] ** 2 + v[t, 1] ** 2 + v[t, 2] ** 2)
    c = 0.5 * cm + cv + 0.5 * cp + 0.5 * cb
    c += 0.5 * (bg[0, 0] ** 2 + bg[0, 1] ** 2 + bg[0, 2] ** 2) * bias_info
    return c


@njit(**_JIT)
def integrate(tau, gyro, q0, out):  # pragma: no cover - compiled
    """Plain gyro integration into ``out`` ((T, 4) wxyz body -> world): ``q_{t+1} = q_t o
    Exp(tau_t w_t)`` from ``q0`` (unit), each row normalised; the sequential form of
    :func:`core.integration.integrate_gyro` (same products, rounding aside)."""
    pw, px, py, pz = q0[0], q0[1], q0[2], q0[3]
    out[0, 0], out[0, 1], out[0, 2], out[0, 3] = pw, px, py, pz
    for t in range(out.shape[0] - 1):
        h0 = 0.5 * tau[t] * gyro[t, 0]
        h1 = 0.5 * tau[t] * gyro[t, 1]
        h2 = 0.5 * tau[t] * gyro[t, 2]
        n2 = h0 * h0 + h1 * h1 + h2 * h2
        if n2 < 1e-12:
            k, rw = 1.0 - n2 / 6.0, 1.0 - n2 / 2.0
        else:
            n = math.sqrt(n2)
            k, rw = math.sin(n) / n, math.cos(n)
        rx, ry, rz = h0 * k, h1 * k, h2 * k
        a = pw * rw - px * rx - py * ry - pz * rz
        b = pw * rx + px * rw + py * rz - pz * ry
        c = pw * ry - px * rz + py * rw + pz * rx
        d = pw * rz + px * ry - py * rx + pz * rw
        pw, px, py, pz = a, b, c, d
        n = math.sqrt(a * a + b * b + c * c + d * d)
        out[t + 1, 0], out[t + 1, 1], out[t + 1, 2], out[t + 1, 3] = a / n, b / n, c / n, d / n


@njit(**_JIT)
def retract(q, v, bg, dx, step, q_out, v_out, bg_out):  # pragma: no cover - compiled
    """``q <- q o Exp(step dtheta)`` (normalised), v, bg += step d(.); dx in solver order."""
    T = q.shape[0]
    for t in range(T):
        d0 = dx[t, _TH] * step
        d1 = dx[t, _TH + 1] * step
        d2 = dx[t, _TH + 2] * step
        th2 = d0 * d0 + d1 * d1 + d2 * d2
        th = math.sqrt(th2)
        if th2 < 1e-12:
            k = 0.5 - th2 / 48.0
        else:
            k = math.sin(0.5 * th) / th
        rw, rx, ry, rz = math.cos(0.5 * th), d0 * k, d1 * k, d2 * k
        pw, px, py, pz = q[t, 0], q[t, 1], q[t, 2], q[t, 3]
        a = pw * rw - px * rx - py * ry - pz * rz
        b = pw * rx + px * rw + py * rz - pz * ry
        c = pw * ry - px * rz + py * rw + pz * rx
        d = pw * rz + px * ry - py * rx + pz * rw
        n = math.sqrt(a * a + b * b + c * c + d * d)
        q_out[t, 0], q_out[t, 1], q_out[t, 2], q_out[t, 3] = a / n, b / n, c / n, d / n
        for i in range(3):
            v_out[t, i] = v[t, i] + step * dx[t, _V + i]
            bg_out[t, i] = bg[t, i] + step * dx[t, _BG + i]


@njit(**_JIT)
def assemble(q, v, bg, tau, gyro, acc, w_motion, w_vel, w_vprior, w_bg_walk, huber_k,
             bias_info, gauge, band, g, b, factor):  # pragma: no cover - compiled
    """Fill ``band`` ((9 T, KD + 1), C order) and ``g`` ((T, 9), solver order) with the
    Gauss-Newton system at (q, v, bg), without the orientation priors. ``gauge`` is (3, 3),
    the heading-gauge information on sample 0's orientation (zeros when dropped).
    With ``factor`` (no priors to add), the factorisation and forward substitution of
    :func:`cholesky_solve` on ``b = -g`` (flat (9 T,)) follow the assembly two samples behind,
    while the rows they touch are in cache (same operations in the same order, the same
    result to the bit); :func:`back_substitute` then finishes the solve. Returns the cost at
    (q, v, bg), the same number as :func:`cost` (same terms in the same order), and 0 or the
    1-based row where ``H`` is not positive definite."""
    T = q.shape[0]
    D = np.zeros((9, 9))  # H[block t, block t] being completed
    Dn = np.zeros((9, 9))  # contributions to H[block t+1, block t+1]
    O = np.zeros((9, 9))  # H[block t+1, block t]
    J0 = np.empty((3, 3))
    Jb = np.empty((3, 3))
    J1 = np.empty((3, 3))
    Jl = np.empty((3, 3))
    Ei = np.empty((3, 3))
    Jr = np.empty((3, 3))
    C = np.empty((3, 3))
    g[:, :] = 0.0
    lrow = np.empty(KD + 1)  # factorisation scratch
    info = 0
    cm = 0.0  # cost terms, summed as in cost()
    cv = 0.0
    cp = 0.0
    cb = 0.0
    for i in range(3):
        for j in range(3):
            D[_TH + i, _TH + j] += gauge[i, j]
        D[_BG + i, _BG + i] += bias_info
        g[0, _BG + i] += bg[0, i] * bias_info
    for t in range(T):
        O[:, :] = 0.0
        Dn[:, :] = 0.0
        wvp = w_vprior[t]
        cp += wvp * (v[t, 0] ** 2 + v[t, 1] ** 2 + v[t, 2] ** 2)
        for i in range(3):
            D[_V + i, _V + i] += wvp
            g[t, _V + i] += wvp * v[t, i]
        if t < T - 1:
            r0, r1, r2, p0, p1, p2, v0, v1, v2 = _step_residuals(t, q, v, bg, tau, gyro, acc)
            cm += w_motion[t] * (r0 * r0 + r1 * r1 + r2 * r2)
            cv += _huber_c(w_vel[t] * (v0 * v0 + v1 * v1 + v2 * v2), huber_k)
            d0 = bg[t + 1, 0] - bg[t, 0]
            d1 = bg[t + 1, 1] - bg[t, 1]
            d2 = bg[t + 1, 2] - bg[t, 2]
            cb += w_bg_walk[t] * (d0 * d0 + d1 * d1 + d2 * d2)
            # --- motion: d/dth_t = -Jl^-1(r) E^T, d/dbg_t = tau Jl^-1(r) Jr(phi),
            # d/dth_{t+1} = Jr^-1(r)
            th2 = r0 * r0 + r1 * r1 + r2 * r2
            if th2 < 1e-8:
                ci = 1.0 / 12.0 + th2 / 720.0
            else:
                th = math.sqrt(th2)
                ci = 1.0 / th2 - (1.0 + math.cos(th)) / (2.0 * th * math.sin(th))
            _combine(r0, r1, r2, 0.5, ci, J1)
            _combine(r0, r1, r2, -0.5, ci, Jl)
            ph2 = p0 * p0 + p1 * p1 + p2 * p2
            if ph2 < 1e-8:
                ta_ = 1.0 - ph2 / 6.0
                tb_ = 0.5 - ph2 / 24.0
                tc_ = 1.0 / 6.0 - ph2 / 120.0
            else:
                ph = math.sqrt(ph2)
                sn = math.sin(ph)
                ta_ = sn / ph
                tb_ = (1.0 - math.cos(ph)) / ph2
                tc_ = (ph - sn) / (ph2 * ph)
            _combine(p0, p1, p2, -ta_, tb_, Ei)
            _combine(p0, p1, p2, -tb_, tc_, Jr)
            ta = tau[t]
            for i in range(3):
                for j in range(3):
                    s0 = 0.0
                    s1 = 0.0
                    for k in range(3):
                        s0 += Jl[i, k] * Ei[k, j]
                        s1 += Jl[i, k] * Jr[k, j]
                    J0[i, j] = s0
                    Jb[i, j] = s1 * ta
            wm = w_motion[t]
            for i in range(3):
                for j in range(3):
                    a00 = 0.0
                    abt = 0.0
                    abb = 0.0
                    a11 = 0.0
                    a10 = 0.0
                    a1b = 0.0
                    for k in range(3):
                        a00 += J0[k, i] * J0[k, j]
                        abt += Jb[k, i] * J0[k, j]
                        abb += Jb[k, i] * Jb[k, j]
                        a11 += J1[k, i] * J1[k, j]
                        a10 += J1[k, i] * J0[k, j]
                        a1b += J1[k, i] * Jb[k, j]
                    D[_TH + i, _TH + j] += wm * a00
                    D[_BG + i, _TH + j] -= wm * abt
                    D[_TH + j, _BG + i] -= wm * abt
                    D[_BG + i, _BG + j] += wm * abb
                    Dn[_TH + i, _TH + j] += wm * a11
                    O[_TH + i, _TH + j] -= wm * a10
                    O[_TH + i, _BG + j] += wm * a1b
            for i in range(3):
                s0 = 0.0
                sb = 0.0
                s1 = 0.0
                rr = (r0, r1, r2)
                for k in range(3):
                    s0 += J0[k, i] * rr[k]
                    sb += Jb[k, i] * rr[k]
                    s1 += J1[k, i] * rr[k]
                g[t, _TH + i] -= wm * s0
                g[t, _BG + i] += wm * sb
                g[t + 1, _TH + i] += wm * s1
            # --- velocity (Huber by IRLS): d/dth_t = C = tau g0 R_t [a]x, d/dv_t = -I,
            # d/dv_{t+1} = I; C^T C = (tau g0)^2 (|a|^2 I - a a^T)
            wv = w_vel[t]
            wv = wv * _huber_w(wv * (v0 * v0 + v1 * v1 + v2 * v2), huber_k)
            s = tau[t] * G0
            x, y, z, w = q[t, 1], q[t, 2], q[t, 3], q[t, 0]
            R00 = 1 - 2 * (y * y + z * z)
            R01 = 2 * (x * y - w * z)
            R02 = 2 * (x * z + w * y)
            R10 = 2 * (x * y + w * z)
            R11 = 1 - 2 * (x * x + z * z)
            R12 = 2 * (y * z - w * x)
            R20 = 2 * (x * z - w * y)
            R21 = 2 * (y * z + w * x)
            R22 = 1 - 2 * (x * x + y * y)
            a0, a1, a2 = acc[t, 0], acc[t, 1], acc[t, 2]
            # R [a]x, [a]x = [[0, -a2, a1], [a2, 0, -a0], [-a1, a0, 0]]
            sw = s * wv
            C[0, 0] = (R01 * a2 - R02 * a1) * sw
            C[0, 1] = (-R00 * a2 + R02 * a0) * sw
            C[0, 2] = (R00 * a1 - R01 * a0) * sw
            C[1, 0] = (R11 * a2 - R12 * a1) * sw
            C[1, 1] = (-R10 * a2 + R12 * a0) * sw
            C[1, 2] = (R10 * a1 - R11 * a0) * sw
            C[2, 0] = (R21 * a2 - R22 * a1) * sw
            C[2, 1] = (-R20 * a2 + R22 * a0) * sw
            C[2, 2] = (R20 * a1 - R21 * a0) * sw  # = w C (weighted)
            aa = a0 * a0 + a1 * a1 + a2 * a2
            ws2 = wv * s * s
            av = (a0, a1, a2)
            vr = (v0, v1, v2)
            for i in range(3):
                for j in range(3):
                    c2 = -av[i] * av[j]
                    if i == j:
                        c2 += aa
                    D[_TH + i, _TH + j] += c2 * ws2
                    D[_TH + i, _V + j] -= C[j, i]
                    D[_V + j, _TH + i] -= C[j, i]
                    O[_V + i, _TH + j] += C[i, j]
                D[_V + i, _V + i] += wv
                Dn[_V + i, _V + i] += wv
                O[_V + i, _V + i] -= wv
                s0 = 0.0
                for k in range(3):
                    s0 += C[k, i] * vr[k]
                g[t, _TH + i] += s0
                g[t, _V + i] -= wv * vr[i]
                g[t + 1, _V + i] += wv * vr[i]
            # --- bias random walk
            wb = w_bg_walk[t]
            for i in range(3):
                db = bg[t + 1, i] - bg[t, i]
                D[_BG + i, _BG + i] += wb
                Dn[_BG + i, _BG + i] += wb
                O[_BG + i, _BG + i] -= wb
                g[t, _BG + i] -= wb * db
                g[t + 1, _BG + i] += wb * db
        # --- write block t's band rows
        for p in range(9):
            row = 9 * t + p
            for d in range(KD + 1):
                r = p + d
                if r < 9:
                    band[row, d] = D[r, p]
                elif r < 18:
                    band[row, d] = O[r - 9, p]
                else:
                    band[row, d] = 0.0
        for i in range(9):
            for j in range(9):
                D[i, j] = Dn[i, j]
        if factor and info == 0:  # g[t] is complete; columns of t - 2 reach rows of t
            for i in range(9):
                b[9 * t + i] = -g[t, i]
            if t >= 2:
                info = _factor_columns(band, b, 9 * (t - 2), 9 * (t - 1), lrow)
    if factor and info == 0:
        info = _factor_columns(band, b, max(0, 9 * (T - 2)), 9 * T, lrow)
    c = 0.5 * cm + cv + 0.5 * cp + 0.5 * cb
    c += 0.5 * (bg[0, 0] ** 2 + bg[0, 1] ** 2 + bg[0, 2] ** 2) * bias_info
    return c, info


@njit(**_JIT)
def _factor_columns(ab, b, j0, j1, row):  # pragma: no cover - compiled
    """Columns ``j0 .. j1 - 1`` of the lower banded Cholesky factorisation of ``ab`` (in
    place, see :func:`cholesky_solve`), each with its step of the forward substitution
    ``L y = b`` (``b`` flat, in place). Column ``j`` reads and updates rows ``j .. j + KD``
    only. ``row`` is (KD + 1,) scratch. Returns 0, or the 1-based row where ``H`` is not
    positive definite."""
    n = ab.shape[0]
    for j in range(j0, j1):
        ajj = ab[j, 0]
        if not ajj > 0.0:
            return j + 1
        ajj = math.sqrt(ajj)
        ab[j, 0] = ajj
        inv = 1.0 / ajj
        x = b[j] * inv
        b[j] = x
        if j + KD < n:  # fixed width: the compiler unrolls and vectorises
            for d in range(1, KD + 1):
                row[d] = ab[j, d] * inv
                ab[j, d] = row[d]
                b[j + d] -= row[d] * x
            for i in range(1, KD + 1):
                lij = row[i]
                for k in range(i, KD + 1):
                    ab[j + i, k - i] -= row[k] * lij
        else:
            kn = n - 1 - j
            for d in range(1, kn + 1):
                ab[j, d] *= inv
                b[j + d] -= ab[j, d] * x
            for i in range(1, kn + 1):
                lij = ab[j, i]
                for k in range(i, kn + 1):
                    ab[j + i, k - i] -= ab[j, k] * lij
    return 0


@njit(**_JIT)
def back_substitute(ab, b):  # pragma: no cover - compiled
    """``L^T x = y`` in place (``b`` flat holds y, then x); ``ab`` holds the factor."""
    n = ab.shape[0]
    for j in range(n - 1, -1, -1):  # the term of x[j + 1] last (shorter chain)
        kn = min(KD, n - 1 - j)
        s = b[j]
        for d in range(2, kn + 1):
            s -= ab[j, d] * b[j + d]
        if kn >= 1:
            s -= ab[j, 1] * b[j + 1]
        b[j] = s / ab[j, 0]


@njit(**_JIT)
def cholesky_solve(ab, b):  # pragma: no cover - compiled
    """Solve ``H x = b`` in place (``b`` flat (n,)) by a lower banded Cholesky factorisation
    of ``ab`` ((n, KD + 1), C order, ``ab[j, d] = H[j + d, j]``; overwritten by the factor),
    the forward substitution fused into the factorisation (one pass over the band less).
    Returns 0, or the 1-based row where ``H`` is not positive definite."""
    info = _factor_columns(ab, b, 0, ab.shape[0], np.empty(KD + 1))
    if info == 0:
        back_substitute(ab, b)
    return info


def prior_terms(pb, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Absolute-orientation priors at ``q`` (numpy; few samples): per prior its 3 x 3
    information block and gradient on the orientation (body frame), and their robust cost.
    Returns ``(index (M,), H (M, 3, 3), g (M, 3), cost)``."""
    r_p = _qlog(_qmul(pb.prior_quat_inv, q[pb.prior_index]))
    z2 = np.sum(pb.prior_info * r_p**2, -1)
    info = pb.prior_info * _huber_weights(z2, pb.prior_k)[:, None]
    J = right_jacobian_inv(r_p)
    g = np.einsum("kmi,km->ki", J, info * r_p)
    H = np.einsum("kmi,km,kmj->kij", J, info, J)
    return pb.prior_index, H, g, float(np.sum(_huber_cost(z2, pb.prior_k)))


def add_priors(band: np.ndarray, g: np.ndarray, index: np.ndarray, H: np.ndarray,
               gp: np.ndarray) -> None:
    """Add the priors' blocks to the band (lower triangle of sample ``i``'s orientation block)
    and to the solver-order gradient."""
    np.add.at(g[:, _TH:_TH + 3], index, gp)
    for a in range(3):
        for b in range(a + 1):
            np.add.at(band[:, a - b], 9 * index + _TH + b, H[:, a, b])


def to_state_order(x: np.ndarray) -> np.ndarray:
    """(T, 9) solver order (v, theta, bg) -> state order (theta, v, bg)."""
    out = np.empty_like(x)
    out[:, ORDER] = x
    return out
