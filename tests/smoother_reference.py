"""The smoother's Gauss-Newton path as it was before the banded rewrite (issue 12), kept as a
test reference: per-term block assembly (D, O, g), LAPACK banded Cholesky of the dense 9 x 9
block-tridiagonal matrix (bandwidth 17) and the same step-halving loop. The problem data
(``core.smoother_model._build_problem``) is shared; everything downstream of it is the old code.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_solve_banded, cholesky_banded

from core import quaternion as quat
from core.smoother_model import (
    BLOCK,
    G0,
    OrientationPriors,
    SmootherParams,
    SmootherState,
    _build_problem,
    _huber_cost,
    _huber_weights,
)

_TH, _V, _BG = slice(0, 3), slice(3, 6), slice(6, 9)
_E3 = np.array([0.0, 0.0, 1.0])


def _hat(v):
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _jr(phi):
    th2 = np.sum(phi * phi, -1)
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    th2s = np.where(small, 1.0, th2)
    a = np.where(small, 0.5 - th2 / 24.0, (1 - np.cos(th)) / th2s)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (th - np.sin(th)) / (th2s * th))
    K = _hat(phi)
    return np.eye(3) - a[..., None, None] * K + b[..., None, None] * (K @ K)


def _jr_inv(phi):
    th2 = np.sum(phi * phi, -1)
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0,
                 1.0 / np.where(small, 1.0, th2)
                 - (1 + np.cos(th)) / (2 * th * np.where(small, 1.0, np.sin(th))))
    K = _hat(phi)
    return np.eye(3) + 0.5 * K + c[..., None, None] * (K @ K)


def residuals(pb, st):
    q = st.quat
    phi = pb.tau[:, None] * (pb.gyro - st.gyro_bias[:-1])
    rel = quat.multiply(quat.conjugate(q[:-1]), q[1:])
    r_m = quat.to_rotvec(quat.multiply(quat.conjugate(quat.from_rotvec(phi)), rel))
    a_world = quat.rotate(q[:-1], pb.acc)
    r_v = st.velocity[1:] - st.velocity[:-1] - pb.tau[:, None] * G0 * (a_world - _E3)
    return {"motion": r_m, "phi": phi, "vel": r_v,
            "bg_walk": st.gyro_bias[1:] - st.gyro_bias[:-1],
            "prior": quat.to_rotvec(quat.multiply(pb.prior_quat_inv, q[pb.prior_index]))}


def cost(pb, st, p) -> float:
    r = residuals(pb, st)
    c = 0.5 * np.sum(pb.w_motion * np.sum(r["motion"] ** 2, -1))
    c += np.sum(_huber_cost(pb.w_vel * np.sum(r["vel"] ** 2, -1), p.huber_k))
    c += 0.5 * np.sum(pb.w_vprior * np.sum(st.velocity**2, -1))
    c += 0.5 * np.sum(pb.w_bg_walk * np.sum(r["bg_walk"] ** 2, -1))
    c += 0.5 * np.sum(st.gyro_bias[0] ** 2) / p.gyro_bias_std**2
    c += np.sum(_huber_cost(np.sum(pb.prior_info * r["prior"] ** 2, -1), pb.prior_k))
    return float(c)


def normal_equations(pb, st, p):
    """Diagonal blocks D (T, 9, 9), sub-diagonal blocks O (T-1, 9, 9), gradient g (T, 9)."""
    T = st.quat.shape[0]
    n = BLOCK
    D, O, g = np.zeros((T, n, n)), np.zeros((T - 1, n, n)), np.zeros((T, n))
    res = residuals(pb, st)

    def pair(terms, r, w):
        wc = w[:, None, None]
        for side1, s1, J1 in terms:
            g_blk = g[:-1] if side1 == 0 else g[1:]
            if np.isscalar(J1):
                g_blk[:, s1] += (J1 * w)[:, None] * r
            else:
                g_blk[:, s1] += np.einsum("kmi,km->ki", J1, w[:, None] * r)
            for side2, s2, J2 in terms:
                if side1 < side2:
                    continue
                target = (D[:-1] if side1 == 0 else D[1:]) if side1 == side2 else O
                if np.isscalar(J1) and np.isscalar(J2):
                    idx1, idx2 = np.arange(s1.start, s1.stop), np.arange(s2.start, s2.stop)
                    target[:, idx1, idx2] += (J1 * J2) * w[:, None]
                elif np.isscalar(J1):
                    target[:, s1, s2] += (J1 * wc) * J2
                elif np.isscalar(J2):
                    target[:, s1, s2] += (J2 * wc) * np.swapaxes(J1, 1, 2)
                else:
                    target[:, s1, s2] += np.swapaxes(J1, 1, 2) @ (wc * J2)

    r_m = res["motion"]
    Jinv = _jr_inv(r_m)
    Rr_T = np.swapaxes(quat.to_matrix(quat.from_rotvec(r_m)), -1, -2)
    E_T = np.swapaxes(quat.to_matrix(quat.from_rotvec(res["phi"])), -1, -2)
    JR = Jinv @ Rr_T
    pair([(0, _TH, -(JR @ E_T)), (0, _BG, (JR @ _jr(res["phi"])) * pb.tau[:, None, None]),
          (1, _TH, Jinv)], r_m, pb.w_motion)
    r_v = res["vel"]
    w_v = pb.w_vel * _huber_weights(pb.w_vel * np.sum(r_v**2, -1), p.huber_k)
    R = quat.to_matrix(st.quat[:-1])
    pair([(0, _TH, (pb.tau * G0)[:, None, None] * (R @ _hat(pb.acc))), (0, _V, -1.0),
          (1, _V, 1.0)], r_v, w_v)
    pair([(0, _BG, -1.0), (1, _BG, 1.0)], res["bg_walk"], pb.w_bg_walk)
    idx = np.arange(3, 6)
    D[:, idx, idx] += pb.w_vprior[:, None]
    g[:, _V] += pb.w_vprior[:, None] * st.velocity
    idx = np.arange(6, 9)
    D[0, idx, idx] += 1.0 / p.gyro_bias_std**2
    g[0, _BG] += st.gyro_bias[0] / p.gyro_bias_std**2
    if pb.use_gauge:
        u = pb.yaw_axis0
        D[0, _TH, _TH] += np.outer(u, u) / p.yaw_prior_std**2
    if pb.prior_index.size:
        r_p = res["prior"]
        info = pb.prior_info * _huber_weights(np.sum(pb.prior_info * r_p**2, -1),
                                              pb.prior_k)[:, None]
        J = _jr_inv(r_p)
        np.add.at(g[:, _TH], pb.prior_index, np.einsum("kmi,km->ki", J, info * r_p))
        np.add.at(D, (pb.prior_index, slice(0, 3), slice(0, 3)),
                  np.einsum("kmi,km,kmj->kij", J, info, J))
    return D, O, g


def to_banded(D, O):
    """LAPACK lower banded storage (2 n, T n) of the block-tridiagonal matrix."""
    T, n, _ = D.shape
    panel = np.zeros((T, 2 * n, n))
    panel[:, :n] = D
    panel[:-1, n:] = O
    ab = np.zeros((2 * n, T, n))
    for d in range(2 * n):
        diag = np.diagonal(panel, offset=-d, axis1=1, axis2=2)
        ab[d, :, : diag.shape[1]] = diag
    return ab.reshape(2 * n, T * n)


def dense(D, O):
    """The block-tridiagonal matrix as a dense (T n, T n) array."""
    T, n, _ = D.shape
    H = np.zeros((T * n, T * n))
    for t in range(T):
        H[t * n:(t + 1) * n, t * n:(t + 1) * n] = D[t]
    for t in range(T - 1):
        H[(t + 1) * n:(t + 2) * n, t * n:(t + 1) * n] = O[t]
        H[t * n:(t + 1) * n, (t + 1) * n:(t + 2) * n] = O[t].T
    return H


def solve_block_tridiagonal(D, O, g):
    T, n, _ = D.shape
    factor = cholesky_banded(to_banded(D, O), lower=True, check_finite=False)
    return cho_solve_banded((factor, True), g.reshape(-1), check_finite=False).reshape(T, n)


def retract(st, dx, step):
    dq = quat.from_rotvec(step * dx[:, _TH])
    return SmootherState(quat=quat.normalize(quat.multiply(st.quat, dq)),
                         velocity=st.velocity + step * dx[:, _V],
                         gyro_bias=st.gyro_bias + step * dx[:, _BG])


def reference_smooth(samples, q0, params: SmootherParams | None = None,
                     priors: OrientationPriors | None = None) -> np.ndarray:
    """The old Gauss-Newton loop to convergence; returns the (T, 4) trajectory."""
    from core.integration import integrate

    p = params or SmootherParams()
    q0 = quat.normalize(np.asarray(q0, dtype=np.float64))
    pb = _build_problem(samples, q0, p, priors)
    T = len(samples)
    st = SmootherState(np.asarray(integrate(samples, q0), dtype=np.float64), np.zeros((T, 3)),
                       np.zeros((T, 3)))
    c0 = cost(pb, st, p)
    for _ in range(p.max_iterations):
        D, O, g = normal_equations(pb, st, p)
        dx = solve_block_tridiagonal(D, O, -g)
        step = 1.0
        for _ in range(8):
            trial = retract(st, dx, step)
            c = cost(pb, trial, p)
            if np.isfinite(c) and c <= c0:
                break
            step *= 0.5
        else:
            break
        st = trial
        done = (c0 - c) <= p.tol * max(c0, 1e-300)
        c0 = c
        if done:
            break
    return st.quat
