"""The smoother's Gauss-Newton system in LAPACK band storage: assembly and banded solve.

See :mod:`core.smoother` for the residuals and ``docs/estimation.md`` for the design.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dpbtrf, dpbtrs

from core.smoother_model import (
    _BG,
    _TH,
    _V,
    BLOCK,
    G0,
    SmootherParams,
    SmootherState,
    _huber_weights,
    _Problem,
    _qmat,
    _residuals,
    _sq,
)
from core.so3 import exp_inv_and_right_jacobian, jacobians_inv, right_jacobian_inv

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


def _compact_layout() -> tuple[dict[str, int], int, np.ndarray]:
    """Columns of the per-sample compact rows the assembly writes (contiguous, ``_NC`` wide)
    and the gather index turning a row into the sample's band row:
    ``panel[t].reshape(-1) = compact[t, _GATHER]`` (column 0 is zero: the structural zeros).

    3 x 3 segments hold either the H sub-block row-major (``"n"``) or its transpose (``"t"``,
    as the batched products produce them): ``bgth`` H[bg_t, th_t] (t), ``thth`` H[th_t+1, th_t]
    (t), ``thbg`` H[th_t+1, bg_t] (t), ``vth`` H[v_t+1, th_t] (n), ``thv`` H[th_t, v_t] (t),
    ``Dth`` / ``Dbg`` the diagonal blocks (n, lower triangle used); scalars ``dv``, ``Ovv``,
    ``Obb`` of H[v_t, v_t], H[v_t+1, v_t], H[bg_t+1, bg_t] (times I)."""
    blocks = [("bgth", "t", _PBG - _PTH, _PTH), ("thth", "t", BLOCK, _PTH),
              ("thbg", "t", BLOCK + _PTH - _PBG, _PBG), ("vth", "n", BLOCK + _PV - _PTH, _PTH),
              ("thv", "t", _PTH - _PV, _PV), ("Dth", "n", 0, _PTH), ("Dbg", "n", 0, _PBG)]
    scalars = [("dv", 0, _PV), ("Ovv", BLOCK, _PV), ("Obb", BLOCK, _PBG)]
    off: dict[str, int] = {}
    k = 1
    idx = np.zeros((BLOCK, KD + 1), dtype=np.intp)
    for name, orient, d0, p_col in blocks:
        off[name] = k
        for i in range(3):
            for j in range(3):
                if d0 == 0 and i < j:
                    continue  # upper triangle of a diagonal block: not stored
                idx[p_col + j, d0 + i - j] = k + (3 * j + i if orient == "t" else 3 * i + j)
        k += 9
    for name, d, p_col in scalars:
        off[name] = k
        idx[p_col:p_col + 3, d] = k
        k += 1
    return off, k, idx.reshape(-1)


_OFF, _NC, _GATHER = _compact_layout()


def _seg(compact: np.ndarray, name: str) -> np.ndarray:
    """(n, 3, 3) view of a 3 x 3 segment of the compact rows."""
    o = _OFF[name]
    return compact[:, o:o + 9].reshape(-1, 3, 3)


#: steps per chunk of the assembly (its temporaries stay in the CPU caches)
_CHUNK = 4096


def _assemble_steps(pb: _Problem, p: SmootherParams, res: dict[str, np.ndarray],
                    q: np.ndarray, a: int, b: int, sub: np.ndarray, Dth: np.ndarray,
                    Dbg: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Add the motion and velocity residuals of steps ``a..b-1`` (t -> t+1): their blocks off
    the diagonal go into ``sub`` (the compact rows of samples a..b-1), the diagonal ones
    into ``Dth`` / ``Dbg`` (T, 3, 3), the gradient into ``g``. Returns the velocity
    residuals' IRLS information (b - a,)."""
    sl = slice(a, b)
    # motion r = Log(E^T R_t^T R_{t+1}), E = Exp(tau (w - bg)): dr/dth_t = -Jl^-1(r) E^T,
    # dr/dbg_t = tau Jl^-1(r) Jr(phi), dr/dth_{t+1} = Jr^-1(r)
    r_m, phi = res["motion"][sl], res["phi"][sl]
    J1, jl_inv = jacobians_inv(r_m)
    e_inv, jr = exp_inv_and_right_jacobian(phi)
    J0 = np.matmul(jl_inv, e_inv)  # = -dr/dth_t
    Jb = np.matmul(jl_inv, jr)
    Jb *= pb.tau[sl, None, None]
    wm = pb.w_motion[sl, None, None]
    wJ0, wJb, wJ1 = J0 * wm, Jb * wm, J1 * wm
    # contiguous transposes: numpy's batched matmul takes a slow path (3-4x) on a swapaxes view
    J0T = np.ascontiguousarray(np.swapaxes(J0, 1, 2))
    JbT = np.ascontiguousarray(np.swapaxes(Jb, 1, 2))
    # blocks off the diagonal, through band views V = H[row, col]^T = J_col^T w J_row
    # (J_th_t = -J0)
    np.negative(np.matmul(J0T, wJb), out=_seg(sub, "bgth"))  # H[bg_t, th_t]^T
    np.negative(np.matmul(J0T, wJ1), out=_seg(sub, "thth"))  # H[th_t+1, th_t]^T
    np.matmul(JbT, wJ1, out=_seg(sub, "thbg"))  # H[th_t+1, bg_t]^T
    Dth[a:b] += np.matmul(J0T, wJ0)
    Dth[a + 1:b + 1] += np.matmul(jl_inv, wJ1)  # Jr^-1(r)^T = Jl^-1(r)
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
    np.copyto(_seg(sub, "vth"), wA)  # H[v_t+1, th_t] = w A
    np.negative(wA, out=_seg(sub, "thv"))  # H[th_t, v_t]^T = -w A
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
    sub-block of the chunk is computed at once (batched 3 x 3 products) into compact
    per-sample rows (:func:`_compact_layout`) that stay in the CPU caches, and one gather per
    chunk turns them into the chunk's band rows (each written once, in order). ``res`` are
    the residuals of ``st`` if already computed (the line search's); ``work`` an optional
    (T, 9, KD + 1) array to hold the band (overwritten; reusing one saves a fresh
    0.9 KB-per-sample allocation)."""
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
        """Diagonal blocks and scalar couplings of samples a..b-1 (complete by now), then
        the compact rows gathered into the band rows."""
        n = b - a
        _seg(sub, "Dth")[:] = Dth[a:b]
        _seg(sub, "Dbg")[:] = Dbg[a:b]
        dv = sub[:, _OFF["dv"]]
        np.add(pb.w_vprior[a:b], w_v[a:b], out=dv)  # H[v_t, v_t] = dv I
        dv[1:] += w_v[a:b - 1]
        if a > 0:
            dv[0] += w_v[a - 1]
        np.negative(w_v[a:b], out=sub[:, _OFF["Ovv"]])  # H[v_t+1, v_t] = -w I
        np.negative(w_b[a:b], out=sub[:, _OFF["Obb"]])  # H[bg_t+1, bg_t]
        np.take(sub, _GATHER, axis=1, out=panel[a:b].reshape(n, BLOCK * (KD + 1)),
                mode="clip")

    # compact rows of a chunk (column 0 stays zero: the band's structural zeros)
    scratch = np.zeros((min(_CHUNK, T), _NC))
    for a in range(0, T - 1, _CHUNK):
        b = min(a + _CHUNK, T - 1)
        sub = scratch[: b - a]
        w_v[a:b] = _assemble_steps(pb, p, res, st.quat, a, b, sub, Dth, Dbg, g)
        finish_rows(sub, a, b)
    sub = scratch[:1]
    sub.fill(0.0)  # the last sample has no step: no blocks off the diagonal
    finish_rows(sub, T - 1, T)

    # gradient of the priors and the bias walk
    g[:, _V] += pb.w_vprior[:, None] * st.velocity
    wr_b = pb.w_bg_walk[:, None] * res["bg_walk"]
    g[:-1, _BG] -= wr_b
    g[1:, _BG] += wr_b
    g[0, _BG] += st.gyro_bias[0] / p.gyro_bias_std**2
    # (T 9, KD + 1) C order is the (KD + 1, 9 T) Fortran-ordered band LAPACK reads
    return NormalEquations(band=panel.reshape(T * BLOCK, KD + 1).T, grad=g)

