"""Camera-IMU time offset and camera-to-body rotation from short-span pair rotations.

Over a short span the gyro integrates well, so the IMU's relative rotation between the
(shifted) times of two frames is accurate even where its heading has drifted. With
``R_ij`` the camera pair rotation (``b_j = R_ij b_i``), ``R_bc`` the camera -> body rotation
and ``R_b(t)`` the IMU orientation (body -> world):

    R_b(t_i + dt)^T R_b(t_j + dt) = R_bc R_ij^T R_bc^T
    =>  R_bc v_cam = v_imu(dt),   v_cam = Log(R_ij^T),   v_imu(dt) = Log(R_b(t_i+dt)^T R_b(t_j+dt))

(``dt`` = ``time_offset``, IMU clock minus camera clock: a frame stamped ``t`` was taken at
IMU time ``t + dt``). A wrong ``dt`` changes ``v_imu`` by about ``(w(t_j) - w(t_i)) dt``
(the angular acceleration over the span), which is what the search sees (Karpenko et al.
2011). The cost ``sum_p rho(|R_bc v_cam,p - v_imu,p(dt)|^2)`` (truncated quadratic at
``trim_k`` robust standard deviations) is minimised by a coarse grid over
``[-max_offset, +max_offset]``, then a fine grid with a parabola through the three best
points, alternated with ``R_bc`` by weighted Kabsch (hand-eye rotation on rotation vectors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat

from .relative import PairRotation, kabsch


@dataclass(frozen=True)
class CalibParams:
    """Time-offset and camera-rotation search settings.

    Attributes:
        max_offset_s: search half-range of the time offset, seconds. Default 0.25.
        coarse_step_s: coarse grid step, seconds. Default 0.004.
        fine_step_s: fine grid step, seconds. Default 0.0005.
        max_span_s: only pairs at most this far apart in time are used. Default 0.6.
        trim_k: residuals beyond this many robust standard deviations are truncated.
            Default 3.
        iterations: alternations of offset and rotation. Default 3.
        coarse_pairs: pairs (evenly spread) used on the coarse grid. Default 400.
        estimate_rotation: estimate ``R_body_cam`` (else keep the nominal identity).
            Default True.
        max_rotation_deg: a camera rotation estimate larger than this is rejected (nominal
            kept; the convention says the misalignment is small). Default 10.
    """

    max_offset_s: float = 0.25
    coarse_step_s: float = 0.004
    fine_step_s: float = 0.0005
    max_span_s: float = 0.6
    trim_k: float = 3.0
    iterations: int = 3
    coarse_pairs: int = 400
    estimate_rotation: bool = True
    max_rotation_deg: float = 10.0


@dataclass(frozen=True)
class CalibResult:
    """Estimated camera timing and mounting.

    Attributes:
        time_offset_s: IMU clock minus camera clock, seconds.
        R_body_cam: (3, 3) camera-frame rays -> body frame.
        pairs_used: pairs in the estimate.
        residual_deg: RMS of the kept residuals at the optimum, degrees.
        offset_std_s: standard deviation of the offset from the cost curvature, seconds
            (inf when the curve is flat: no angular acceleration to see the offset by).
        note: '' or why a part was not estimated.
    """

    time_offset_s: float
    R_body_cam: np.ndarray
    pairs_used: int
    residual_deg: float
    offset_std_s: float
    note: str = ""

    @property
    def camera_rotation_deg(self) -> float:
        """Angle of ``R_body_cam``, degrees."""
        return float(np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(self.R_body_cam)))))


def _imu_rotvecs(imu_ts: np.ndarray, imu_quat: np.ndarray, ti: np.ndarray, tj: np.ndarray,
                 offsets: np.ndarray) -> np.ndarray:
    """``Log(R_b(ti+d)^T R_b(tj+d))`` for every offset ``d``: (D, P, 3), NaN outside."""
    D, P = offsets.shape[0], ti.shape[0]
    tq = np.concatenate([(ti[None] + offsets[:, None]).ravel(),
                         (tj[None] + offsets[:, None]).ravel()])
    q = quat.slerp(imu_ts, imu_quat, tq)
    qi, qj = q[: D * P], q[D * P:]
    v = quat.to_rotvec(quat.multiply(quat.conjugate(qi), qj))
    return v.reshape(D, P, 3)


def _cost(r2: np.ndarray, c2: float) -> np.ndarray:
    """Truncated quadratic summed over the last axis, NaN residuals count as truncated."""
    r2 = np.where(np.isfinite(r2), r2, c2)
    return np.minimum(r2, c2).sum(axis=-1)


def estimate_calibration(pairs: list[PairRotation], cam_ts: np.ndarray, imu_ts: np.ndarray,
                         imu_quat: np.ndarray, params: CalibParams | None = None,
                         R_init: np.ndarray | None = None) -> CalibResult:
    """Time offset and ``R_body_cam`` from short-span camera pair rotations (see module doc).

    Args:
        pairs: measured pair rotations (only those at most ``max_span_s`` apart are used).
        cam_ts: (K,) frame time stamps, camera clock, seconds.
        imu_ts: (N,) IMU time stamps, seconds; ``imu_quat`` (N, 4) wxyz body -> world (the
            IMU-only estimate; only its short-span relative rotations matter).
        params: :class:`CalibParams`.
        R_init: (3, 3) initial camera -> body rotation (default identity).
    """
    p = params or CalibParams()
    cam_ts = np.asarray(cam_ts, dtype=np.float64)
    R_bc = np.eye(3) if R_init is None else np.asarray(R_init, dtype=np.float64)
    sel = [pr for pr in pairs if abs(cam_ts[pr.j] - cam_ts[pr.i]) <= p.max_span_s]
    if len(sel) < 10:
        return CalibResult(0.0, R_bc, len(sel), math.nan, math.inf,
                           "too few short-span pairs to calibrate the camera")
    t0 = float(imu_ts[0])
    its = np.asarray(imu_ts, dtype=np.float64) - t0
    ti = np.array([cam_ts[pr.i] for pr in sel]) - t0
    tj = np.array([cam_ts[pr.j] for pr in sel]) - t0
    v_cam = -quat.to_rotvec(quat.from_matrix(np.stack([pr.R for pr in sel])))  # Log(R_ij^T)
    lim = float(p.max_offset_s)
    coarse = np.arange(-lim, lim + 0.5 * p.coarse_step_s, p.coarse_step_s)
    # coarse grid: the IMU trajectory resampled once on a 1 ms grid, looked up by rounding
    # (1 ms is well below the coarse step); at most ``coarse_pairs`` pairs
    step = 0.001
    g0 = its[0]
    grid = quat.slerp(its, imu_quat, np.arange(g0, its[-1], step))
    sub = np.arange(ti.shape[0])
    if sub.size > p.coarse_pairs:
        sub = np.linspace(0, ti.shape[0] - 1, p.coarse_pairs).astype(np.int64)

    def lookup(t: np.ndarray) -> np.ndarray:
        k = np.rint((t - g0) / step).astype(np.int64)
        out = np.full(t.shape + (4,), np.nan)
        ok = (k >= 0) & (k < grid.shape[0])
        out[ok] = grid[k[ok]]
        return out

    qa = lookup(ti[sub][None] + coarse[:, None])
    qb = lookup(tj[sub][None] + coarse[:, None])
    v_imu_coarse = quat.to_rotvec(quat.multiply(quat.conjugate(qa), qb))  # (D, Ps, 3)

    def robust_scale(r2: np.ndarray) -> float:
        r = np.sqrt(r2[np.isfinite(r2)])
        s = 1.4826 * float(np.median(r)) if r.size else 1.0
        return max(s, 1e-6)

    dt = 0.0
    note = ""
    offset_std = math.inf
    c2 = None
    for it in range(max(1, p.iterations)):
        pred = v_cam @ R_bc.T
        if it == 0:
            r2 = np.sum((pred[sub][None] - v_imu_coarse) ** 2, -1)  # (D, Ps)
            c2 = (p.trim_k * robust_scale(r2[np.argmin(np.abs(coarse))])) ** 2
            cost = _cost(r2, c2)
            dt = float(coarse[int(np.argmin(cost))])
        # fine search around the current offset
        fine = dt + np.arange(-3 * p.coarse_step_s, 3 * p.coarse_step_s + 1e-12, p.fine_step_s)
        fine = fine[np.abs(fine) <= lim + 1e-12]
        v_imu = _imu_rotvecs(its, imu_quat, ti, tj, fine)
        r2 = np.sum((pred[None] - v_imu) ** 2, -1)
        b = int(np.argmin(_cost(r2, c2)))
        c2 = (p.trim_k * robust_scale(r2[b])) ** 2
        cost = _cost(r2, c2)
        b = int(np.argmin(cost))
        dt = float(fine[b])
        if 0 < b < fine.shape[0] - 1:
            y0, y1, y2 = cost[b - 1], cost[b], cost[b + 1]
            den = y0 - 2 * y1 + y2
            if den > 0:
                dt = float(fine[b] + 0.5 * p.fine_step_s * (y0 - y2) / den)
                # cost ~ sum r^2 / 2 sigma^2 -> curvature d2cost/ddt2 = den / h^2 = 1 / var
                s2 = c2 / p.trim_k**2
                offset_std = math.sqrt(2.0 * s2 * p.fine_step_s**2 / den)
        if p.estimate_rotation:
            v_imu_opt = _imu_rotvecs(its, imu_quat, ti, tj, np.array([dt]))[0]
            ok = np.isfinite(v_imu_opt).all(axis=1)
            r2o = np.sum((v_cam @ R_bc.T - v_imu_opt) ** 2, -1)
            keep = ok & (np.where(ok, r2o, np.inf) <= c2)
            if keep.sum() >= 10:
                R_new = kabsch(v_cam[keep], v_imu_opt[keep])
                ang = math.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(R_new))))
                if ang <= p.max_rotation_deg:
                    R_bc = R_new
                else:
                    note = f"camera rotation estimate {ang:.1f} deg is implausible; kept nominal"
    if abs(dt) >= lim - p.fine_step_s:
        note = (note + "; " if note else "") + \
            f"time offset at the search limit ({dt * 1e3:.0f} ms); kept 0"
        dt = 0.0
    v_imu_opt = _imu_rotvecs(its, imu_quat, ti, tj, np.array([dt]))[0]
    r2o = np.sum((v_cam @ R_bc.T - v_imu_opt) ** 2, -1)
    kept = r2o[np.isfinite(r2o) & (r2o <= c2)]
    res = float(np.degrees(np.sqrt(np.mean(kept)))) if kept.size else math.nan
    return CalibResult(time_offset_s=dt, R_body_cam=R_bc, pairs_used=len(sel),
                       residual_deg=res, offset_std_s=offset_std, note=note)
