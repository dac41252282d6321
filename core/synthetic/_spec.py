"""The parameters of a synthetic rig, documented in one place (:func:`make_rig` takes them as
keyword arguments with their defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from core.calibration import Calibration


@dataclass(frozen=True)
class RigSpec:
    """Everything :func:`core.synthetic.make_rig` is told (its arguments, same names and units).

    Attributes:
        seed: random seed (trajectory shape, noise, biases, dropouts, time steps).
        duration_s: IMU recording length, seconds.
        rate_hz: mean IMU rate; time steps are uniform in [0.6, 1.4] / rate_hz (6-14 ms).
        static_s: seconds at rest (level, yaw 0) at the start.
        yaw_sweep_deg: total yaw turned after the static start (>= 360 for a full panorama).
        tilt_deg: scale of the roll / pitch excursions (about +-tilt_deg).
        saturation: add a fast yaw spin burst (``spin_peak_dps``) beyond the gyro range.
        gyro_range_dps: gyro amplifier range; counts beyond zero-rate +- this are clipped.
        saturation_mode: what the gyro outputs while over range: ``"hold"`` (default, as in
            the shared sets 1, 2, 4, 5: all three channels freeze near zero-rate +
            ``HOLD_OFFSET_COUNTS`` for the over-range time plus ``hold_s``) or ``"clip"``
            (each channel clipped at its range, a plateau at the rail).
        with_camera: render camera frames (needs :mod:`core.panorama.render`).
        camera_rate_hz: camera frame rate; frames start ``camera_start_s`` after the IMU.
        world_image: world panorama (see :func:`load_world_image`); None = per seed
            (:func:`world_for_seed`; seed 0: :data:`DEFAULT_WORLD`).
        camera_preset: ``"webcam"`` (default: realistic effects drawn per seed, see
            :func:`camera_effects`) or ``"ideal"`` (none: frames at the stamps' true
            orientation, identity ``R_body_cam``, no blur). The four arguments below override
            single effects (None = the preset's). The preset never changes the IMU, VICON or
            the frame stamps.
        camera_delay_s: the camera stamps frames late by this (s); true time offset = -delay.
        camera_misalignment_deg: angle of the fixed ``R_body_cam`` (random axis per seed).
        camera_exposure_s: exposure time (s) for the motion blur (0 = none).
        low_texture: add the defocused / dark low-texture windows.
        calibration: calibration whose inverse makes the counts (default: the shipped one).
        gyro_noise_counts, acc_noise_counts: white noise std in counts (before rounding).
        gyro_bias_offset_counts: the true gyro bias differs from the calibration's default
            by U(-x, x) counts per axis.
        gyro_bias_walk: gyro bias instability, rad/s/sqrt(s): on top of the constant bias the
            zero-rate output wanders as a random walk starting at 0 at the first sample (so
            the static-start bias estimate is right at first and slowly goes stale, as on a
            real MEMS gyro; ~0.3 deg/s after 40 s at the default, enough to make plain
            integration drift by a few degrees). 0 = constant bias.
        lin_acc: add small linear accelerations (+-0.01-0.03 g) while moving.
        vicon_rate_hz, vicon_noise_deg: VICON rate and rotation noise (deg, per axis std).
        vicon_dropouts: number of short NaN runs (2-12 frames) in VICON.
        vicon_clock_offset_s: t_vicon = t_imu + offset in the written VICON timestamps.
        vicon_ts_jitter_s: uniform +- jitter of the VICON timestamps (the real files show
            several ms); frames themselves stay regular.
        progress: show a progress bar while rendering the camera frames.
    """

    seed: int
    duration_s: float
    rate_hz: float
    static_s: float
    yaw_sweep_deg: float
    tilt_deg: float
    saturation: bool
    gyro_range_dps: float
    spin_peak_dps: float
    saturation_mode: str
    hold_s: float
    with_camera: bool
    camera_rate_hz: float
    camera_start_s: float
    world_image: str | None
    camera_preset: str
    camera_delay_s: float | None
    camera_misalignment_deg: float | None
    camera_exposure_s: float | None
    low_texture: bool | None
    calibration: Calibration | None
    gyro_noise_counts: float
    acc_noise_counts: float
    gyro_bias_offset_counts: float
    gyro_bias_walk: float
    lin_acc: bool
    vicon_rate_hz: float
    vicon_noise_deg: float
    vicon_dropouts: int
    vicon_clock_offset_s: float
    vicon_ts_jitter_s: float
    progress: bool

    @property
    def camera_end_s(self) -> float:
        """Camera frames are stamped before this (s after the first IMU sample)."""
        return self.duration_s - 0.2
