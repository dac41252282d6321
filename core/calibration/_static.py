"""Static-period detection: how many samples at the start of a recording the rig is at rest.

The gyro bias drifts between recordings, so :func:`calibrate` re-estimates it from this
initial static period.
"""

from __future__ import annotations

import math

import numpy as np


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centered moving mean over ``n`` samples along axis 0 (edges use the available part)."""
    n = max(1, int(n))
    c = np.cumsum(np.vstack([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    i = np.arange(x.shape[0])
    lo = np.clip(i - n // 2, 0, x.shape[0])
    hi = np.clip(i - n // 2 + n, 0, x.shape[0])
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def detect_static_period(
    ts: np.ndarray,
    gyro_counts: np.ndarray,
    *,
    window_s: float = 0.3,
    threshold_counts: float = 3.0,
    persist_s: float = 0.15,
    min_static_s: float = 0.5,
) -> int:
    """Number of samples of the initial static period, from low gyro activity.

    The rest level of each gyro channel is the median over the first ``window_s``; a sample is
    "moving" when the 5-sample moving mean of any channel departs from that level by more than
    ``threshold_counts`` (default 3 counts, about 3 deg/s; at least 6 times the noise of the
    mean, estimated from the first window). Motion must persist for ``persist_s`` seconds (so a
    single glitch does not end the static period); the end is then walked back to where the
    excursion started. Returns 0 when the recording does not start with at least
    ``min_static_s`` seconds at rest.

    Args:
        ts: (N,) seconds.
        gyro_counts: (N, 3) (or (N, k)) raw gyro ADC counts, any channel order; bias included.
    """
    ts = np.asarray(ts, dtype=np.float64)
    g = np.asarray(gyro_counts, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    n = g.shape[0]
    if n < 3 or ts.shape[0] != n:
        return 0
    dt = float(np.median(np.diff(ts)))
    if not dt > 0:
        return 0
    w = max(5, int(round(window_s / dt)))
    if n < w:
        return 0
    smooth = 5
    first = g[:w]
    ref = np.median(first, axis=0)
    mad = 1.4826 * np.median(np.abs(first - ref), axis=0)
    sigma = np.maximum(np.maximum(mad, first.std(axis=0)), 0.3)
    thr = np.maximum(threshold_counts, 6.0 * sigma / math.sqrt(smooth))
    # The first window itself must look static (spread within the noise).
    if np.any(np.ptp(_moving_mean(first, smooth), axis=0) > 2 * thr):
        return 0

    def find_end(level: np.ndarray) -> int:
        dev = np.abs(_moving_mean(g, smooth) - level) > thr
        moving = dev.any(axis=1)
        p = max(1, int(round(persist_s / dt)))
        # first index where at least 80 % of the next p samples are moving
        mv = np.convolve(moving.astype(float), np.ones(p), mode="full")[p - 1 :] / p
        cand = np.flatnonzero(moving & (mv >= 0.8))
        if cand.size == 0:
            return n
        k = int(cand[0])
        # walk back to the start of the excursion: the per-sample deviation within 2 sigma.
        raw_dev = np.abs(g - level) > np.maximum(2.0 * sigma, 1.0)
        while k > 0 and raw_dev[k - 1].any():
            k -= 1
        return k

    end = find_end(ref)
    if end >= w:
        # refine the rest level over the whole static part (tolerates a slow bias drift)
        end = find_end(np.median(g[:end], axis=0))
    if ts[min(end, n - 1)] - ts[0] < min_static_s or end < w:
        return 0
    return int(end)
