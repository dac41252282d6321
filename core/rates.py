"""Angular rates against VICON and the IMU / VICON clock offset found by correlating them.

Shared by the calibration fit (:mod:`core.calibration`) and the evaluation
(:mod:`core.evaluation`), which both build on this module and not on each other.
Quaternions are ``(w, x, y, z)`` body -> world; rates are body-frame rad/s; times are seconds.
"""

from __future__ import annotations

import numpy as np

from core import quaternion as Q
from core.data import Vicon
from core.errors import DataError


def _dejitter(ts: np.ndarray, half: int = 4) -> np.ndarray:
    """De-jittered timestamps: local linear fit over 2 * half + 1 frames (in frame index).

    VICON stamps jitter by several ms around a regular 100 Hz. The fit is exact for a regular
    time base (also at the ends) and is done separately on each segment between gaps longer
    than 2.5 median steps (NaN dropouts), so a gap is never smeared into its neighbours.
    """
    ts = np.asarray(ts, dtype=np.float64)
    out = ts.copy()
    if ts.shape[0] < 3:
        return out
    d = np.diff(ts)
    cuts = np.flatnonzero(d > 2.5 * np.median(d)) + 1
    for seg in np.split(np.arange(ts.shape[0]), cuts):
        n = seg.shape[0]
        if n < 3:
            continue
        t = ts[seg]
        i = np.arange(n, dtype=np.float64)
        lo = np.clip(np.arange(n) - half, 0, n)
        hi = np.clip(np.arange(n) + half + 1, 0, n)

        def csum(x: np.ndarray) -> np.ndarray:
            return np.concatenate([[0.0], np.cumsum(x)])

        c1, ci, ct, cii, cit = (
            csum(np.ones(n)),
            csum(i),
            csum(t - t[0]),
            csum(i * i),
            csum(i * (t - t[0])),
        )
        s1, si, st = c1[hi] - c1[lo], ci[hi] - ci[lo], ct[hi] - ct[lo]
        sii, sit = cii[hi] - cii[lo], cit[hi] - cit[lo]
        den = s1 * sii - si * si
        slope = np.where(den > 0, (s1 * sit - si * st) / np.where(den > 0, den, 1.0), 0.0)
        icpt = (st - slope * si) / s1
        out[seg] = t[0] + icpt + slope * i
    return out


def clean_vicon(vicon: Vicon) -> tuple[np.ndarray, np.ndarray]:
    """Finite frames, sorted, with de-jittered timestamps -> (ts (M,), quat (M, 4))."""
    ts = np.asarray(vicon.ts, dtype=np.float64)
    R = np.asarray(vicon.rots, dtype=np.float64)
    ok = np.isfinite(ts) & np.isfinite(R).all(axis=(1, 2))
    ts, R = ts[ok], R[ok]
    order = np.argsort(ts, kind="stable")
    ts, R = ts[order], R[order]
    if ts.shape[0] < 20:
        raise DataError(vicon.source, "fewer than 20 valid VICON frames")
    tsm = _dejitter(ts)
    keep = np.concatenate([[True], np.diff(tsm) > 1e-6])
    q = Q.from_matrix(R[keep])
    # make the sequence sign-continuous
    flip = np.cumsum(np.concatenate([[0], (np.sum(q[1:] * q[:-1], axis=1) < 0).astype(int)])) % 2
    q = np.where(flip[:, None] == 1, -q, q)
    return tsm[keep], q


def vicon_body_rates(vicon: Vicon, *, span: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular velocity from VICON rotations, ``(ts (M',), omega (M', 3) rad/s)``.

    Central differences over ``2 * span`` frames (``rotvec(q_{k-s}^-1 q_{k+s}) / dt``) on
    de-jittered timestamps; NaN frames are skipped.
    """
    ts, q = clean_vicon(vicon)
    a, b = q[: -2 * span], q[2 * span :]
    w = Q.to_rotvec(Q.multiply(Q.conjugate(a), b)) / (ts[2 * span :] - ts[: -2 * span])[:, None]
    return ts[span:-span], w


def angular_rate_from_quat(ts: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular velocity (rad/s) between consecutive orientations.

    Returns ``(t_mid (N-1,), omega (N-1, 3))`` with ``omega_k = rotvec(q_k^-1 o q_{k+1}) / dt_k``
    at the midpoints ``t_mid``.
    """
    ts = np.asarray(ts, dtype=np.float64)
    quat = np.asarray(quat, dtype=np.float64)
    rel = Q.multiply(Q.conjugate(quat[:-1]), quat[1:])
    dt = np.diff(ts)
    omega = Q.to_rotvec(rel) / np.where(dt > 0, dt, np.nan)[:, None]
    return 0.5 * (ts[:-1] + ts[1:]), omega


def trusted_gyro_samples(gyro_saturated: np.ndarray | None, n: int) -> np.ndarray:
    """(n,) bool: IMU samples whose gyro reading is not saturated / held (all True when
    ``gyro_saturated`` (n, 3) is None)."""
    if gyro_saturated is None:
        return np.ones(n, bool)
    return ~np.asarray(gyro_saturated, dtype=bool).reshape(n, -1).any(axis=1)


def estimate_clock_offset(
    ts: np.ndarray,
    quat_or_gyro: np.ndarray,
    vicon: Vicon,
    *,
    max_offset_s: float = 0.5,
    rate_hz: float = 200.0,
    span: int = 4,
    valid: np.ndarray | None = None,
) -> float:
    """Clock offset (seconds, VICON clock minus estimate clock) by cross-correlating rates.

    The angular-rate magnitude of the IMU side (``quat_or_gyro`` is either the (N, 4) estimate
    or the (N, 3) gyro in rad/s, both at ``ts``) and of VICON (central differences over
    ``2 * span`` frames, :func:`vicon_body_rates`; the IMU side is smoothed
    over the same time span) are resampled on a common ``rate_hz`` grid; the lag within
    ``+-max_offset_s`` seconds that maximises their normalised correlation is returned (parabolic
    sub-sample refinement). The result can be passed as ``clock_offset`` to
    :func:`core.evaluation.evaluate_vicon`; it is not applied by default.

    ``valid`` (N,) bool marks the IMU samples whose rate can be trusted (e.g.
    ``~samples.gyro_saturated.any(axis=1)``): times within the smoothing window of an invalid
    sample are left out of the correlation. A saturated spin has no counterpart in the gyro
    (it reads a held value) while VICON sees it, which otherwise pulls the offset by a
    large fraction of the spin's length.
    """
    ts = np.asarray(ts, dtype=np.float64)
    x = np.asarray(quat_or_gyro, dtype=np.float64)
    ok = np.ones(ts.shape[0], bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != ts.shape:
        raise DataError("estimate", f"valid has shape {ok.shape}, expected {ts.shape}")
    if x.shape[-1] == 4:
        t_imu, w_imu = angular_rate_from_quat(ts, x)
        ok = ok[:-1] & ok[1:]
    elif x.shape[-1] == 3:
        t_imu, w_imu = ts, x
    else:
        raise DataError("estimate", f"expected (N, 4) quaternions or (N, 3) rates, got {x.shape}")
    t_vic, w_vic = vicon_body_rates(vicon, span=span)  # central differences, NaN frames skipped
    m_vic = np.linalg.norm(w_vic, axis=1)
    good = np.isfinite(m_vic)
    t_vic, m_vic = t_vic[good], m_vic[good]
    if t_vic.shape[0] < 3:
        raise DataError(vicon.source, "too few valid VICON frames to estimate a clock offset")
    # smooth the IMU side over the same time span as the VICON central difference
    m_imu = np.linalg.norm(w_imu, axis=1)
    win = 2.0 * span * float(np.median(np.diff(t_vic)))
    k = 2 * int(round(0.5 * win / float(np.median(np.diff(t_imu))))) + 1  # odd: no shift
    m_imu = np.convolve(m_imu, np.ones(k) / k, mode="same")
    # a time is usable when no invalid sample lies within the smoothing window around it
    bad = np.convolve((~ok).astype(np.float64), np.ones(k), mode="same") > 0
    lo, hi = max(t_imu[0], t_vic[0]), min(t_imu[-1], t_vic[-1])
    if hi - lo <= 2.0 * max_offset_s:
        raise DataError(vicon.source, "IMU and VICON overlap too short to estimate a clock offset")
    dt = 1.0 / rate_hz
    grid = np.arange(lo, hi, dt)
    use = ~bad[np.clip(np.searchsorted(t_imu, grid), 0, t_imu.shape[0] - 1)]
    if np.count_nonzero(use) < 3:
        raise DataError("estimate", "too few trustworthy IMU samples to estimate a clock offset")
    a = np.interp(grid, t_imu, m_imu)
    b = np.interp(grid, t_vic, m_vic)
    a = np.where(use, a - a[use].mean(), 0.0)
    b = b - b.mean()
    return _best_lag(a, b, use.astype(np.float64), int(round(max_offset_s * rate_hz))) * dt


def _best_lag(a: np.ndarray, b: np.ndarray, w: np.ndarray, max_lag: int) -> float:
    """The lag (grid steps, sub-sample) within ``+-max_lag`` maximising the normalised
    correlation of ``a`` (zero where ``w`` is 0) with ``b`` shifted by the lag; only the
    times with weight ``w`` take part."""
    lags = np.arange(-max_lag, max_lag + 1)
    n = a.shape[0]
    score = np.empty(lags.shape[0])
    for i, lag in enumerate(lags):
        # b at grid + lag compared with a at grid
        if lag >= 0:
            aa, bb, ww = a[: n - lag], b[lag:], w[: n - lag]
        else:
            aa, bb, ww = a[-lag:], b[: n + lag], w[-lag:]
        den = np.sqrt(np.sum(aa * aa) * np.sum(ww * bb * bb))
        score[i] = np.sum(aa * bb) / den if den > 0 else -np.inf
    k = int(np.argmax(score))
    frac = 0.0
    if 0 < k < lags.shape[0] - 1 and np.all(np.isfinite(score[k - 1 : k + 2])):
        y0, y1, y2 = score[k - 1], score[k], score[k + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    return float(lags[k] + frac)
