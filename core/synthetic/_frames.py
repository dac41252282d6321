"""Rendering the rig's camera frames from the world image, with the camera effects (delay,
misalignment, motion blur over the exposure, low-texture windows)."""

from __future__ import annotations

import numpy as np

from core import quaternion as quat
from core.data import Camera
from core.synthetic._camera import CameraEffects
from core.synthetic._motion import Motion
from core.synthetic._spec import RigSpec
from core.synthetic._worlds import load_world_image

#: Motion blur: sub-renders are spaced at most this far apart (px, at the image centre) over
#: the exposure; at most :data:`BLUR_MAX_SAMPLES` per frame.
BLUR_SPACING_PX = 1.5
BLUR_MAX_SAMPLES = 12


def _exposure_rotations(
    motion: Motion, t_mid: np.ndarray, exposure_s: float, R_body_cam: np.ndarray,
    focal_px: float | None = None,
) -> list[np.ndarray]:
    """Per frame, the (S_k, 3, 3) camera -> world rotations at S_k evenly spread times over the
    exposure ``[t - e/2, t + e/2]`` (midpoints of S_k equal parts; a box shutter). S_k is the
    angular sweep over the exposure in pixels at the image centre over
    :data:`BLUR_SPACING_PX`, at least 1, at most :data:`BLUR_MAX_SAMPLES`."""
    from core.panorama.camera import PinholeCamera

    if focal_px is None:
        cam = PinholeCamera()
        focal_px = max(cam.fx, cam.fy)
    half = 0.5 * exposure_s
    qa, qb = motion.quat(t_mid - half), motion.quat(t_mid + half)
    sweep_px = quat.angle_between(qa, qb) * focal_px
    n = np.clip(np.ceil(sweep_px / BLUR_SPACING_PX), 1, BLUR_MAX_SAMPLES).astype(int)
    out = []
    for t, k in zip(t_mid, n, strict=True):
        ts = t - half + exposure_s * (np.arange(k) + 0.5) / k
        out.append(quat.to_matrix(motion.quat(ts)) @ R_body_cam)
    return out



def render_rig_frames(
    rng: np.random.Generator, motion: Motion, effects: CameraEffects, t0: float,
    world_name: str, spec: RigSpec,
) -> Camera:
    """The rig's camera: frames stamped at ``camera_rate_hz`` from ``camera_start_s`` to
    :attr:`RigSpec.camera_end_s` (+-3 ms jitter, camera clock, unix s = ``t0`` + relative),
    each rendered at IMU time ``stamp - delay_s`` (the middle of its exposure) through
    ``R_body_cam``, blurred over the exposure and dimmed / defocused in the low-texture
    windows. Frames (K, H, W, 3) uint8 are a view of an (H, W, 3, K) array (the course's
    layout)."""
    from core.panorama.render import render_camera_frames

    tc = np.arange(spec.camera_start_s, spec.camera_end_s, 1.0 / spec.camera_rate_hz)
    tc = tc + rng.uniform(-0.003, 0.003, tc.shape[0])
    world = load_world_image(world_name)
    R_bc = effects.R_body_cam
    t_mid = tc - effects.delay_s  # IMU-clock time of the middle of each exposure
    Rc = quat.to_matrix(motion.quat(t_mid)) @ R_bc
    sub = None
    if effects.exposure_s > 0:
        sub = _exposure_rotations(motion, t_mid, effects.exposure_s, R_bc)
    lv = effects.levels(tc)
    # fill the course's (H, W, 3, K) layout through a (K, H, W, 3) view
    probe = render_camera_frames(
        world, Rc[:1], rng=np.random.default_rng(0), exposure_jitter=0.0, noise_std=0.0
    )
    h, w = probe.shape[1:3]
    store = np.empty((h, w, 3, tc.shape[0]), dtype=np.uint8)
    view = np.moveaxis(store, -1, 0)
    low = bool(effects.low_texture)
    render_camera_frames(
        world, Rc, rng=np.random.default_rng(spec.seed + 7919), out=view,
        progress=spec.progress, exposure_R=sub,
        gain=lv["gain"] if low else None,
        defocus_px=lv["defocus_px"] if low else None,
        noise_scale=lv["noise_scale"] if low else None,
    )
    return Camera(source=f"synthetic(seed={spec.seed})/cam", ts=t0 + tc, frames=view)
