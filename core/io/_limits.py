"""Input size limits (from the environment at each load) and the tolerances of the loaders."""

from __future__ import annotations

from dataclasses import dataclass

from core.safe_pickle import (
    DEFAULT_MAX_FILE_BYTES,
    env_limit,
    max_file_bytes,
)

MAX_IMU_SAMPLES_ENV = "IMU_PANORAMA_MAX_IMU_SAMPLES"
#: Default largest number of IMU samples (5 million, about 14 h at 100 Hz).
DEFAULT_MAX_IMU_SAMPLES = 5_000_000
#: Environment variable: largest number of camera frames accepted.
MAX_CAMERA_FRAMES_ENV = "IMU_PANORAMA_MAX_CAMERA_FRAMES"
#: Default largest number of camera frames.
DEFAULT_MAX_CAMERA_FRAMES = 20_000
#: m/s^2 per g used to convert BROAD accelerations to g (BROAD reads ~9.81-9.9 m/s^2 at rest).
BROAD_GRAVITY = 9.81
#: Largest ``max |R^T R - I|`` for a VICON matrix to count as a rotation.
ROTATION_TOLERANCE = 1e-3
#: Largest ``| |q| - 1 |`` accepted in a saved trajectory / BROAD reference (then renormalised).
UNIT_NORM_TOLERANCE = 1e-5
#: Largest ``|t|`` accepted for a timestamp, in seconds (about the year 5138 in unix time);
#: larger values are almost always milli/micro/nanoseconds.
MAX_ABS_TIME = 1e11
#: Largest number of arrays in an ``.npz`` input.
MAX_NPZ_MEMBERS = 64


@dataclass(frozen=True)
class Limits:
    """Input size limits, read from the environment at each load.

    Attributes:
        max_file_bytes: largest input file in bytes (``$IMU_PANORAMA_MAX_FILE_BYTES``,
            default 2 GiB); also bounds the uncompressed size of an ``.npz``.
        max_imu_samples: largest N of an IMU / VICON / BROAD recording
            (``$IMU_PANORAMA_MAX_IMU_SAMPLES``, default 5,000,000).
        max_camera_frames: largest K of a camera file (``$IMU_PANORAMA_MAX_CAMERA_FRAMES``,
            default 20,000).
    """

    max_file_bytes: int = DEFAULT_MAX_FILE_BYTES
    max_imu_samples: int = DEFAULT_MAX_IMU_SAMPLES
    max_camera_frames: int = DEFAULT_MAX_CAMERA_FRAMES

    @classmethod
    def from_env(cls) -> Limits:
        """The limits in force now (environment variables over the defaults)."""
        return cls(
            max_file_bytes=max_file_bytes(),
            max_imu_samples=env_limit(MAX_IMU_SAMPLES_ENV, DEFAULT_MAX_IMU_SAMPLES),
            max_camera_frames=env_limit(MAX_CAMERA_FRAMES_ENV, DEFAULT_MAX_CAMERA_FRAMES),
        )
