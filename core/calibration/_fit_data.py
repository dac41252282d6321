"""Inputs of the VICON fit: one recording made ready (:class:`PreparedSet`) and the shared
signed-permutation search (:func:`best_signed_perm`).

Gyro channels are indexed 0..2 within the raw gyro block (file channels 3..5); quaternions are
``(w, x, y, z)`` body -> world.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.data import RawImu, Vicon
from core.errors import DataError
from core.hints import Idx3, Vec3
from core.rates import clean_vicon

from ._clock_offset import estimate_clock_offset_from_counts
from ._model import Calibration
from ._saturation import detect_saturation
from ._static import detect_static_period

#: World up (gravity direction of the specific force at rest), world frame.
UP = np.array([0.0, 0.0, 1.0])

#: Per-set gyro windows: ``(y (M, 3) VICON rotation vectors in rad, x (M, 3) integrated
#: bias-free gyro counts * s, raw gyro channel order)``.
Windows = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class PreparedSet:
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


def best_signed_perm(cost: np.ndarray, slope: np.ndarray) -> tuple[Idx3, Vec3, dict[str, float]]:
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


def perm_scales(slope: np.ndarray, perm: Idx3) -> np.ndarray:
    """``slope[j, perm[j]]`` for the three body axes: (3,) signed scales, body order."""
    return np.array([slope[j, perm[j]] for j in range(3)])


def prepare_set(
    raw: RawImu,
    vicon: Vicon,
    base: Calibration,
    max_offset_s: float,
    say: Callable[[str], None],
) -> PreparedSet:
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
    return PreparedSet(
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
