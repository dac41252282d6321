"""The rig's VICON: regular frames of the true rotation (body -> world) with small noise,
a few short NaN dropout runs, a clock offset and optional timestamp jitter."""

from __future__ import annotations

import math

import numpy as np

from core import quaternion as quat
from core.data import Vicon
from core.synthetic._motion import Motion
from core.synthetic._spec import RigSpec


def simulate_vicon(
    rng: np.random.Generator, motion: Motion, t0: float, spec: RigSpec
) -> tuple[Vicon, np.ndarray, np.ndarray]:
    """VICON at ``vicon_rate_hz`` starting / stopping up to 0.4 s before / after the IMU.

    Rotations body -> world with ``vicon_noise_deg`` per-axis noise, ``vicon_dropouts`` NaN
    runs of 2-12 frames after ``static_s + 1`` s, stamps ``t0 + t + vicon_clock_offset_s``
    (unix s) with optional ``vicon_ts_jitter_s`` jitter. Returns the valid frames as a
    :class:`Vicon`, and the stamps (M0,) and rotations (M0, 3, 3) as written (NaN dropouts).
    """
    v_start = rng.uniform(-0.4, 0.4)
    v_stop = spec.duration_s + rng.uniform(-0.4, 0.4)
    tv_true = v_start + np.arange(0.0, v_stop - v_start, 1.0 / spec.vicon_rate_hz)
    qv = motion.quat(tv_true)
    if spec.vicon_noise_deg > 0:
        noise = rng.normal(0, math.radians(spec.vicon_noise_deg), (tv_true.shape[0], 3))
        qv = quat.multiply(qv, quat.from_rotvec(noise))
    Rv = quat.to_matrix(qv)
    valid = _dropout_mask(rng, tv_true, spec.static_s + 1.0, spec.vicon_dropouts)
    Rv[~valid] = np.nan
    tv_written = t0 + tv_true + spec.vicon_clock_offset_s
    jitter = spec.vicon_ts_jitter_s
    if jitter > 0:
        tv_written = tv_written + rng.uniform(-jitter, jitter, tv_written.shape[0])
        # sorted (the association frame <-> stamp shifts by a few ms, as in the real files),
        # ties broken so the stamps stay strictly increasing
        tv_written = np.sort(tv_written) + np.arange(tv_written.shape[0]) * 1e-7
    vicon = Vicon(
        source=f"synthetic(seed={spec.seed})/vicon",
        ts=tv_written[valid],
        rots=Rv[valid],
        n_dropped=int((~valid).sum()),
    )
    return vicon, tv_written, Rv


def _dropout_mask(
    rng: np.random.Generator, tv: np.ndarray, after_s: float, n_dropouts: int
) -> np.ndarray:
    """(M,) bool, False in ``n_dropouts`` runs of 2-12 frames starting after ``after_s``."""
    valid = np.ones(tv.shape[0], bool)
    lo_i = int(np.searchsorted(tv, after_s))
    for _ in range(n_dropouts):
        if tv.shape[0] - lo_i < 20:
            break
        a = int(rng.integers(lo_i, tv.shape[0] - 15))
        valid[a : a + int(rng.integers(2, 13))] = False
    return valid
