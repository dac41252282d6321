"""Initial orientation ``q_0`` from the accelerometer over the static start.

The course rig starts about level (so ``q_0 = identity`` would do there) but BROAD trials do
not; the general rule below is the default for every estimator.
"""

from __future__ import annotations

import math

import numpy as np

from core import quaternion as Q
from core.data import ImuSamples
from core.errors import DataError

#: Seconds averaged when the samples have no detected static period.
FALLBACK_SECONDS = 0.25


def tilt_from_acc(acc_mean: np.ndarray) -> np.ndarray:
    """Unit quaternion (wxyz, body -> world) with yaw 0 whose ``R^T e3`` is ``a / |a|``.

    ``acc_mean`` (3,) is a specific force in the body frame (+1 g on the up axis at rest).
    ZYX Euler: ``roll = atan2(a_y, a_z)``, ``pitch = atan2(-a_x, sqrt(a_y^2 + a_z^2))``.
    """
    a = np.asarray(acc_mean, dtype=np.float64)
    norm = float(np.linalg.norm(a))
    if not np.isfinite(norm) or norm < 1e-6:
        raise DataError("accelerometer", "mean acceleration over the static start is ~0; "
                        "cannot find the direction of gravity")
    ax, ay, az = a / norm
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    return Q.from_euler_zyx(np.array([roll, pitch, 0.0]))


def initial_orientation(samples: ImuSamples, static_end: int | None = None) -> np.ndarray:
    """Initial orientation ``(4,)`` wxyz body -> world: tilt from gravity, yaw 0.

    Averages the accelerometer (g, body frame) over the first ``static_end`` samples (default
    ``samples.static_end``; if that is 0 -- BROAD trials, or a calibration that found no rest --
    the static start is detected from the gyro with
    :func:`core.calibration.detect_static_period` on the rates expressed in nominal ADC counts,
    and if there is none, the first ``FALLBACK_SECONDS`` seconds are used) and returns the
    roll/pitch rotation for which the predicted gravity direction ``R^T e3`` equals the mean
    acceleration's direction. Yaw is unobservable from gravity and set to 0.
    """
    n = len(samples)
    if n == 0:
        raise DataError(samples.source, "no IMU samples")
    k = samples.static_end if static_end is None else int(static_end)
    ts = np.asarray(samples.ts, dtype=np.float64)
    if k <= 0:
        from core.calibration import GYRO_NOMINAL_SCALE, detect_static_period

        gyro = np.asarray(samples.gyro, dtype=np.float64)
        if gyro.shape == (n, 3) and np.all(np.isfinite(gyro)):
            k = detect_static_period(ts, gyro / GYRO_NOMINAL_SCALE)
    if k <= 0:
        k = int(np.searchsorted(ts, ts[0] + FALLBACK_SECONDS, side="right"))
    k = max(1, min(k, n))
    acc = np.asarray(samples.acc[:k], dtype=np.float64)
    acc = acc[np.isfinite(acc).all(axis=1)]
    if acc.shape[0] == 0:
        raise DataError(samples.source, "no finite accelerometer sample in the static start")
    try:
        return tilt_from_acc(acc.mean(axis=0))
    except DataError as err:
        raise DataError(samples.source, err.problem) from None
