"""Calibrated synthetic motion with known truth for the smoother, baseline and compare tests.

Unlike :mod:`core.synthetic` (the course rig in raw ADC counts), this writes calibrated
:class:`core.data.ImuSamples` directly: a smooth rotation about all three axes, optional
translation (world-frame linear acceleration), constant gyro bias, white noise and jittering
time steps. Truth is exact: the trajectory is integrated on a fine grid and the gyro sample
``w_t`` is the mean body rate over ``[t, t+1]`` (so ``q_{t+1} = q_t o exp(tau_t w_t / 2)``
holds up to the noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.data import ImuSamples


@dataclass(frozen=True)
class SyntheticMotion:
    """Samples and truth.

    Attributes:
        samples: calibrated samples (gyro rad/s incl. noise and bias, acc g incl. noise and the
            linear acceleration), body frame.
        truth: (T, 4) true orientation wxyz body -> world.
        lin_acc: (T, 3) true world-frame linear acceleration, m/s^2.
        gyro_bias: (3,) injected constant gyro bias, rad/s.
    """

    samples: ImuSamples
    truth: np.ndarray
    lin_acc: np.ndarray
    gyro_bias: np.ndarray


def make_motion(
    duration: float = 40.0,
    rate_hz: float = 100.0,
    *,
    seed: int = 0,
    amplitude: float = 1.5,
    gyro_noise: float = 0.01,
    acc_noise: float = 0.01,
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    translation: float = 0.0,
    jitter: float = 0.0,
    static_seconds: float = 2.0,
    q_start: np.ndarray | None = None,
    g0: float = 9.80665,
) -> SyntheticMotion:
    """A random smooth rotation (and optional translation) with IMU samples.

    Args:
        duration: seconds of motion after the static start.
        rate_hz: nominal sampling rate, Hz.
        seed: random seed.
        amplitude: peak body angular rate per axis, rad/s (sums of sinusoids 0.05-0.8 Hz).
        gyro_noise: white gyro noise std per sample, rad/s.
        acc_noise: white accelerometer noise std per sample, g.
        gyro_bias: constant gyro bias added to every sample, rad/s.
        translation: peak world-frame position excursion, m (back-and-forth translation at
            0.3-1.2 Hz; 0.5 m gives linear accelerations of several m/s^2).
        jitter: relative jitter of the time steps (0.4 = steps in [0.6, 1.4] / rate).
        static_seconds: rest at the start (rate 0, no translation).
        q_start: initial orientation (default: a random tilt of up to ~20 degrees, yaw 0).
        g0: gravity, m/s^2 (converts the linear acceleration to g).
    """
    rng = np.random.default_rng(seed)
    n = int(round((duration + static_seconds) * rate_hz))
    steps = (1.0 + jitter * rng.uniform(-1, 1, n - 1)) / rate_hz
    ts = np.concatenate([[0.0], np.cumsum(steps)])
    sub = 8  # fine integration grid per sample

    freqs = rng.uniform(0.05, 0.8, (3, 4))
    phases = rng.uniform(0, 2 * np.pi, (3, 4))
    amps = rng.uniform(0.3, 1.0, (3, 4))
    amps *= amplitude / amps.sum(axis=1, keepdims=True)

    def envelope(t: np.ndarray) -> np.ndarray:
        x = np.clip((t - static_seconds) / 1.0, 0.0, 1.0)
        return x * x * (3 - 2 * x)  # smooth start after the rest

    def rate(t: np.ndarray) -> np.ndarray:
        w = np.sum(amps[None] * np.sin(2 * np.pi * freqs[None] * t[:, None, None] + phases[None]),
                   axis=-1)
        return w * envelope(t)[:, None]

    if q_start is None:
        tilt = rng.normal(0, 0.2, 2)
        q_start = quat.from_euler_zyx(np.array([tilt[0], tilt[1], 0.0]))
    truth = np.empty((n, 4))
    truth[0] = q_start
    gyro = np.empty((n, 3))
    q = np.asarray(q_start, dtype=np.float64)
    for k in range(n - 1):
        tt = ts[k] + (np.arange(sub) + 0.5) * (steps[k] / sub)
        w = rate(tt)
        for j in range(sub):
            q = quat.multiply(q, quat.from_rotvec(w[j] * steps[k] / sub))
        rel = quat.multiply(quat.conjugate(truth[k]), q)
        gyro[k] = quat.to_rotvec(rel) / steps[k]
        truth[k + 1] = q
    gyro[-1] = gyro[-2]

    lin = np.zeros((n, 3))
    if translation > 0:
        tf = rng.uniform(0.3, 1.2, (3, 2))
        tp = rng.uniform(0, 2 * np.pi, (3, 2))
        # position p = A env(t) sin(2 pi f t + p); acceleration by finite differences of p
        pos = np.zeros((n, 3))
        for ax in range(3):
            for j in range(2):
                pos[:, ax] += 0.5 * translation * np.sin(2 * np.pi * tf[ax, j] * ts + tp[ax, j])
        pos *= envelope(ts)[:, None]
        vel = np.gradient(pos, ts, axis=0)
        lin = np.gradient(vel, ts, axis=0)
    f_world = lin / g0 + np.array([0.0, 0.0, 1.0])
    acc = quat.rotate(quat.conjugate(truth), f_world)
    gyro_meas = gyro + np.asarray(gyro_bias) + gyro_noise * rng.normal(size=gyro.shape)
    acc_meas = acc + acc_noise * rng.normal(size=acc.shape)
    static_end = int(np.searchsorted(ts, static_seconds))
    samples = ImuSamples(source="synthetic motion", ts=ts, gyro=gyro_meas, acc=acc_meas,
                         gyro_saturated=np.zeros((n, 3), bool), static_end=static_end)
    return SyntheticMotion(samples=samples, truth=truth, lin_acc=lin,
                           gyro_bias=np.asarray(gyro_bias, dtype=np.float64))


def tilt_error_deg(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-sample inclination (tilt) error, degrees: angle between the predicted gravity
    directions ``R^T e3`` of estimate and truth (heading-free)."""
    e3 = np.array([0.0, 0.0, 1.0])
    a = quat.rotate(quat.conjugate(est), e3)
    b = quat.rotate(quat.conjugate(truth), e3)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))
