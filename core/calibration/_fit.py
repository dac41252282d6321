"""Fitting a :class:`Calibration` against VICON: axis order, signs, scales and biases.

:func:`fit_calibration_detailed` runs these steps, each a typed helper tested on its own
(tests/test_calibration_fit_parts.py):

1. ``_fit_data.prepare_set`` per recording: static-period gyro bias, saturation mask, cleaned
   VICON, coarse clock offset (:func:`estimate_clock_offset_from_counts`).
2. ``fit_gyro.fit_gyro``: gyro channel order, signs and scales against VICON's relative
   rotations, and each set's refined clock offset.
3. ``_fit_acc.fit_accelerometer``: accelerometer channel order, bias and scales against VICON's
   gravity direction at low-motion samples (``_fit_acc.acc_samples``).
4. :func:`build_calibration` and :func:`set_diagnostics`: the calibration and the per-set
   residuals under it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from core import quaternion as quat
from core.data import RawImu, Vicon
from core.errors import DataError
from core.hints import Vec3

from ._fit_acc import AccFit, acc_samples, fit_accelerometer
from ._fit_data import UP, PreparedSet, Windows, prepare_set
from ._fit_gyro import GyroFit, fit_gyro
from ._fit_result import CalibrationFit, SetFit
from ._model import Calibration, nominal_calibration


def _as_vec3(v: np.ndarray) -> Vec3:
    """(3,) array -> a tuple of three Python floats."""
    return (float(v[0]), float(v[1]), float(v[2]))


def build_calibration(
    prep: Sequence[PreparedSet], gyro: GyroFit, acc: AccFit, base: Calibration
) -> Calibration:
    """The fitted :class:`Calibration`; the default gyro bias is the mean static-period bias.

    Clip levels come from ``base``, as does the gyro bias when no set has a static start.
    """
    biases = np.array([p.gyro_bias for p in prep if p.n_static >= 2])
    perm = list(gyro.perm)
    default_gb = biases.mean(axis=0)[perm] if biases.size else np.asarray(base.gyro_bias)
    return Calibration(
        acc_channels=acc.perm,
        acc_scale=_as_vec3(acc.scales),
        acc_bias=_as_vec3(acc.bias),
        gyro_channels=(3 + gyro.perm[0], 3 + gyro.perm[1], 3 + gyro.perm[2]),
        gyro_scale=_as_vec3(gyro.scales),
        gyro_bias=_as_vec3(default_gb),
        gyro_clip_low=_as_vec3(np.asarray(base.gyro_clip_low)),
        gyro_clip_high=_as_vec3(np.asarray(base.gyro_clip_high)),
        description=f"fitted against VICON on {len(prep)} set(s): "
        + ", ".join(os.path.basename(str(p.raw.source)) for p in prep),
    )


def set_diagnostics(
    p: PreparedSet,
    offset_s: float,
    windows: Windows,
    selection: np.ndarray,
    gyro: GyroFit,
    calib: Calibration,
    window_s: float,
) -> SetFit:
    """Residuals of one set under the final calibration (gyro per window, acc per sample)."""
    y, x = windows
    r = np.linalg.norm(y - x[:, list(gyro.perm)] * gyro.scales, axis=1)
    inl = r <= 4.0 * np.median(r) + 1e-12 if r.size else r.astype(bool)
    grms = float(np.sqrt(np.mean(r[inl] ** 2)) / window_s) if inl.any() else float("nan")
    q = quat.slerp(p.vicon_ts, p.vicon_quat, p.ts[selection] + offset_s)
    gb = quat.rotate(quat.conjugate(q), UP)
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
        gyro_bias_counts=_as_vec3(p.gyro_bias[list(gyro.perm)]),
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
    prep = [prepare_set(raw, vicon, base, max_offset_s, say) for raw, vicon in pairs]
    gyro = fit_gyro(prep, window_s)
    say(f"gyro: channels {tuple(3 + c for c in gyro.perm)}, scales {gyro.scales}")
    g, a, selections = acc_samples(prep, gyro, acc_max_rate)
    acc = fit_accelerometer(g, a, acc_max_dev_g)
    say(f"accelerometer: channels {acc.perm}, scales {acc.scales}, bias {acc.bias}")
    calib = build_calibration(prep, gyro, acc, base)
    sets = tuple(
        set_diagnostics(p, off, win, sel, gyro, calib, window_s)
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
