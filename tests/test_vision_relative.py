"""core.vision.relative: rotation-only pair rotations on rendered frames."""

from __future__ import annotations

import numpy as np
import pytest

from core import quaternion as quat
from core.panorama.camera import AngularCamera, PinholeCamera
from core.panorama.render import render_view
from core.synthetic import load_world_image
from core.vision.features import FeatureParams, detect_features
from core.vision.relative import (
    MatchParams,
    focal_px,
    frame_rays,
    kabsch,
    pair_rotation,
)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(R)))))


def test_kabsch_recovers_a_rotation_from_noise_free_bearings() -> None:
    rng = np.random.default_rng(0)
    R = quat.to_matrix(quat.normalize(rng.normal(size=4)))
    a = rng.normal(size=(20, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    np.testing.assert_allclose(kabsch(a, a @ R.T), R, atol=1e-12)
    np.testing.assert_allclose(kabsch(a[:2], a[:2] @ R.T), R, atol=1e-9)  # two points suffice


@pytest.mark.parametrize("world", ["st_fagans_interior_1k.jpg", "forest_slope_1k.jpg"])
@pytest.mark.parametrize("model", ["pinhole", "angular"])
def test_pair_rotation_matches_the_truth_on_rendered_pairs(world: str, model: str) -> None:
    cam = PinholeCamera() if model == "pinhole" else AngularCamera()
    img = load_world_image(world)
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(3):
        rpy = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-3, 3)])
        Ri = quat.to_matrix(quat.from_euler_zyx(rpy))
        step = quat.to_matrix(quat.from_rotvec(rng.normal(size=3) * np.radians(3.0)))
        Rj = Ri @ step
        frames = np.stack([render_view(img, Ri, cam), render_view(img, Rj, cam)])
        fs = detect_features(frames, np.arange(2.0), FeatureParams(), use_cache=False)
        rays = frame_rays(fs, cam)
        R_true = Rj.T @ Ri  # b_j = R_ij b_i
        # a prior 1 deg off, as from a drifting IMU
        R_prior = quat.to_matrix(quat.from_rotvec(np.radians([0.0, 0.0, 1.0]))) @ R_true
        pr = pair_rotation(0, 1, fs.frames[0], fs.frames[1], rays[0], rays[1], R_prior, cam,
                           20.0, MatchParams(), np.random.default_rng(0), focal_px(cam))
        assert pr is not None and pr.inliers >= 30
        errors.append(_angle_deg(pr.R @ R_true.T))
    assert max(errors) < 0.1, errors


def test_pair_without_overlap_is_rejected() -> None:
    cam = PinholeCamera()
    img = load_world_image("st_fagans_interior_1k.jpg")
    Ri = np.eye(3)
    Rj = quat.to_matrix(quat.from_rotvec(np.array([0.0, 0.0, np.pi])))  # looking backwards
    frames = np.stack([render_view(img, Ri, cam), render_view(img, Rj, cam)])
    fs = detect_features(frames, np.arange(2.0), use_cache=False)
    rays = frame_rays(fs, cam)
    pr = pair_rotation(0, 1, fs.frames[0], fs.frames[1], rays[0], rays[1], Rj.T @ Ri, cam,
                       None, MatchParams(), np.random.default_rng(0), focal_px(cam))
    assert pr is None


def test_two_point_rotations_are_exact_on_noise_free_pairs() -> None:
    from core.vision.relative import two_point_rotations

    rng = np.random.default_rng(2)
    R = quat.to_matrix(quat.normalize(rng.normal(size=(5, 4))))
    a = rng.normal(size=(5, 2, 3))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.einsum("hij,hkj->hki", R, a)
    np.testing.assert_allclose(two_point_rotations(a, b), R, atol=1e-9)
