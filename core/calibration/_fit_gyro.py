"""The gyro half of the VICON fit: channel order, signs, scales and each set's clock offset.

Windowed gyro integrals (:func:`gyro_windows`) against VICON's relative rotations,
least-squares slopes (:func:`gyro_slopes`), the best signed channel permutation, per-set
clock-offset refinement (:func:`refine_offset`), a refit and one robust pass
(:func:`robust_gyro_scales`); :func:`fit_gyro` runs them in that order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.errors import DataError
from core.hints import Idx3

from ._fit_data import PreparedSet, Windows, best_signed_perm, perm_scales


@dataclass(frozen=True)
class GyroFit:
    """The fitted gyro model and what the accelerometer fit and the diagnostics reuse.

    Attributes:
        perm: raw gyro channel (0..2) of body wx, wy, wz.
        scales: (3,) signed rad/s per count, body order.
        offsets_s: refined clock offset of each set, s.
        windows: per-set windows at the refined offsets (see :data:`Windows`).
        perm_cost: summed squared residual of each signed permutation tried.
    """

    perm: Idx3
    scales: np.ndarray
    offsets_s: tuple[float, ...]
    windows: tuple[Windows, ...]
    perm_cost: dict[str, float]


def gyro_windows(p: PreparedSet, offset_s: float, window_s: float) -> Windows:
    """VICON relative rotations vs integrated gyro counts over windows of ``window_s`` s.

    Non-overlapping windows after the static period; windows outside VICON, next to a VICON
    gap over 30 ms or holding a saturated sample are dropped. ``offset_s`` maps IMU to VICON
    time. Returns ``(y, x)``: ``rotvec(q(t_a)^-1 q(t_b))`` (M, 3) rad and the trapezoid
    integral of the bias-free counts (M, 3) counts * s, raw gyro channel order.
    """
    ts, counts = p.ts, p.counts
    dt_med = float(np.median(np.diff(ts)))
    k = max(2, int(round(window_s / dt_med)))
    start = max(p.n_static, 1)
    idx = np.arange(start, ts.shape[0] - k, k)
    if idx.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    ta, tb = ts[idx] + offset_s, ts[idx + k] + offset_s
    vts = p.vicon_ts
    ok = (ta >= vts[0]) & (tb <= vts[-1])
    # no VICON gap longer than 30 ms around either end
    gap = np.diff(vts)
    for t in (ta, tb):
        j = np.clip(np.searchsorted(vts, t) - 1, 0, len(gap) - 1)
        ok &= gap[j] < 0.03
    satc = np.concatenate([[0], np.cumsum(p.saturated.any(axis=1))])
    ok &= (satc[idx + k] - satc[idx]) == 0
    idx, ta, tb = idx[ok], ta[ok], tb[ok]
    qa = quat.slerp(vts, p.vicon_quat, ta)
    qb = quat.slerp(vts, p.vicon_quat, tb)
    y = quat.to_rotvec(quat.multiply(quat.conjugate(qa), qb))
    dts = np.diff(ts)
    c0 = counts[:, 3:6] - p.gyro_bias
    # trapezoid rule: centred in time (a forward rectangle would lag by half a step)
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(0.5 * (c0[:-1] + c0[1:]) * dts[:, None], axis=0)])
    x = cs[idx + k] - cs[idx]
    good = np.isfinite(y).all(axis=1)
    return y[good], x[good]


def gyro_slopes(windows: Sequence[Windows]) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``y_j ~ slope[j, c] * x_c`` for every body axis j and raw channel c.

    Returns ``(slope (3, 3) rad/s per count, cost (3, 3) summed squared residual rad^2)``.
    """
    Y = np.vstack([y for y, _ in windows])
    X = np.vstack([x for _, x in windows])
    if Y.shape[0] < 10:
        raise DataError(
            "fit_calibration", "too few moving VICON-overlapping windows to fit the gyro"
        )
    xx = np.sum(X * X, axis=0)
    slope = (Y.T @ X) / xx[None, :]  # slope[j, c]
    cost = np.array(
        [[np.sum((Y[:, j] - slope[j, c] * X[:, c]) ** 2) for c in range(3)] for j in range(3)]
    )
    return slope, cost


def refine_offset(
    p: PreparedSet, offset_s: float, perm: Idx3, scales: np.ndarray, window_s: float
) -> float:
    """Clock offset (s) minimising the windowed gyro residual within ``offset_s +- 30 ms``.

    A 2 ms grid search with parabolic refinement around the best grid point.
    """
    grid = offset_s + np.arange(-0.03, 0.0301, 0.002)
    res_list = []
    for o in grid:
        y, x = gyro_windows(p, float(o), window_s)
        pred = x[:, list(perm)] * scales
        res_list.append(np.mean(np.sum((y - pred) ** 2, axis=1)) if y.shape[0] else np.inf)
    res = np.array(res_list)
    kbest = int(np.argmin(res))
    best = float(grid[kbest])
    if 0 < kbest < len(grid) - 1:
        den = res[kbest - 1] - 2 * res[kbest] + res[kbest + 1]
        if den > 0:
            best += 0.5 * 0.002 * (res[kbest - 1] - res[kbest + 1]) / den
    return best


def robust_gyro_scales(windows: Sequence[Windows], perm: Idx3, scales: np.ndarray) -> np.ndarray:
    """Refit the (3,) gyro scales without windows whose residual exceeds 4 x the median."""
    Y = np.vstack([y for y, _ in windows])
    X = np.vstack([x for _, x in windows])
    r = np.linalg.norm(Y - X[:, list(perm)] * scales, axis=1)
    keep = r <= 4.0 * np.median(r) + 1e-12
    Xp = X[keep][:, list(perm)]
    return np.sum(Xp * Y[keep], axis=0) / np.sum(Xp * Xp, axis=0)


def fit_gyro(prep: Sequence[PreparedSet], window_s: float) -> GyroFit:
    """Gyro channel order, signs and scales, and each set's refined clock offset."""
    offsets = [p.coarse_offset_s for p in prep]
    pairs = zip(prep, offsets, strict=True)
    slope, cost = gyro_slopes([gyro_windows(p, o, window_s) for p, o in pairs])
    perm, _signs, _ = best_signed_perm(cost, slope)
    # refine each set's clock offset with the fitted gyro model, then refit
    scales = perm_scales(slope, perm)
    pairs = zip(prep, offsets, strict=True)
    offsets = [refine_offset(p, o, perm, scales, window_s) for p, o in pairs]
    windows = tuple(gyro_windows(p, o, window_s) for p, o in zip(prep, offsets, strict=True))
    slope, cost = gyro_slopes(windows)
    # one robust pass: drop windows with residual beyond 4 x the median, refit
    perm, _signs, table = best_signed_perm(cost, slope)
    scales = robust_gyro_scales(windows, perm, perm_scales(slope, perm))
    return GyroFit(
        perm=perm, scales=scales, offsets_s=tuple(offsets), windows=windows, perm_cost=table
    )
