"""Small synthetic webcam rigs for the core.vision tests (delay, misalignment, drift).

The frames are re-rendered from the rig's true motion with a camera delay (a frame stamped
``t`` was taken at IMU time ``t - delay``: true ``time_offset = -delay``) and a fixed
camera-to-body rotation; the IMU-only estimate is the smoother (``gyro_delay=0``, the rig's
gyro has no delay) on samples with an optional added yaw-rate bias (drift).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from core import quaternion as quat
from core.calibration import calibrate
from core.data import Camera, ImuSamples
from core.estimators import estimate
from core.initial import initial_orientation
from core.panorama.render import render_camera_frames
from core.synthetic import load_world_image, make_rig


@dataclass(frozen=True)
class VisionRig:
    samples: ImuSamples
    q0: np.ndarray
    imu_quat: np.ndarray
    camera: Camera
    truth_ts: np.ndarray
    truth_quat: np.ndarray
    R_body_cam: np.ndarray
    time_offset_s: float
    world: str


def yaw_mae_deg(q: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(yaw MAE, max of roll/pitch MAE) in degrees."""
    e = np.degrees(quat.to_euler_zyx(q) - quat.to_euler_zyx(truth))
    e = (e + 180.0) % 360.0 - 180.0
    m = np.abs(e).mean(axis=0)
    return float(m[2]), float(max(m[0], m[1]))


@lru_cache(maxsize=8)
def vision_rig(seed: int = 0, duration_s: float = 9.0, delay_s: float = 0.04,
               misalignment_deg: float = 1.5, world: str = "st_fagans_interior_1k.jpg",
               yaw_bias_dps: float = 0.0, yaw_sweep_deg: float = 400.0,
               saturation: bool = False) -> VisionRig:
    rig = make_rig(seed, duration_s=duration_s, static_s=2.0, camera_start_s=2.0,
                   with_camera=False, yaw_sweep_deg=yaw_sweep_deg, gyro_bias_walk=0.0,
                   saturation=saturation)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    if yaw_bias_dps:
        gyro = samples.gyro.copy()
        moving = np.arange(len(samples)) >= samples.static_end
        gyro[moving, 2] += np.radians(yaw_bias_dps)
        samples = ImuSamples(samples.source, samples.ts, gyro, samples.acc,
                             samples.gyro_saturated, samples.static_end)
    q0 = initial_orientation(samples)
    imu = estimate(samples, "smoother", q0=q0, gyro_delay=0.0).quat
    rng = np.random.default_rng(seed + 5)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_bc = quat.to_matrix(quat.from_rotvec(axis * np.radians(misalignment_deg)))
    t0 = rig.raw_imu.ts[0]
    cam_ts = t0 + np.arange(2.0, duration_s - 0.3, 1.0 / 17.0)
    R_b = quat.to_matrix(rig.orientation_at(cam_ts - delay_s))
    frames = render_camera_frames(load_world_image(world), R_b @ R_bc, rng=seed)
    return VisionRig(samples=samples, q0=q0, imu_quat=imu,
                     camera=Camera(f"synthetic(seed={seed})/cam", cam_ts, frames),
                     truth_ts=rig.truth.ts, truth_quat=rig.truth.quat, R_body_cam=R_bc,
                     time_offset_s=-delay_s, world=world)
