"""Plain gyro integration (dead reckoning): the motion model without any correction.

``q_{t+1} = q_t o exp([0, tau_t w_t / 2])`` with the real, jittering ``tau_t = ts[t+1] - ts[t]``
(seconds) and the gyro sample ``w_t`` (rad/s, body frame) taken at the *start* of the interval
(a forward-Euler / zero-order hold on the angular velocity; the same convention as the motion
term of :mod:`core.cost`). Quaternions are wxyz, body -> world.

The product is associative, so ``q_t = q_0 o d_0 o ... o d_{t-1}`` is computed as a blocked
prefix product (vectorised numpy, float64) instead of a Python loop over samples.
"""

from __future__ import annotations

import numpy as np

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError


def prefix_product(d: np.ndarray) -> np.ndarray:
    """Inclusive prefix Hamilton products ``P_t = d_0 o d_1 o ... o d_t`` of (M, 4) quaternions.

    Two-level blocked scan in float64: the sequence is cut into ~sqrt(M) blocks, prefixes are
    run inside all blocks at once (one vectorised product per in-block position), then the block
    totals are scanned (recursively) and applied. O(M) products, O(sqrt M) Python steps.
    """
    d = np.asarray(d, dtype=np.float64)
    m = d.shape[0]
    if m <= 64:
        p = d.copy()
        for t in range(1, m):
            p[t] = quat.multiply(p[t - 1], p[t])
        return p
    b = int(np.ceil(np.sqrt(m)))
    k = -(-m // b)
    blocks = np.tile(quat.identity(), (k * b, 1))
    blocks[:m] = d
    blocks = blocks.reshape(k, b, 4)
    for j in range(1, b):
        blocks[:, j] = quat.multiply(blocks[:, j - 1], blocks[:, j])
    totals = prefix_product(blocks[:, -1])  # inclusive prefix of the block totals
    offsets = np.concatenate([quat.identity((1,)), totals[:-1]], axis=0)
    return quat.multiply(offsets[:, None, :], blocks).reshape(k * b, 4)[:m]


def integrate_gyro(ts: np.ndarray, gyro: np.ndarray, q0: np.ndarray | None = None) -> np.ndarray:
    """Integrate angular velocity into orientations.

    Args:
        ts: (N,) seconds, strictly increasing.
        gyro: (N, 3) rad/s, body frame (the last sample is not used: it starts no interval).
        q0: (4,) initial orientation wxyz body -> world (default identity); normalised.

    Returns:
        (N, 4) float64 unit quaternions, row 0 = ``q0``.
    """
    ts = np.asarray(ts, dtype=np.float64)
    gyro = np.asarray(gyro, dtype=np.float64)
    n = ts.shape[0]
    if ts.ndim != 1 or gyro.shape != (n, 3):
        raise DataError(None, f"integrate: need ts (N,) and gyro (N, 3); got {ts.shape}, "
                        f"{gyro.shape}")
    q0 = quat.identity() if q0 is None else np.asarray(q0, dtype=np.float64).reshape(4)
    norm = np.linalg.norm(q0)
    if not np.isfinite(norm) or norm == 0:
        raise DataError(None, f"integrate: invalid initial quaternion {q0}")
    q0 = q0 / norm
    out = np.empty((n, 4))
    if n == 0:
        return out
    out[0] = q0
    if n > 1:
        d = quat.from_rotvec(np.diff(ts)[:, None] * gyro[:-1])
        out[1:] = quat.multiply(q0, prefix_product(d))
    return quat.normalize(out)


def integrate(samples: ImuSamples, q0: np.ndarray | None = None) -> np.ndarray:
    """Plain integration of calibrated samples (see :func:`integrate_gyro`); (N, 4) float64."""
    return integrate_gyro(samples.ts, samples.gyro, q0)
