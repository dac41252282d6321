"""Fitting a :class:`Calibration` against VICON: axis order, signs, scales and biases.

:func:`fit_calibration_detailed` runs these steps, each a module-level helper:

1. :func:`_prepare_set` per recording: static-period gyro bias, saturation mask, cleaned
   VICON, coarse clock offset (:func:`estimate_clock_offset_from_counts`).
2. :func:`_fit_gyro`: windowed gyro integrals (:func:`_gyro_windows`) against VICON's
   relative rotations, least-squares slopes (:func:`_gyro_slopes`), the best signed channel
   permutation (:func:`_best_signed_perm`), per-set clock-offset refinement
   (:func:`_refine_offset`), a refit and one robust pass (:func:`_robust_gyro_scales`).
3. :func:`_fit_accelerometer`: low-motion samples (:func:`_acc_samples`) against VICON's
   gravity direction, joint bias and scale per (axis, channel) (:func:`_acc_lsq`).
4. :func:`_set_diagnostics`: per-recording residuals with the final calibration.

Quaternions are ``(w, x, y, z)`` body -> world; gyro channels are indexed 0..2 within the raw
gyro block (file channels 3..5) unless stated otherwise.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.data import RawImu, Vicon
from core.errors import DataError
from core.hints import Idx3, Vec3
from core.rates import clean_vicon

from ._clock_offset import estimate_clock_offset_from_counts
from ._fit_result import CalibrationFit, SetFit
from ._model import Calibration, nominal_calibration
from ._saturation import detect_saturation
from ._static import _moving_mean, detect_static_period

#: World up (gravity direction of the specific force at rest), world frame.
_UP = np.array([0.0, 0.0, 1.0])

#: Per-set gyro windows: ``(y (M, 3) VICON rotation vectors in rad, x (M, 3) integrated
#: bias-free gyro counts * s, raw gyro channel order)``.
Windows = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class _PreparedSet:
    """One recording made ready for the fit: everything that does not depend on the model.

    Attributes:
        raw: the recording.
        ts: (N,) IMU timestamps, s (IMU clock).
        counts: (N, 6) raw counts as float, file channel order.
        n_static: samples of the initial static period (0 if none).
        gyro_bias: (3,) gyro bias in counts, raw gyro channel order (file channels 3, 4, 5).
        saturated: (N, 3) bool, gyro saturated, raw gyro channel order.
        vicon_ts: (M,) de-jittered VICON timestamps, s (VICON clock).
        vicon_quat: (M, 4) VICON orientations, wxyz body -> world, sign-continuous.
        coarse_offset_s: clock offset from rate correlation, ``t_vicon = t_imu + offset``.
    """

    raw: RawImu
    ts: np.ndarray
    counts: np.ndarray
    n_static: int
    gyro_bias: np.ndarray
    saturated: np.ndarray
    vicon_ts: np.ndarray
    vicon_quat: np.ndarray
    coarse_offset_s: float


@dataclass(frozen=True)
class _GyroFit:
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


@dataclass(frozen=True)
class _AccFit:
    """The fitted accelerometer model.

    Attributes:
        perm: raw channel (0..2) of body ax, ay, az.
        bias: (3,) counts that read 0 g, body order.
        scales: (3,) signed g per count, body order.
        perm_cost: summed squared residual (g^2) of each signed permutation tried.
    """

    perm: Idx3
    bias: np.ndarray
    scales: np.ndarray
    perm_cost: dict[str, float]


def _best_signed_perm(cost: np.ndarray, slope: np.ndarray) -> tuple[Idx3, Vec3, dict[str, float]]:
    """The permutation minimising ``sum_j cost[j, perm[j]]``; signs from ``slope[j, perm[j]]``.

    Returns ``(perm, signs, table)``: ``table`` maps ``"(p0, p1, p2) +-+"`` to the summed cost
    of every signed permutation (ties go to the first in lexicographic order).
    """
    table: dict[str, float] = {}
    candidates: list[tuple[float, Idx3, Vec3]] = []
    for p in itertools.permutations(range(3)):
        perm = (p[0], p[1], p[2])
        tot = float(sum(cost[j, perm[j]] for j in range(3)))
        s = [float(np.sign(slope[j, perm[j]]) or 1.0) for j in range(3)]
        signs = (s[0], s[1], s[2])
        table[f"{perm} {''.join('+' if v > 0 else '-' for v in signs)}"] = tot
        candidates.append((tot, perm, signs))
    best = candidates[0]
    for c in candidates[1:]:
        if c[0] < best[0]:
            best = c
    return best[1], best[2], table


def _prepare_set(
    raw: RawImu,
    vicon: Vicon,
    base: Calibration,
    max_offset_s: float,
    say: Callable[[str], None],
) -> _PreparedSet:
    """Static period, gyro bias, saturation, cleaned VICON and coarse clock offset of a set.

    Without a static start the gyro bias is ``base.gyro_bias`` mapped to raw channel order.
    """
    ts = np.asarray(raw.ts, dtype=np.float64)
    counts = np.asarray(raw.counts, dtype=np.float64)
    if counts.ndim != 2 or counts.shape[1] != 6 or counts.shape[0] != ts.shape[0]:
        raise DataError(raw.source, "expected (N, 6) counts")
    gc = counts[:, 3:6]
    n_static = detect_static_period(ts, gc)
    if n_static >= 2:
        bias = gc[:n_static].mean(axis=0)
    else:  # no static start: the base calibration's default, in raw channel order 3..5
        bias = np.empty(3)
        for k, ch in enumerate(base.gyro_channels):
            bias[(ch - 3) % 3] = base.gyro_bias[k]
        say(f"{raw.source}: no static start; gyro bias from the base calibration")
    naive = base.replace(gyro_channels=(3, 4, 5), acc_channels=(0, 1, 2))
    sat, _ = detect_saturation(gc, naive, rest_level=bias)
    vts, vq = clean_vicon(vicon)
    off = estimate_clock_offset_from_counts(raw, vicon, naive, max_offset_s=max_offset_s)
    say(f"{raw.source}: static {n_static} samples, coarse clock offset {1000 * off:+.1f} ms")
    return _PreparedSet(
        raw=raw,
        ts=ts,
        counts=counts,
        n_static=n_static,
        gyro_bias=bias,
        saturated=sat,
        vicon_ts=vts,
        vicon_quat=vq,
        coarse_offset_s=off,
    )


def _gyro_windows(p: _PreparedSet, offset_s: float, window_s: float) -> Windows:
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


def _gyro_slopes(windows: Sequence[Windows]) -> tuple[np.ndarray, np.ndarray]:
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


def _refine_offset(
    p: _PreparedSet, offset_s: float, perm: Idx3, scales: np.ndarray, window_s: float
) -> float:
    """Clock offset (s) minimising the windowed gyro residual within ``offset_s +- 30 ms``.

    A 2 ms grid search with parabolic refinement around the best grid point.
    """
    grid = offset_s + np.arange(-0.03, 0.0301, 0.002)
    res_list = []
    for o in grid:
        y, x = _gyro_windows(p, float(o), window_s)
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


def _perm_scales(slope: np.ndarray, perm: Idx3) -> np.ndarray:
    """``slope[j, perm[j]]`` for the three body axes: (3,) signed scales, body order."""
    return np.array([slope[j, perm[j]] for j in range(3)])


def _robust_gyro_scales(windows: Sequence[Windows], perm: Idx3, scales: np.ndarray) -> np.ndarray:
    """Refit the (3,) gyro scales without windows whose residual exceeds 4 x the median."""
    Y = np.vstack([y for y, _ in windows])
    X = np.vstack([x for _, x in windows])
    r = np.linalg.norm(Y - X[:, list(perm)] * scales, axis=1)
    keep = r <= 4.0 * np.median(r) + 1e-12
    Xp = X[keep][:, list(perm)]
    return np.sum(Xp * Y[keep], axis=0) / np.sum(Xp * Xp, axis=0)


def _fit_gyro(prep: Sequence[_PreparedSet], window_s: float) -> _GyroFit:
    """Gyro channel order, signs and scales, and each set's refined clock offset."""
    offsets = [p.coarse_offset_s for p in prep]
    pairs = zip(prep, offsets, strict=True)
    slope, cost = _gyro_slopes([_gyro_windows(p, o, window_s) for p, o in pairs])
    perm, _signs, _ = _best_signed_perm(cost, slope)
    # refine each set's clock offset with the fitted gyro model, then refit
    scales = _perm_scales(slope, perm)
    pairs = zip(prep, offsets, strict=True)
    offsets = [_refine_offset(p, o, perm, scales, window_s) for p, o in pairs]
    windows = tuple(_gyro_windows(p, o, window_s) for p, o in zip(prep, offsets, strict=True))
    slope, cost = _gyro_slopes(windows)
    # one robust pass: drop windows with residual beyond 4 x the median, refit
    perm, _signs, table = _best_signed_perm(cost, slope)
    scales = _robust_gyro_scales(windows, perm, _perm_scales(slope, perm))
    return _GyroFit(
        perm=perm, scales=scales, offsets_s=tuple(offsets), windows=windows, perm_cost=table
    )


def _acc_samples(
    prep: Sequence[_PreparedSet], gyro: _GyroFit, acc_max_rate: float
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Low-motion samples of all sets: VICON gravity in the body frame vs raw acc counts.

    A sample is used when VICON covers it, it is not saturated and the 9-sample moving mean of
    the fitted gyro rate is below ``acc_max_rate`` rad/s. Returns ``(g (K, 3) unit body-frame
    gravity direction R^T e3, a (K, 3) raw counts of channels 0..2, per-set (N,) masks)``.
    """
    G, A, selections = [], [], []
    perm = list(gyro.perm)
    for p, off in zip(prep, gyro.offsets_s, strict=True):
        rates = (p.counts[:, 3:6][:, perm] - p.gyro_bias[perm]) * gyro.scales
        q = quat.slerp(p.vicon_ts, p.vicon_quat, p.ts + off)
        ok = np.isfinite(q).all(axis=1)
        rate = np.linalg.norm(_moving_mean(rates, 9), axis=1)
        sel = ok & (rate < acc_max_rate) & ~p.saturated.any(axis=1)
        gb = np.full((p.ts.shape[0], 3), np.nan)
        gb[ok] = quat.rotate(quat.conjugate(q[ok]), _UP)
        G.append(gb[sel])
        A.append(p.counts[sel, :3])
        selections.append(sel)
    Gm, Am = np.vstack(G), np.vstack(A)
    if Gm.shape[0] < 20:
        raise DataError("fit_calibration", "too few low-motion samples to fit the accelerometer")
    return Gm, Am, tuple(selections)


def _acc_lsq(g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``a_c = alpha[j, c] + beta[j, c] * g_j`` for every body axis j, channel c.

    ``g`` (K, 3) in g, ``a`` (K, 3) counts. Returns ``(alpha counts, beta counts per g,
    cost)``, each (3, 3); the cost is the summed squared residual in g (counts / beta), so
    channels with different slopes compare fairly.
    """
    alpha = np.zeros((3, 3))
    beta = np.zeros((3, 3))
    cost = np.zeros((3, 3))
    for j in range(3):
        M = np.column_stack([np.ones(g.shape[0]), g[:, j]])
        sol, *_ = np.linalg.lstsq(M, a, rcond=None)
        alpha[j], beta[j] = sol[0], sol[1]
        cost[j] = np.sum(((a - M @ sol) / np.where(sol[1] == 0, 1, sol[1])) ** 2, axis=0)
    return alpha, beta, cost


def _fit_accelerometer(g: np.ndarray, a: np.ndarray, acc_max_dev_g: float) -> _AccFit:
    """Accelerometer channel order, bias and scales from gravity ``g`` vs counts ``a``.

    The permutation is chosen on all samples; two passes then drop samples whose measured
    specific-force magnitude is more than ``acc_max_dev_g`` from 1 g (linear acceleration) or
    whose residual exceeds 4 x the median (at least 0.01 g), and refit.
    """
    alpha, beta, cost = _acc_lsq(g, a)
    perm, _signs, table = _best_signed_perm(cost, beta)
    for _ in range(2):
        bias = _perm_scales(alpha, perm)
        scales = 1.0 / _perm_scales(beta, perm)
        meas = (a[:, list(perm)] - bias) * scales
        dev = np.abs(np.linalg.norm(meas, axis=1) - 1.0)
        resid = np.linalg.norm(meas - g, axis=1)
        keep = (dev < acc_max_dev_g) & (resid < max(4 * np.median(resid), 0.01))
        alpha, beta, cost = _acc_lsq(g[keep], a[keep])
    return _AccFit(
        perm=perm,
        bias=_perm_scales(alpha, perm),
        scales=1.0 / _perm_scales(beta, perm),
        perm_cost=table,
    )


def _vec3(v: np.ndarray) -> Vec3:
    """(3,) array -> a tuple of three Python floats."""
    return (float(v[0]), float(v[1]), float(v[2]))


def _build_calibration(
    prep: Sequence[_PreparedSet], gyro: _GyroFit, acc: _AccFit, base: Calibration
) -> Calibration:
    """The fitted :class:`Calibration`; the default gyro bias is the mean static-period bias.

    Clip levels come from ``base``, as does the gyro bias when no set has a static start.
    """
    biases = np.array([p.gyro_bias for p in prep if p.n_static >= 2])
    perm = list(gyro.perm)
    default_gb = biases.mean(axis=0)[perm] if biases.size else np.asarray(base.gyro_bias)
    return Calibration(
        acc_channels=acc.perm,
        acc_scale=_vec3(acc.scales),
        acc_bias=_vec3(acc.bias),
        gyro_channels=(3 + gyro.perm[0], 3 + gyro.perm[1], 3 + gyro.perm[2]),
        gyro_scale=_vec3(gyro.scales),
        gyro_bias=_vec3(default_gb),
        gyro_clip_low=_vec3(np.asarray(base.gyro_clip_low)),
        gyro_clip_high=_vec3(np.asarray(base.gyro_clip_high)),
        description=f"fitted against VICON on {len(prep)} set(s): "
        + ", ".join(os.path.basename(str(p.raw.source)) for p in prep),
    )


def _set_diagnostics(
    p: _PreparedSet,
    offset_s: float,
    windows: Windows,
    selection: np.ndarray,
    gyro: _GyroFit,
    calib: Calibration,
    window_s: float,
) -> SetFit:
    """Residuals of one set under the final calibration (gyro per window, acc per sample)."""
    y, x = windows
    r = np.linalg.norm(y - x[:, list(gyro.perm)] * gyro.scales, axis=1)
    inl = r <= 4.0 * np.median(r) + 1e-12 if r.size else r.astype(bool)
    grms = float(np.sqrt(np.mean(r[inl] ** 2)) / window_s) if inl.any() else float("nan")
    q = quat.slerp(p.vicon_ts, p.vicon_quat, p.ts[selection] + offset_s)
    gb = quat.rotate(quat.conjugate(q), _UP)
    meas = calib.acc_from_counts(p.counts[selection])
    arms = (
        float(np.sqrt(np.mean(np.sum((meas - gb) ** 2, axis=1))))
        if selection.any()
        else float("nan")
    )
    return SetFit(
        source=str(p.raw.source),
        clock_offset_s=float(offset_s),
        static_samples=int(p.n_static),
        gyro_bias_counts=_vec3(p.gyro_bias[list(gyro.perm)]),
        gyro_windows=int(y.shape[0]),
        gyro_outliers=int((~inl).sum()),
        gyro_rms_rad_s=grms,
        acc_samples=int(selection.sum()),
        acc_rms_g=arms,
        saturated_samples=int(p.saturated.any(axis=1).sum()),
    )


def fit_calibration_detailed(
    pairs: Sequence[tuple[RawImu, Vicon]],
    *,
    base: Calibration | None = None,
    window_s: float = 0.1,
    max_offset_s: float = 1.0,
    acc_max_rate: float = 0.5,
    acc_max_dev_g: float = 0.05,
    progress: Callable[[str], None] | None = None,
) -> CalibrationFit:
    """Fit axis order, signs, scales and biases against VICON from any number of recordings.

    Method (per recording, then pooled):

    1. Gyro bias from the initial static period (:func:`detect_static_period`).
    2. Clock offset by correlating rate magnitudes (:func:`estimate_clock_offset_from_counts`),
       refined after the first gyro fit by minimising the windowed residual.
    3. Gyro: over non-overlapping windows of ``window_s`` after the static period (skipping
       windows with a saturated sample or a VICON gap), VICON's relative rotation vector
       ``rotvec(q(t_a)^-1 q(t_b))`` ~ ``scale * sum_t (raw_c - bias_c) tau_t`` for each body
       axis; scales by least squares for every (axis, channel) pair, then the signed
       permutation of the three gyro channels with the smallest total residual.
    4. Accelerometer: at low-motion samples (VICON rate below ``acc_max_rate`` rad/s and the
       rig's measured specific force within ``acc_max_dev_g`` of 1 g), VICON's gravity
       direction ``R^T e3`` (g) against ``raw_c = bias_c + g_j / scale_j``: joint bias and
       scale by least squares per (axis, channel), then the best signed permutation.

    Args:
        pairs: (RawImu, Vicon) recordings of the same sensor board.
        base: calibration providing the clip levels and starting scales (datasheet default).
        window_s: gyro window length, s.
        max_offset_s: largest clock offset searched by the coarse correlation, s.
        acc_max_rate: largest gyro rate of an accelerometer-fit sample, rad/s.
        acc_max_dev_g: largest departure of the measured specific force from 1 g, g.
        progress: optional callback receiving one-line progress messages.
    """
    if not pairs:
        raise DataError("fit_calibration", "need at least one (IMU, VICON) pair")
    base = nominal_calibration() if base is None else base
    say = progress or (lambda _m: None)
    prep = [_prepare_set(raw, vicon, base, max_offset_s, say) for raw, vicon in pairs]
    gyro = _fit_gyro(prep, window_s)
    say(f"gyro: channels {tuple(3 + c for c in gyro.perm)}, scales {gyro.scales}")
    g, a, selections = _acc_samples(prep, gyro, acc_max_rate)
    acc = _fit_accelerometer(g, a, acc_max_dev_g)
    say(f"accelerometer: channels {acc.perm}, scales {acc.scales}, bias {acc.bias}")
    calib = _build_calibration(prep, gyro, acc, base)
    sets = tuple(
        _set_diagnostics(p, off, win, sel, gyro, calib, window_s)
        for p, off, win, sel in zip(prep, gyro.offsets_s, gyro.windows, selections, strict=True)
    )
    return CalibrationFit(
        calibration=calib, sets=sets, gyro_perm_cost=gyro.perm_cost, acc_perm_cost=acc.perm_cost
    )


def fit_calibration(
    pairs: Sequence[tuple[RawImu, Vicon]],
    *,
    base: Calibration | None = None,
    window_s: float = 0.1,
    max_offset_s: float = 1.0,
    acc_max_rate: float = 0.5,
    acc_max_dev_g: float = 0.05,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Fit a :class:`Calibration` against VICON; see :func:`fit_calibration_detailed`."""
    return fit_calibration_detailed(
        pairs,
        base=base,
        window_s=window_s,
        max_offset_s=max_offset_s,
        acc_max_rate=acc_max_rate,
        acc_max_dev_g=acc_max_dev_g,
        progress=progress,
    ).calibration
