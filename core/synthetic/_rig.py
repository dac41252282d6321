"""The synthetic rig: :class:`SyntheticRig` (a recording with its ground truth) and
:func:`make_rig`, which composes the motion, the IMU, VICON and the camera."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core import quaternion as quat
from core.calibration import Calibration, default_calibration
from core.data import Camera, RawImu, Trajectory, Vicon
from core.errors import DataError
from core.synthetic._camera import CameraEffects, camera_effects
from core.synthetic._frames import render_rig_frames
from core.synthetic._imu import ImuRecording, simulate_imu
from core.synthetic._motion import Motion, _make_motion
from core.synthetic._spec import RigSpec
from core.synthetic._vicon import simulate_vicon
from core.synthetic._worlds import world_for_seed


@dataclass(frozen=True)
class SyntheticRig:
    """A synthetic recording with its ground truth.

    Attributes:
        raw_imu: the IMU in course form (unix seconds, (N, 6) float counts, file order).
        vicon: VICON (M valid frames, NaN dropouts already removed; ``n_dropped`` of them).
        camera: camera frames (K, 240, 320, 3) uint8 at ``camera.ts``, or None.
        truth: true orientation at the IMU timestamps (wxyz body -> world).
        calibration: the calibration whose inverse produced the counts.
        gyro_bias_counts: (3,) true gyro zero-rate counts, body axis order.
        gyro_bias_rad_s: (3,) the same expressed in rad/s (0 if the bias equals the
            calibration's default).
        truth_gyro: (N, 3) true body angular velocity at the IMU times, rad/s.
        truth_acc: (N, 3) true specific force at the IMU times, g.
        gyro_saturated: (N, 3) bool, True where a gyro count was clipped.
        static_samples: IMU samples before the motion starts.
        static_s: seconds of the static start.
        vicon_raw_ts: (M0,) VICON timestamps as written (including the NaN frames).
        vicon_raw_rots: (M0, 3, 3) VICON rotations as written (NaN in dropouts).
        vicon_clock_offset_s: t_vicon = t_imu + offset (0 by default).
        world_image: name of the world image of the camera.
        seed: the seed.
        motion: the analytic motion (``motion.quat(t - t0)`` evaluates the truth anywhere).
        gyro_bias_drift: (N, 3) rad/s, the random-walk part of the gyro bias (body axes) on
            top of ``gyro_bias_rad_s``; zeros when ``gyro_bias_walk=0``.
        camera_time_offset_s: true ``time_offset`` of the camera, IMU clock minus camera clock
            (``-camera_delay_s``): a frame stamped ``t`` was taken at IMU time
            ``t + camera_time_offset_s`` (the middle of its exposure).
        R_body_cam: (3, 3) true camera -> body rotation the frames were rendered with.
        camera_effects: every camera effect (delay, misalignment, exposure, low-texture
            windows); set with or without camera frames.
    """

    raw_imu: RawImu
    vicon: Vicon
    camera: Camera | None
    truth: Trajectory
    calibration: Calibration
    gyro_bias_counts: np.ndarray
    gyro_bias_rad_s: np.ndarray
    truth_gyro: np.ndarray
    truth_acc: np.ndarray
    gyro_saturated: np.ndarray
    static_samples: int
    static_s: float
    vicon_raw_ts: np.ndarray
    vicon_raw_rots: np.ndarray
    vicon_clock_offset_s: float
    world_image: str
    seed: int
    motion: Motion = field(repr=False)
    gyro_bias_drift: np.ndarray | None = field(default=None, repr=False)
    camera_time_offset_s: float = 0.0
    R_body_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    camera_effects: CameraEffects = field(default_factory=CameraEffects)

    def orientation_at(self, ts: np.ndarray) -> np.ndarray:
        """True orientation (N, 4) wxyz at IMU-clock unix times ``ts``."""
        return self.motion.quat(np.asarray(ts, dtype=np.float64) - self.raw_imu.ts[0])

    def camera_rotations_at(self, cam_ts: np.ndarray) -> np.ndarray:
        """(K, 3, 3) true camera -> world rotations of frames stamped ``cam_ts`` (camera clock,
        unix s): ``R_world_body(cam_ts + camera_time_offset_s) @ R_body_cam`` (the middle of
        each exposure)."""
        q = self.orientation_at(np.asarray(cam_ts, dtype=np.float64) + self.camera_time_offset_s)
        return quat.to_matrix(q) @ self.R_body_cam

    def camera_trajectory(self) -> Trajectory:
        """The true camera orientation as a trajectory on the camera clock: at
        ``truth.ts - camera_time_offset_s``, quaternions (wxyz camera -> world)
        ``truth.quat * q(R_body_cam)``. Stitching the frames with it (time offset 0, identity
        camera rotation) places each frame at its true orientation (middle of the exposure)."""
        q_bc = quat.from_matrix(self.R_body_cam[None])
        q = quat.multiply(self.truth.quat, np.broadcast_to(q_bc, self.truth.quat.shape))
        return Trajectory(ts=self.truth.ts - self.camera_time_offset_s, quat=q)



def make_rig(
    seed: int = 0,
    *,
    duration_s: float = 40.0,
    rate_hz: float = 100.0,
    static_s: float = 3.0,
    yaw_sweep_deg: float = 400.0,
    tilt_deg: float = 30.0,
    saturation: bool = False,
    gyro_range_dps: float = 400.0,
    spin_peak_dps: float = 600.0,
    saturation_mode: str = "hold",
    hold_s: float = 0.3,
    with_camera: bool = True,
    camera_rate_hz: float = 17.0,
    camera_start_s: float = 3.0,
    world_image: str | None = None,
    camera_preset: str = "webcam",
    camera_delay_s: float | None = None,
    camera_misalignment_deg: float | None = None,
    camera_exposure_s: float | None = None,
    low_texture: bool | None = None,
    calibration: Calibration | None = None,
    gyro_noise_counts: float = 0.55,
    acc_noise_counts: float = 0.3,
    gyro_bias_offset_counts: float = 1.5,
    gyro_bias_walk: float = 1.5e-3,
    lin_acc: bool = True,
    vicon_rate_hz: float = 100.0,
    vicon_noise_deg: float = 0.05,
    vicon_dropouts: int = 3,
    vicon_clock_offset_s: float = 0.0,
    vicon_ts_jitter_s: float = 0.0,
    progress: bool = False,
) -> SyntheticRig:
    """Build a synthetic recording (deterministic per ``seed``; < 1 s without camera).

    The arguments are the fields of :class:`RigSpec` (documented there: seconds, Hz,
    degrees, counts). The motion, the IMU time base and noise, VICON and the frame stamps
    come from one stream seeded by ``seed`` in that order; the camera effects, the gyro bias
    walk, the held saturation counts and the pixel noise each have a stream of their own.
    """
    spec = RigSpec(**locals())  # every argument, by name
    if duration_s <= static_s + 1.0:
        raise DataError("synthetic", "duration_s must exceed static_s by at least 1 s")
    if rate_hz <= 0 or camera_rate_hz <= 0 or vicon_rate_hz <= 0:
        raise DataError("synthetic", "rates must be positive")
    effects = camera_effects(
        seed, camera_preset, delay_s=camera_delay_s, misalignment_deg=camera_misalignment_deg,
        exposure_s=camera_exposure_s, low_texture=low_texture,
        span_s=(max(camera_start_s, static_s + 1.0), spec.camera_end_s),
    )
    world_name = world_for_seed(seed) if world_image is None else world_image
    calib = default_calibration() if calibration is None else calibration
    rng = np.random.default_rng(seed)
    motion = _make_motion(
        rng, duration_s, static_s, yaw_sweep_deg, tilt_deg, saturation,
        math.radians(spin_peak_dps),
    )
    imu = simulate_imu(rng, motion, calib, spec)
    vicon = simulate_vicon(rng, motion, imu.t0, spec)
    camera = None
    if with_camera:
        camera = render_rig_frames(rng, motion, effects, imu.t0, world_name, spec)
    return _assemble(spec, calib, motion, effects, world_name, imu, vicon, camera)


def _assemble(
    spec: RigSpec, calib: Calibration, motion: Motion, effects: CameraEffects, world_name: str,
    imu: ImuRecording, vicon: tuple[Vicon, np.ndarray, np.ndarray], camera: Camera | None,
) -> SyntheticRig:
    """The :class:`SyntheticRig` of the parts (``vicon``: as :func:`simulate_vicon` returns)."""
    ts = imu.t0 + imu.t_rel
    gb = imu.gyro_bias_counts
    nominal_gb = np.asarray(calib.gyro_bias)
    vic, tv_written, Rv = vicon
    return SyntheticRig(
        raw_imu=RawImu(source=f"synthetic(seed={spec.seed})/imu", ts=ts, counts=imu.counts),
        vicon=vic,
        camera=camera,
        truth=Trajectory(ts=ts, quat=imu.truth_quat),
        calibration=calib,
        gyro_bias_counts=gb,
        gyro_bias_rad_s=(gb - nominal_gb) * np.asarray(calib.gyro_scale),
        truth_gyro=imu.truth_gyro,
        truth_acc=imu.truth_acc,
        gyro_saturated=imu.saturated,
        static_samples=int(np.searchsorted(imu.t_rel, spec.static_s)),
        static_s=float(spec.static_s),
        vicon_raw_ts=tv_written,
        vicon_raw_rots=Rv,
        vicon_clock_offset_s=float(spec.vicon_clock_offset_s),
        world_image=world_name,
        seed=int(spec.seed),
        motion=motion,
        gyro_bias_drift=imu.bias_drift,
        camera_time_offset_s=effects.time_offset_s,
        R_body_cam=effects.R_body_cam,
        camera_effects=effects,
    )
