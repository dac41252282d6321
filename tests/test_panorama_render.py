"""Tests of core.panorama.render's webcam effects (motion blur, defocus, contrast, gain)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core import quaternion as quat
from core.errors import DataError
from core.panorama import render_camera_frames
from core.synthetic import load_world_image


@pytest.fixture(scope="module")
def world():
    return load_world_image()


def _yaw(deg):
    return quat.to_matrix(quat.from_euler_zyx(np.array([[0.0, 0.0, np.radians(deg)]])))[0]


def _sharpness(frame):
    return float(cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())


def test_single_sub_rotation_and_neutral_effects_change_nothing(world):
    R = np.stack([_yaw(d) for d in (0.0, 30.0, 75.0)])
    plain = render_camera_frames(world, R, rng=4)
    same = render_camera_frames(world, np.zeros_like(R) + np.eye(3), rng=4,
                                exposure_R=[r[None] for r in R], gain=np.ones(3),
                                defocus_px=np.zeros(3), contrast=np.ones(3))
    np.testing.assert_array_equal(same, plain)  # exposure_R replaces R, same noise draws


def test_sub_rotations_blur_along_the_motion(world):
    sweep = np.stack([_yaw(d) for d in np.linspace(-1.0, 1.0, 9)])  # 2 deg ~ 9 px
    sharp = render_camera_frames(world, sweep[4:5], noise_std=0, exposure_jitter=0)[0]
    blurred = render_camera_frames(world, sweep[4:5], noise_std=0, exposure_jitter=0,
                                   exposure_R=[sweep])[0]
    assert _sharpness(blurred) < 0.6 * _sharpness(sharp)
    # the blur is horizontal (a yaw sweep): vertical gradients lose much less than horizontal
    gx = [np.abs(np.diff(f.astype(float), axis=1)).mean() for f in (sharp, blurred)]
    gy = [np.abs(np.diff(f.astype(float), axis=0)).mean() for f in (sharp, blurred)]
    assert gx[1] / gx[0] < 0.85 * gy[1] / gy[0], (gx, gy)
    # the mean of the sub-views, rounded (no drift of the brightness)
    views = render_camera_frames(world, sweep, noise_std=0, exposure_jitter=0).astype(float)
    assert np.abs(blurred - views.mean(axis=0)).max() <= 0.5 + 1e-6


def test_defocus_contrast_and_gain(world):
    R = _yaw(10.0)[None]
    base = render_camera_frames(world, R, noise_std=0, exposure_jitter=0)[0].astype(float)
    soft = render_camera_frames(world, R, noise_std=0, exposure_jitter=0,
                                defocus_px=np.array([6.0]))[0]
    assert _sharpness(soft) < 0.1 * _sharpness(base.astype(np.uint8))
    flat = render_camera_frames(world, R, noise_std=0, exposure_jitter=0,
                                contrast=np.array([0.5]))[0].astype(float)
    np.testing.assert_allclose(flat.std(axis=(0, 1)), 0.5 * base.std(axis=(0, 1)), rtol=0.02)
    np.testing.assert_allclose(flat.mean(axis=(0, 1)), base.mean(axis=(0, 1)), atol=0.6)
    dark = render_camera_frames(world, R, noise_std=0, exposure_jitter=0,
                                gain=np.array([0.25]))[0].astype(float)
    assert abs(dark.mean() - 0.25 * base.mean()) < 0.6
    flat_world = np.full_like(world, 100)
    noisy = [render_camera_frames(flat_world, R, rng=3, exposure_jitter=0, noise_std=2.0,
                                  noise_scale=np.array([s]))[0].astype(float) for s in (1, 3)]
    assert abs(noisy[0].std() - 2.0) < 0.1 and abs(noisy[1].std() - 6.0) < 0.3


def test_bad_effect_arguments(world):
    R = np.stack([np.eye(3)] * 2)
    with pytest.raises(DataError):
        render_camera_frames(world, R, exposure_R=[np.eye(3)[None]])  # one array for 2 frames
    with pytest.raises(DataError):
        render_camera_frames(world, R, exposure_R=[np.eye(3)[None], np.zeros((0, 3, 3))])
    with pytest.raises(DataError):
        render_camera_frames(world, R, gain=np.array([1.0, -1.0]))
    with pytest.raises(DataError):
        render_camera_frames(world, R, defocus_px=np.array([1.0, np.nan]))
    with pytest.raises(DataError):
        render_camera_frames(world, R, contrast=np.ones(3))
    with pytest.raises(DataError):
        render_camera_frames(world, R, noise_scale=np.array([1.0, -2.0]))
