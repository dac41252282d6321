"""Typed containers passed between the core modules (loaders -> calibration -> estimators).

All arrays are numpy; timestamps are float64 seconds (unix time for the course files, kept as
given; compute with ``ts - ts[0]``). Quaternions are ``(w, x, y, z)`` body -> world.
The containers are frozen dataclasses; constructors do *not* validate (the loaders in
:mod:`core.io` do), so build them through the loaders or :mod:`core.synthetic`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Names of the six raw IMU channels in the course's (7, N) file layout (rows 1-6).
RAW_CHANNELS: tuple[str, ...] = ("Ax", "Ay", "Az", "Wx", "Wy", "Wz")


@dataclass(frozen=True)
class RawImu:
    """Uncalibrated IMU recording in the course format.

    Attributes:
        source: file the data came from (for error messages), or a description.
        ts: (N,) float64 seconds, strictly increasing.
        counts: (N, 6) float64 raw 10-bit ADC counts in *file* channel order
            (nominally Ax, Ay, Az, Wx, Wy, Wz; the real order/signs are found by calibration).
    """

    source: str
    ts: np.ndarray
    counts: np.ndarray


@dataclass(frozen=True)
class ImuSamples:
    """Calibrated IMU samples in the body frame (x forward, y left, z up).

    Attributes:
        source: where the samples came from.
        ts: (N,) float64 seconds, strictly increasing.
        gyro: (N, 3) float64 angular velocity, rad/s, body frame.
        acc: (N, 3) float64 specific force in g, body frame (+1 g on the up axis at rest).
        gyro_saturated: (N, 3) bool, True where the gyro channel was at its clip level.
        static_end: number of samples of the initial static period (0 if none was found).
    """

    source: str
    ts: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    gyro_saturated: np.ndarray | None = None
    static_end: int = 0

    def __len__(self) -> int:
        return int(self.ts.shape[0])

    @property
    def dt(self) -> np.ndarray:
        """(N-1,) time steps tau_t in seconds (jittering on the course rig)."""
        return np.diff(self.ts)


@dataclass(frozen=True)
class Vicon:
    """Reference orientations (VICON or any motion capture).

    Attributes:
        source: file name.
        ts: (M,) float64 seconds, strictly increasing, only valid (non-NaN) frames.
        rots: (M, 3, 3) float64 rotation matrices body -> world.
        n_dropped: number of NaN / invalid frames removed at load.
    """

    source: str
    ts: np.ndarray
    rots: np.ndarray
    n_dropped: int = 0

    def __len__(self) -> int:
        return int(self.ts.shape[0])


@dataclass(frozen=True)
class Camera:
    """Camera frames.

    Attributes:
        source: file name.
        ts: (K,) float64 seconds, strictly increasing.
        frames: (K, H, W, 3) uint8 RGB; usually a zero-copy view of the course's (H, W, 3, K)
            array, so index frame by frame and do not copy the whole stack.
    """

    source: str
    ts: np.ndarray
    frames: np.ndarray

    def __len__(self) -> int:
        return int(self.ts.shape[0])


@dataclass(frozen=True)
class Trajectory:
    """An orientation trajectory.

    Attributes:
        ts: (N,) float64 seconds.
        quat: (N, 4) float64 unit quaternions (w, x, y, z), body -> world.
    """

    ts: np.ndarray
    quat: np.ndarray

    def __len__(self) -> int:
        return int(self.ts.shape[0])


@dataclass(frozen=True)
class BroadTrial:
    """One trial of the BROAD benchmark, already in this project's units.

    Attributes:
        source: file name.
        samples: calibrated IMU samples (gyro rad/s, acc converted from m/s^2 to g).
        ref_quat: (N, 4) reference orientation sensor -> ENU (w, x, y, z); NaN rows = dropouts.
        movement: (N,) bool, True in the movement phases (the only samples that are scored).
        rate_hz: sampling rate.
    """

    source: str
    samples: ImuSamples
    ref_quat: np.ndarray
    movement: np.ndarray
    rate_hz: float
    info: str = field(default="")
