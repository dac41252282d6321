"""The synthetic rig: a known, smooth hand-rotated trajectory and what the course's sensors see.

:func:`make_rig` builds, deterministically per seed and with no download:

* a ground-truth orientation (body -> world, wxyz): level and at rest for ``static_s``
  seconds, then a yaw sweep of ``yaw_sweep_deg`` (default 400 deg, so a camera on body +x
  paints a full panorama) with roll / pitch excursions of about +-30 deg (sums of sinusoids
  under smooth envelopes, so the angular velocity is smooth);
* raw IMU counts in the course's (7, N) layout through the *inverse* of a calibration (channel
  order, signs, scales, accelerometer bias; a constant gyro bias near the calibration's), with
  white noise like the real sets' static noise, 10-bit quantisation and clipping (channels with
  a negative bias live in the sign-flipped range -1023..0, like the shared copies' ax, ay),
  jittering 6-14 ms time steps, a unix-like start time, optional gyro saturation;
* VICON at 100 Hz (rotations body -> world, small noise, a few short NaN dropout runs,
  starting slightly before / after the IMU);
* camera frames at ``camera_rate_hz`` rendered from an equirectangular world image (one of the
  CC0 Poly Haven panoramas shipped inside the viser wheel) with
  :func:`core.panorama.render.render_camera_frames`, with what a hand-held webcam adds (see
  :class:`CameraEffects`; ``camera_preset="webcam"`` draws them per seed, ``"ideal"`` has
  none): a camera-IMU delay (frames stamped late), a small fixed camera-body misalignment
  ``R_body_cam``, motion blur over the exposure time and stretches of low texture (defocused /
  dark views).

:func:`write_rig` writes the course layout (``imu/imuRawN.p``, ``vicon/viconRotN.p``,
``cam/camN.p``) with plain pickles the project's safe loader reads back.

Conventions: quaternions wxyz body -> world; body x forward (camera axis), y left, z up; world
z up; the accelerometer reads ``R^T (e3 + a_lin)`` in g (+1 g on the up axis at rest).

Layout (each module one job; every name is re-exported here, import from ``core.synthetic``):
``_worlds`` the world images, ``_motion`` the analytic :class:`Motion`, ``_spec`` the
documented parameters (:class:`RigSpec`), ``_imu`` counts through the inverse calibration,
``_vicon`` the VICON frames, ``_camera`` the webcam effects (:class:`CameraEffects`,
:func:`camera_effects`), ``_frames`` rendering the frames with them, ``_rig``
:class:`SyntheticRig` and :func:`make_rig`, ``_write`` the course layout on disk.
"""

from core.synthetic._camera import (
    CAMERA_PRESETS,
    DARK_NOISE,
    DARK_SMEAR_PX,
    LOW_TEXTURE_RAMP_S,
    CameraEffects,
    camera_effects,
)
from core.synthetic._frames import BLUR_MAX_SAMPLES, BLUR_SPACING_PX, _exposure_rotations
from core.synthetic._imu import HOLD_OFFSET_COUNTS, START_UNIX, ImuRecording
from core.synthetic._motion import Motion
from core.synthetic._rig import SyntheticRig, make_rig
from core.synthetic._spec import RigSpec
from core.synthetic._worlds import (
    DEFAULT_WORLD,
    WORLD_IMAGES,
    list_world_images,
    load_world_image,
    world_for_seed,
)
from core.synthetic._write import read_camera_truth, rig_paths, write_rig

__all__ = [
    "BLUR_MAX_SAMPLES",
    "BLUR_SPACING_PX",
    "CAMERA_PRESETS",
    "DARK_NOISE",
    "DARK_SMEAR_PX",
    "DEFAULT_WORLD",
    "HOLD_OFFSET_COUNTS",
    "LOW_TEXTURE_RAMP_S",
    "START_UNIX",
    "WORLD_IMAGES",
    "CameraEffects",
    "ImuRecording",
    "Motion",
    "RigSpec",
    "SyntheticRig",
    "_exposure_rotations",
    "camera_effects",
    "list_world_images",
    "load_world_image",
    "make_rig",
    "read_camera_truth",
    "rig_paths",
    "world_for_seed",
    "write_rig",
]
