"""The analytic ground-truth motion of the rig: a smooth hand-rotated trajectory.

Level and at rest for ``static_s`` seconds, then a yaw sweep with roll / pitch excursions
(sums of sinusoids under smooth envelopes, so the angular velocity is smooth), an optional
fast yaw spin burst, and small linear accelerations. Times are seconds relative to the first
IMU sample; quaternions wxyz body -> world; ZYX Euler angles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core import quaternion as quat

# --------------------------------------------------------------------------------------------
# Motion


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


@dataclass(frozen=True)
class Motion:
    """The analytic ground-truth motion (times in seconds relative to the first IMU sample).

    Roll and pitch are sums of sinusoids under a smooth envelope; yaw is the integral of a
    positive, smoothly ramped rate (plus an optional fast spin burst that saturates the gyro).
    """

    static_s: float
    yaw_base: float  # rad/s
    yaw_terms: tuple[tuple[float, float, float], ...]  # (amp rad/s, freq Hz, phase)
    roll_terms: tuple[tuple[float, float, float], ...]  # (amp rad, freq Hz, phase)
    pitch_terms: tuple[tuple[float, float, float], ...]
    acc_terms: tuple[tuple[float, float, float, int], ...]  # (amp g, freq, phase, world axis)
    spin: tuple[float, float, float] | None  # (centre s, width s, peak rad/s) yaw burst
    ramp_s: float = 0.25
    envelope_s: float = 2.0
    grid_dt: float = 1e-3
    t_end: float = 0.0
    _yaw_grid: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        """d yaw / dt in rad/s."""
        t = np.asarray(t, dtype=np.float64)
        u = t - self.static_s
        r = np.full_like(t, self.yaw_base)
        for a, f, ph in self.yaw_terms:
            r = r + a * np.sin(2 * math.pi * f * u + ph)
        r = r * _smoothstep(u / self.ramp_s)
        if self.spin is not None:
            c, w, peak = self.spin
            r = r + peak * np.exp(-0.5 * ((t - c) / w) ** 2)
        return r

    def _sines(self, t: np.ndarray, terms: tuple[tuple[float, float, float], ...]) -> np.ndarray:
        u = np.asarray(t, dtype=np.float64) - self.static_s
        s = np.zeros_like(u)
        for a, f, ph in terms:
            s = s + a * (np.sin(2 * math.pi * f * u + ph) - math.sin(ph))
        return s * _smootherstep(u / self.envelope_s)

    def yaw(self, t: np.ndarray) -> np.ndarray:
        """Yaw (rad), the integral of :meth:`yaw_rate` from 0 (a fine-grid integral)."""
        t = np.asarray(t, dtype=np.float64)
        g = self._yaw_grid
        i = np.clip(np.floor(t / self.grid_dt).astype(np.int64), 0, g.shape[0] - 1)
        t0 = i * self.grid_dt
        tt = np.maximum(t, 0.0)
        # midpoint rule on the partial step (error ~ dt^3 * yaw''' / 24 per step)
        return g[i] + (tt - t0) * self.yaw_rate(0.5 * (t0 + tt))

    def rpy(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) ZYX Euler angles (roll, pitch, yaw) in radians."""
        t = np.asarray(t, dtype=np.float64)
        return np.stack(
            [self._sines(t, self.roll_terms), self._sines(t, self.pitch_terms), self.yaw(t)], -1
        )

    def quat(self, t: np.ndarray) -> np.ndarray:
        """(N, 4) orientation wxyz body -> world."""
        return quat.from_euler_zyx(self.rpy(t))

    def omega_body(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) body-frame angular velocity in rad/s (exact ZYX kinematics)."""
        t = np.asarray(t, dtype=np.float64)
        h = 1e-5
        rp = (self.rpy(t + h)[:, :2] - self.rpy(t - h)[:, :2]) / (2 * h)
        roll, pitch = self._sines(t, self.roll_terms), self._sines(t, self.pitch_terms)
        droll, dpitch, dyaw = rp[:, 0], rp[:, 1], self.yaw_rate(t)
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        return np.stack(
            [droll - dyaw * sp, dpitch * cr + dyaw * sr * cp, -dpitch * sr + dyaw * cr * cp], -1
        )

    def lin_acc_world(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) linear acceleration of the IMU in the world frame, g."""
        t = np.asarray(t, dtype=np.float64)
        u = t - self.static_s
        a = np.zeros((t.shape[0], 3))
        env = _smootherstep(u / self.envelope_s)
        for amp, f, ph, ax in self.acc_terms:
            a[:, ax] += amp * np.sin(2 * math.pi * f * u + ph) * env
        return a


def _make_motion(
    rng: np.random.Generator,
    duration_s: float,
    static_s: float,
    yaw_sweep_deg: float,
    tilt_deg: float,
    saturation: bool,
    spin_peak_rad_s: float,
) -> Motion:
    t_motion = max(duration_s - static_s, 1.0)

    def terms(amps_deg: list[float], freqs: list[float]) -> tuple[tuple[float, float, float], ...]:
        return tuple(
            (
                math.radians(a) * rng.uniform(0.8, 1.2),
                f * rng.uniform(0.8, 1.25),
                rng.uniform(0, 2 * math.pi),
            )
            for a, f in zip(amps_deg, freqs, strict=True)
        )

    k = tilt_deg / 30.0
    roll = terms([18 * k, 8 * k, 3 * k], [0.09, 0.27, 0.6])
    pitch = terms([20 * k, 9 * k, 3 * k], [0.07, 0.21, 0.5])
    base = math.radians(yaw_sweep_deg) / t_motion
    yaw_terms = (
        (0.5 * base, rng.uniform(0.05, 0.09), rng.uniform(0, 2 * math.pi)),
        (0.3 * base, rng.uniform(0.2, 0.35), rng.uniform(0, 2 * math.pi)),
    )
    acc_terms = tuple(
        (rng.uniform(0.01, 0.03), rng.uniform(0.4, 1.5), rng.uniform(0, 2 * math.pi), ax)
        for ax in (0, 1, 2)
    )
    spin = None
    if saturation:
        spin = (static_s + 0.55 * t_motion, 0.12, spin_peak_rad_s)
    m = Motion(
        static_s=static_s,
        yaw_base=base,
        yaw_terms=yaw_terms,
        roll_terms=roll,
        pitch_terms=pitch,
        acc_terms=acc_terms,
        spin=spin,
    )
    # yaw on a fine grid from t = 0 by the midpoint rule, the same rule Motion.yaw uses on the
    # partial step, so yaw(t) is continuous at the grid nodes
    n = int(math.ceil((duration_s + 2.0) / m.grid_dt)) + 2
    r = m.yaw_rate((np.arange(n - 1) + 0.5) * m.grid_dt)
    yaw = np.concatenate([[0.0], np.cumsum(r * m.grid_dt)])
    object.__setattr__(m, "_yaw_grid", yaw)
    object.__setattr__(m, "t_end", float(duration_s))
    return m

