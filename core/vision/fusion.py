"""Rotation averaging over the camera frames, then back onto every IMU sample.

**Frame graph** (:func:`fuse_frame_rotations`): one node per frame, the body -> world rotation
``R_n`` at the frame's IMU time ``t_n + time_offset``. Factors (residuals whitened by their
standard deviations; right perturbation ``R_n <- R_n Exp(d_n)``, body frame):

* IMU between consecutive nodes: ``r = Log((M Exp(-tau b))^T R_n^T R_{n+1})`` with ``M`` the
  IMU-only estimate's relative rotation over the gap ``tau`` (the gyro integrates well
  locally) and ``b`` a gyro-bias correction (rad/s, body frame, piecewise linear in time
  with knots every ``bias_knot_s``, prior ``bias_prior``, random walk ``bias_walk``):
  without it the IMU-only estimate's heading drift leaks into the fused rotations wherever
  vision is weak; std ``sqrt(imu_rw^2 tau + (imu_bias_std tau)^2)`` per axis;
* vision pairs: the same form with ``M = R_bc R_ij^T R_bc^T`` (the camera pair rotation
  expressed in the body frame), std ``sqrt(2 (residual / sqrt(inliers))^2 + floor^2)``, and a
  Cauchy robust loss (IRLS weights, scale ``cauchy_k`` standard deviations), so a wrong pair
  (repetitive texture, a bad loop closure) loses its weight;
* tilt prior per node: ``r = R_n^T e3 - g_n`` with ``g_n`` the IMU-only estimate's up
  direction in the body (roll and pitch are observable from gravity and good there; yaw is
  not), std ``tilt_std``;
* gauge: the heading of the first node stays the IMU's (std 1e-4 rad on ``R_0^T e3 . d_0``).

Gauss-Newton on SO(3)^K: the normal equations (3K unknowns; loop closures make them
non-banded) are assembled as a sparse matrix and solved by sparse LU
(:func:`scipy.sparse.linalg.spsolve`; K = 600 -> 1800 unknowns, a few ms per iteration).

**Back to the samples** (:func:`correct_samples`, :func:`sample_priors`): the frame rotations
become unary orientation priors of the banded IMU smoother (``core.smoother.OrientationPriors``)
at the IMU samples nearest each frame time, the target carried from the frame time to the
sample time with the IMU-only estimate's (gyro) relative rotation; where the smoother has no
priors the per-frame world-frame correction ``R_n R_imu,n^T`` is interpolated (slerp) between
frame times and applied to every sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from core import quaternion as quat

from .relative import PairRotation

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class FusionParams:
    """Frame-graph noise model and solver settings.

    Attributes:
        imu_rw: gyro angle random walk of the IMU factors, rad/sqrt(s). Default 0.003.
        imu_bias_std: residual gyro-bias uncertainty of the IMU factors (beyond the
            estimated correction), rad/s. Default 0.001.
        bias_knot_s: the gyro-bias correction of the IMU-only estimate is estimated as a
            piecewise-linear function of time with knots this far apart, seconds. Default 2.
        bias_prior: prior std of the bias correction, rad/s. Default 0.02 (the IMU-only
            heading has no reference, so its yaw-rate bias can be off by ~1 deg/s).
        bias_walk: random walk of the bias correction between knots, rad/s/sqrt(s).
            Default 0.003.
        vision_floor_deg: smallest standard deviation of a vision pair, degrees. Default 0.01.
        tilt_std_deg: std of the per-frame tilt prior, degrees. Default 0.5.
        cauchy_k: Cauchy scale of the vision factors, in standard deviations. Default 3.
        iterations: Gauss-Newton iterations at most. Default 8.
        tol_deg: stop when the largest update is below this, degrees. Default 1e-4.
    """

    imu_rw: float = 0.003
    imu_bias_std: float = 0.001
    bias_knot_s: float = 2.0
    bias_prior: float = 0.02
    bias_walk: float = 0.003
    vision_floor_deg: float = 0.01
    tilt_std_deg: float = 0.5
    cauchy_k: float = 3.0
    iterations: int = 8
    tol_deg: float = 1e-4


@dataclass(frozen=True)
class FusionResult:
    """Fused frame rotations.

    Attributes:
        R: (K, 3, 3) body -> world per frame node.
        pair_residual_deg: (P,) angle of each vision factor's residual at the solution.
        pair_weight: (P,) final robust weight of each vision factor (0..1).
        iterations: Gauss-Newton iterations done.
        bias_knots_t: (S,) knot times of the gyro-bias correction, seconds.
        bias: (S, 3) the estimated correction at the knots, rad/s, body frame (subtracted
            from the IMU-only estimate's rates).
    """

    R: np.ndarray
    pair_residual_deg: np.ndarray
    pair_weight: np.ndarray
    iterations: int
    bias_knots_t: np.ndarray | None = None
    bias: np.ndarray | None = None


def _hat(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _log(R: np.ndarray) -> np.ndarray:
    return quat.to_rotvec(quat.from_matrix(R))


def _exp(v: np.ndarray) -> np.ndarray:
    return quat.to_matrix(quat.from_rotvec(v))


class _Normal:
    """Sparse Gauss-Newton normal equations assembled from 3x3 blocks."""

    def __init__(self, K: int) -> None:
        self.K = K
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.g = np.zeros((K, 3))

    def block(self, bi: np.ndarray, bj: np.ndarray, B: np.ndarray) -> None:
        r = (3 * bi)[:, None, None] + np.arange(3)[None, :, None]
        c = (3 * bj)[:, None, None] + np.arange(3)[None, None, :]
        self.rows.append(np.broadcast_to(r, B.shape).ravel())
        self.cols.append(np.broadcast_to(c, B.shape).ravel())
        self.vals.append(B.ravel())

    def factor(self, terms: list[tuple[np.ndarray, np.ndarray]], r: np.ndarray,
               w: np.ndarray) -> None:
        """Residual ``r`` (F, 3) with information ``w`` (F,) and Jacobian blocks ``terms``:
        ``(block index (F,), J (F, 3, 3))`` per unknown it touches."""
        wc = w[:, None, None]
        wr = w[:, None] * r
        for a, (ia, Ja) in enumerate(terms):
            JaT = np.swapaxes(Ja, 1, 2)
            np.add.at(self.g, ia, np.einsum("fij,fj->fi", JaT, wr))
            for b, (ib, Jb) in enumerate(terms):
                if b < a:
                    continue
                B = JaT @ (wc * Jb)
                self.block(ia, ib, B)
                if b != a:
                    self.block(ib, ia, np.swapaxes(B, 1, 2))

    def binary(self, i: np.ndarray, j: np.ndarray, Ji: np.ndarray, Jj: np.ndarray,
               r: np.ndarray, w: np.ndarray) -> None:
        """Residual ``r`` (F, 3) with Jacobians ``Ji``, ``Jj`` (F, 3, 3), information ``w``."""
        self.factor([(i, Ji), (j, Jj)], r, w)

    def unary(self, i: np.ndarray, J: np.ndarray, r: np.ndarray, w: np.ndarray) -> None:
        JT = np.swapaxes(J, 1, 2)
        self.block(i, i, JT @ (w[:, None, None] * J))
        np.add.at(self.g, i, np.einsum("fji,fj->fi", J, w[:, None] * r))

    def solve(self) -> np.ndarray:
        """The Gauss-Newton step ``(K, 3)`` (all blocks)."""
        n = 3 * self.K
        H = sp.coo_matrix((np.concatenate(self.vals),
                           (np.concatenate(self.rows), np.concatenate(self.cols))),
                          shape=(n, n)).tocsc()
        return spsolve(H, -self.g.ravel()).reshape(self.K, 3)


def _between(R: np.ndarray, i: np.ndarray, j: np.ndarray, M: np.ndarray):
    """Residual ``Log(M^T R_i^T R_j)`` and its Jacobians (right perturbations)."""
    Ri, Rj = R[i], R[j]
    E = np.swapaxes(M, 1, 2) @ np.swapaxes(Ri, 1, 2) @ Rj
    r = _log(E)
    Jinv = np.eye(3) + 0.5 * _hat(r)  # inverse right Jacobian to first order
    Jj = Jinv
    Ji = -Jinv @ (np.swapaxes(Rj, 1, 2) @ Ri)
    return r, Ji, Jj


def fuse_frame_rotations(R_init: np.ndarray, node_ts: np.ndarray, R_imu: np.ndarray,
                         pairs: list[PairRotation], node_of_frame: np.ndarray,
                         R_body_cam: np.ndarray, params: FusionParams | None = None,
                         imu_scale: np.ndarray | None = None) -> FusionResult:
    """Rotation averaging of the frame graph (see the module docstring).

    Args:
        R_init: (K, 3, 3) initial body -> world rotation per node.
        node_ts: (K,) node times (IMU clock), seconds, increasing.
        R_imu: (K, 3, 3) the IMU-only estimate at the node times (relative rotations, tilt
            and the heading gauge come from it).
        pairs: vision pair rotations (frame indices).
        node_of_frame: (F,) node index of each frame (-1: no node).
        R_body_cam: (3, 3) camera -> body rotation.
        params: :class:`FusionParams`.
        imu_scale: (K-1,) factor on the information of each IMU factor (e.g. small where
            the gyro saturated inside the gap), default 1.
    """
    p = params or FusionParams()
    K = R_init.shape[0]
    R = np.array(R_init, dtype=np.float64, copy=True)
    # IMU factors between consecutive nodes
    ii = np.arange(K - 1)
    jj = ii + 1
    M_imu = np.swapaxes(R_imu[ii], 1, 2) @ R_imu[jj]
    tau = np.maximum(np.diff(node_ts), 1e-4)
    w_imu = 1.0 / (p.imu_rw**2 * tau + (p.imu_bias_std * tau) ** 2)
    if imu_scale is not None:
        w_imu = w_imu * np.asarray(imu_scale, dtype=np.float64)
    # gyro-bias correction: piecewise linear in time, knots every bias_knot_s (blocks K..K+S-1)
    span = float(node_ts[-1] - node_ts[0]) if K > 1 else 0.0
    S = max(2, int(np.ceil(span / p.bias_knot_s)) + 1)
    knots = node_ts[0] + np.arange(S) * p.bias_knot_s
    tm = 0.5 * (node_ts[ii] + node_ts[jj]) if K > 1 else np.zeros(0)
    seg = np.clip(np.floor((tm - node_ts[0]) / p.bias_knot_s).astype(np.int64), 0, S - 2)
    u = np.clip((tm - knots[seg]) / p.bias_knot_s, 0.0, 1.0)
    bias = np.zeros((S, 3))
    eye = np.eye(3)
    Jb0 = (tau * (1.0 - u))[:, None, None] * eye
    Jb1 = (tau * u)[:, None, None] * eye
    w_walk = 1.0 / (p.bias_walk**2 * p.bias_knot_s)
    # vision factors
    pr = [x for x in pairs if node_of_frame[x.i] >= 0 and node_of_frame[x.j] >= 0]
    vi = np.array([node_of_frame[x.i] for x in pr], dtype=np.int64)
    vj = np.array([node_of_frame[x.j] for x in pr], dtype=np.int64)
    if pr:
        Rij = np.stack([x.R for x in pr])
        M_vis = R_body_cam @ np.swapaxes(Rij, 1, 2) @ R_body_cam.T
        res = np.radians([x.residual_deg for x in pr])
        n_in = np.array([x.inliers for x in pr], dtype=np.float64)
        sig = np.sqrt(2.0 * res**2 / n_in + np.radians(p.vision_floor_deg) ** 2)
        w_vis0 = 1.0 / sig**2
    else:
        M_vis = np.zeros((0, 3, 3))
        w_vis0 = np.zeros(0)
    g_up = np.einsum("kji,j->ki", R_imu, _E3)  # R_imu^T e3
    w_tilt = np.full(K, 1.0 / np.radians(p.tilt_std_deg) ** 2)
    u0 = R_imu[0].T @ _E3
    w_vis = w_vis0.copy()
    robust = np.ones(w_vis0.shape[0])
    it = 0
    while it < p.iterations:
        it += 1
        ne = _Normal(K + S)
        if K > 1:
            b_mid = (1.0 - u)[:, None] * bias[seg] + u[:, None] * bias[seg + 1]
            M_corr = M_imu @ _exp(-tau[:, None] * b_mid)  # rates minus the bias correction
            r, Ji, Jj = _between(R, ii, jj, M_corr)
            ne.factor([(ii, Ji), (jj, Jj), (K + seg, Jb0), (K + seg + 1, Jb1)], r, w_imu)
        # bias correction: prior and random walk between knots
        kb = K + np.arange(S)
        ne.unary(kb, np.broadcast_to(eye, (S, 3, 3)), bias, np.full(S, 1.0 / p.bias_prior**2))
        ne.binary(kb[:-1], kb[1:], np.broadcast_to(-eye, (S - 1, 3, 3)),
                  np.broadcast_to(eye, (S - 1, 3, 3)), bias[1:] - bias[:-1],
                  np.full(S - 1, w_walk))
        if vi.size:
            r, Ji, Jj = _between(R, vi, vj, M_vis)
            z2 = w_vis0 * np.sum(r * r, -1)
            robust = 1.0 / (1.0 + z2 / p.cauchy_k**2)
            w_vis = w_vis0 * robust
            ne.binary(vi, vj, Ji, Jj, r, w_vis)
        up = np.einsum("kji,j->ki", R, _E3)
        ne.unary(np.arange(K), _hat(up), up - g_up, w_tilt)
        # heading gauge on node 0 (rank-1: only the rotation about the vertical)
        ne.block(np.array([0]), np.array([0]), (np.outer(u0, u0) / 1e-8)[None])
        dx = ne.solve()
        if not np.all(np.isfinite(dx)):
            break
        d = dx[:K]
        bias = bias + dx[K:]
        R = R @ _exp(d)
        if np.degrees(np.abs(d).max()) < p.tol_deg:
            break
    if vi.size:
        r, _, _ = _between(R, vi, vj, M_vis)
        resid = np.degrees(np.linalg.norm(r, axis=1))
    else:
        resid = np.zeros(0)
    return FusionResult(R=R, pair_residual_deg=resid, pair_weight=robust, iterations=it,
                        bias_knots_t=knots, bias=bias)


def _heading_only(C: np.ndarray) -> np.ndarray:
    """The rotation about world z closest to each rotation matrix ``C`` (..., 3, 3), as
    quaternions (..., 4)."""
    psi = np.arctan2(C[..., 1, 0] - C[..., 0, 1], C[..., 0, 0] + C[..., 1, 1])
    z = np.zeros_like(psi)
    return np.stack([np.cos(psi / 2), z, z, np.sin(psi / 2)], -1)


def correct_samples(imu_ts: np.ndarray, imu_quat: np.ndarray, node_ts: np.ndarray,
                    R_imu_nodes: np.ndarray, R_nodes: np.ndarray) -> np.ndarray:
    """Apply the per-node world-frame corrections ``C_n = R_n R_imu,n^T`` to every IMU sample:
    ``q(t) = C(t) q_imu(t)`` with ``C`` slerped between node times. Before the first and
    after the last node only the heading part of the nearest correction is applied (the
    IMU-only tilt is good there, e.g. over the static start; the heading drift is what the
    camera corrects). Returns (N, 4) wxyz body -> world."""
    Cm = R_nodes @ np.swapaxes(R_imu_nodes, 1, 2)
    C = quat.from_matrix(Cm)
    # keep a continuous sign for slerp
    for k in range(1, C.shape[0]):
        if np.dot(C[k], C[k - 1]) < 0:
            C[k] = -C[k]
    t = np.asarray(imu_ts, dtype=np.float64)
    tc = np.clip(t, node_ts[0], node_ts[-1])
    if node_ts.shape[0] == 1:
        Ct = np.repeat(C, t.shape[0], axis=0)
    else:
        Ct = quat.slerp(node_ts, C, tc)
    before, after = t < node_ts[0], t > node_ts[-1]
    Ct[before] = _heading_only(Cm[0])
    Ct[after] = _heading_only(Cm[-1])
    return quat.normalize(quat.multiply(Ct, imu_quat))


def sample_priors(imu_ts: np.ndarray, imu_quat: np.ndarray, node_ts: np.ndarray,
                  R_nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unary orientation targets at the IMU samples nearest each node time: ``(index (K,),
    quat (K, 4))``, each target carried from the node time to the sample time with the IMU
    estimate's relative rotation ``q_imu(t_n)^-1 q_imu(t_s)``."""
    imu_ts = np.asarray(imu_ts, dtype=np.float64)
    idx = np.clip(np.searchsorted(imu_ts, node_ts), 1, imu_ts.shape[0] - 1)
    left = np.abs(node_ts - imu_ts[idx - 1]) <= np.abs(imu_ts[idx] - node_ts)
    idx = np.where(left, idx - 1, idx)
    q_node_imu = quat.slerp(imu_ts, imu_quat, node_ts)
    rel = quat.multiply(quat.conjugate(q_node_imu), imu_quat[idx])
    target = quat.normalize(quat.multiply(quat.from_matrix(R_nodes), rel))
    return idx.astype(np.int64), target
