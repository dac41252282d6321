"""The rig's IMU: true rates and specific force turned into raw counts in the course's layout
through the *inverse* of a calibration (channel order, signs, scales, accelerometer bias, a
gyro bias near the calibration's with a random walk), white noise, 10-bit quantisation and
clipping, gyro saturation ("hold" or "clip"), on jittering 6-14 ms time steps."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.calibration import Calibration
from core.errors import DataError
from core.synthetic._motion import Motion
from core.synthetic._spec import RigSpec

#: Held gyro output while over range, counts above zero-rate (wx, wy, wz), as in the shared
#: sets (about 382.5, 383.5, 382 counts vs zero-rate 373.6, 375.4, 369.6).
HOLD_OFFSET_COUNTS = (8.9, 8.1, 12.4)

#: Unix time of the first IMU sample is ``START_UNIX + U(0, 1e6)`` s.
START_UNIX = 1.3e9


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], np.asarray(mask, bool), [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _quantise(x: np.ndarray, negative: np.ndarray) -> np.ndarray:
    """Round to counts and clip to the 10-bit range (-1023..0 for sign-flipped channels)."""
    q = np.round(x)
    lo = np.where(negative, -1023.0, 0.0)
    hi = np.where(negative, 0.0, 1023.0)
    return np.clip(q, lo, hi)



@dataclass(frozen=True)
class ImuRecording:
    """What the rig's IMU recorded and the truth behind it (N samples).

    Attributes:
        t_rel: (N,) sample times, s after the first sample (IMU clock).
        t0: unix time of the first sample, s.
        counts: (N, 6) raw counts in file order (the calibration's channel layout).
        saturated: (N, 3) bool, True where a gyro count was clipped or held.
        gyro_bias_counts: (3,) true constant gyro zero-rate counts, body axis order.
        bias_drift: (N, 3) rad/s, the random-walk part of the gyro bias (body axes).
        truth_quat: (N, 4) true orientation wxyz body -> world at the samples.
        truth_gyro: (N, 3) true body angular velocity, rad/s.
        truth_acc: (N, 3) true specific force in the body frame, g.
    """

    t_rel: np.ndarray
    t0: float
    counts: np.ndarray
    saturated: np.ndarray
    gyro_bias_counts: np.ndarray
    bias_drift: np.ndarray
    truth_quat: np.ndarray
    truth_gyro: np.ndarray
    truth_acc: np.ndarray


def imu_times(
    rng: np.random.Generator, duration_s: float, rate_hz: float
) -> tuple[np.ndarray, float]:
    """Jittering time steps uniform in [0.6, 1.4] / ``rate_hz`` over ``duration_s``: the sample
    times (s after the first sample) and the unix-like start time ``START_UNIX + U(0, 1e6)``."""
    n_est = int(duration_s * rate_hz * 1.5) + 10
    steps = rng.uniform(0.6, 1.4, n_est) / rate_hz
    t_rel = np.concatenate([[0.0], np.cumsum(steps)])
    t_rel = t_rel[t_rel <= duration_s]
    t0 = START_UNIX + float(np.round(rng.uniform(0, 1e6), 6))
    return t_rel, t0


def true_inertial(
    motion: Motion, t_rel: np.ndarray, lin_acc: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True orientation (N, 4) wxyz body -> world, body rates (N, 3) rad/s and specific force
    ``R^T (e3 + a_lin)`` (N, 3) g (+1 g on the up axis at rest) at ``t_rel``."""
    q_true = motion.quat(t_rel)
    w_true = motion.omega_body(t_rel)
    g_world = np.array([0.0, 0.0, 1.0])
    f_world = g_world + (motion.lin_acc_world(t_rel) if lin_acc else 0.0)
    a_true = quat.rotate(quat.conjugate(q_true), f_world)
    return q_true, w_true, a_true


def gyro_bias_drift(seed: int, t_rel: np.ndarray, walk: float) -> np.ndarray:
    """(N, 3) rad/s random walk of the gyro bias (``walk`` rad/s/sqrt(s)), 0 at the first
    sample; zeros when ``walk <= 0``. Drawn from a stream of its own (``seed + 31337``) so the
    other draws (trajectories, noise) do not depend on it."""
    n = t_rel.shape[0]
    if walk <= 0:
        return np.zeros((n, 3))
    wrng = np.random.default_rng(seed + 31337)
    steps_b = wrng.normal(0.0, 1.0, (n, 3)) * np.sqrt(np.diff(t_rel, prepend=0.0))[:, None]
    return walk * np.cumsum(steps_b, axis=0)


def _counts_in_range(
    rng: np.random.Generator, calib: Calibration, spec: RigSpec,
    gyro_si: np.ndarray, acc_si: np.ndarray, gb: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Counts through the inverse calibration plus white noise, clipped to the gyro
    amplifier range (zero-rate +- ``gyro_range_dps``) and quantised to 10 bits; with the
    (N, 3) mask of the gyro counts that hit the range or the rails."""
    n = gyro_si.shape[0]
    counts = calib.counts_from_si(gyro_si, acc_si, gyro_bias=gb)
    gch, ach = list(calib.gyro_channels), list(calib.acc_channels)
    counts[:, gch] += rng.normal(0.0, spec.gyro_noise_counts, (n, 3))
    counts[:, ach] += rng.normal(0.0, spec.acc_noise_counts, (n, 3))
    lim = math.radians(spec.gyro_range_dps) / np.abs(np.asarray(calib.gyro_scale))
    gyro_c = counts[:, gch]
    sat = (gyro_c > gb + lim) | (gyro_c < gb - lim)
    counts[:, gch] = np.clip(gyro_c, gb - lim, gb + lim)
    bias_all = np.empty(6)
    bias_all[ach] = calib.acc_bias
    bias_all[gch] = gb
    counts = _quantise(counts, bias_all < 0)
    counts[:, gch] = np.clip(counts[:, gch], np.floor(gb - lim), np.ceil(gb + lim))
    sat |= (counts[:, gch] <= 0) | (counts[:, gch] >= 1023) | (counts[:, gch] <= -1023)
    return counts, sat


def _hold_while_saturated(
    counts: np.ndarray, sat: np.ndarray, t_rel: np.ndarray, gch: list[int], gb: np.ndarray,
    hold_s: float, seed: int,
) -> np.ndarray:
    """Like the shared sets: while over range (and ``hold_s`` after), all three gyro outputs
    freeze near a level :data:`HOLD_OFFSET_COUNTS` above zero-rate, alternating between two
    counts (a stream of its own, ``seed + 104729``). Edits ``counts`` in place; returns the
    widened saturation mask."""
    over = sat.any(axis=1)
    held = over.copy()
    for a, b in _runs(over):
        held[a : int(np.searchsorted(t_rel, t_rel[b - 1] + hold_s, side="right"))] = True
    level = gb + np.asarray(HOLD_OFFSET_COUNTS)
    hrng = np.random.default_rng(seed + 104729)
    counts[np.ix_(held, gch)] = np.floor(level) + (
        hrng.random((int(held.sum()), 3)) < (level - np.floor(level))
    )
    return sat | held[:, None]


def simulate_imu(
    rng: np.random.Generator, motion: Motion, calib: Calibration, spec: RigSpec
) -> ImuRecording:
    """The rig's IMU recording: time base, truth, gyro bias (the calibration's plus
    U(-x, x) counts, x = ``gyro_bias_offset_counts``, plus its random walk), counts with noise,
    range clipping, quantisation and the ``saturation_mode`` behaviour over range."""
    if spec.saturation_mode not in ("hold", "clip"):
        raise DataError(
            "synthetic", f"saturation_mode must be 'hold' or 'clip': {spec.saturation_mode!r}"
        )
    t_rel, t0 = imu_times(rng, spec.duration_s, spec.rate_hz)
    q_true, w_true, a_true = true_inertial(motion, t_rel, spec.lin_acc)
    off = spec.gyro_bias_offset_counts
    gb = np.asarray(calib.gyro_bias) + rng.uniform(-off, off, 3)
    drift = gyro_bias_drift(spec.seed, t_rel, spec.gyro_bias_walk)
    counts, sat = _counts_in_range(rng, calib, spec, w_true + drift, a_true, gb)
    if spec.saturation_mode == "hold" and sat.any():
        gch = list(calib.gyro_channels)
        sat = _hold_while_saturated(counts, sat, t_rel, gch, gb, spec.hold_s, spec.seed)
    return ImuRecording(
        t_rel=t_rel, t0=t0, counts=counts, saturated=sat, gyro_bias_counts=gb,
        bias_drift=drift, truth_quat=q_true, truth_gyro=w_true, truth_acc=a_true,
    )
