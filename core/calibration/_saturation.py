"""Gyro saturation detection: samples whose reading does not measure the true rate."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._model import Calibration


@dataclass(frozen=True)
class SaturationRun:
    """A run of consecutive saturated samples of one gyro axis.

    Attributes:
        axis: body axis name (``"wx"``, ``"wy"``, ``"wz"``).
        channel: raw channel index (0..5).
        level: the clip level in counts.
        start: first sample index; stop: one past the last.
        t_start, t_stop: seconds relative to the first sample.
    """

    axis: str
    channel: int
    level: float
    start: int
    stop: int
    t_start: float
    t_stop: float


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def detect_saturation(
    gyro_counts: np.ndarray,
    calib: Calibration,
    *,
    rest_level: Sequence[float] | None = None,
    min_run: int = 8,
    min_ratio: float = 3.0,
    min_offset_counts: float = 6.0,
    hold_run: int = 20,
    hold_tol_counts: float = 0.5,
) -> tuple[np.ndarray, list[tuple[int, float]]]:
    """Saturation mask of gyro counts (body axis order, (N, 3)).

    Three rules, each marking samples whose gyro reading does not measure the true rate:

    1. *ADC rail*: at or beyond the calibration's clip levels (``gyro_clip_low/high``).
    2. *Clipped extreme*: a channel's extreme value in this recording that is held for at
       least ``min_run`` consecutive samples, occurs at least ``min_ratio`` times as often as
       the next value inward, and lies at least ``min_offset_counts`` from the rest level (a
       rotating rig does not hold the exact same extreme rate; an amplifier at its rail does).
       Marks that axis wherever it is at or beyond the level.
    3. *Held reading*: at least ``hold_run`` consecutive samples in which every gyro channel
       stays within ``hold_tol_counts`` of a level that is at least ``min_offset_counts`` away
       from the rest level on some axis (the gyro output frozen at a saturation value while
       the rig moves; the shared sets 1, 2, 4, 5 show this at about (382, 383, 382) counts).
       Marks all three axes.

    ``rest_level`` (counts, body order) defaults to the recording's median.
    Returns ``(mask (N, 3) bool, observed [(axis, level), ...])`` with the clip levels found
    in the data (axis index 0..2 and the held level in counts).
    """
    g = np.asarray(gyro_counts, dtype=np.float64)
    n = g.shape[0]
    lo = np.asarray(calib.gyro_clip_low)
    hi = np.asarray(calib.gyro_clip_high)
    mask = (g <= lo) | (g >= hi)
    rest = np.median(g, axis=0) if rest_level is None else np.asarray(rest_level, float)
    observed: list[tuple[int, float]] = []
    for k in range(g.shape[1]):
        x = g[:, k]
        for ext, inward in ((x.max(), -1.0), (x.min(), 1.0)):
            if abs(ext - rest[k]) < min_offset_counts:
                continue
            at = x == ext
            longest = max((b - a for a, b in _runs(at)), default=0)
            n_ext = int(at.sum())
            n_next = int((x == ext + inward).sum())
            if longest >= min_run and n_ext >= min_ratio * max(n_next, 1):
                observed.append((k, float(ext)))
                mask[:, k] |= (x >= ext) if inward < 0 else (x <= ext)
    if n >= hold_run:
        win = np.lib.stride_tricks.sliding_window_view(g, hold_run, axis=0)  # (n-h+1, 3, h)
        flat = (np.ptp(win, axis=-1) <= 2.0 * hold_tol_counts).all(axis=1)
        away = (np.abs(np.median(win, axis=-1) - rest) >= min_offset_counts).any(axis=1)
        start = flat & away
        if start.any():
            held = np.convolve(start.astype(float), np.ones(hold_run), mode="full")[:n] > 0
            mask |= held[:, None]
            for a, b in _runs(held):
                for k in range(g.shape[1]):
                    lvl = float(np.median(g[a:b, k]))
                    if not any(o == (k, lvl) for o in observed):
                        observed.append((k, lvl))
    return mask, observed
