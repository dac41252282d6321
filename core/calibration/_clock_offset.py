"""IMU -> VICON clock offset of a raw recording (ADC counts), before any calibration fit."""

from __future__ import annotations

import numpy as np

from core.data import RawImu, Vicon
from core.rates import estimate_clock_offset

from ._model import Calibration, nominal_calibration
from ._static import detect_static_period


def estimate_clock_offset_from_counts(
    raw: RawImu,
    vicon: Vicon,
    calib: Calibration | None = None,
    *,
    max_offset_s: float = 1.0,
) -> float:
    """IMU -> VICON clock offset ``d`` in seconds, such that ``t_vicon = t_imu + d``.

    The gyro counts are turned into body rates with the calibration's scales and the
    static-period bias (axis order and signs do not matter: only the rate magnitude is used),
    then :func:`core.rates.estimate_clock_offset` correlates them with VICON's rates within
    ``+-max_offset_s`` seconds. ``calib`` defaults to :func:`nominal_calibration`.
    """
    calib = nominal_calibration() if calib is None else calib
    ts = np.asarray(raw.ts, dtype=np.float64)
    g = calib.gyro_counts(raw.counts)
    n_static = detect_static_period(ts, g)
    bias = g[:n_static].mean(axis=0) if n_static >= 2 else np.median(g, axis=0)
    rates = (g - bias) * np.abs(np.asarray(calib.gyro_scale))
    return float(estimate_clock_offset(ts, rates, vicon, max_offset_s=max_offset_s))
