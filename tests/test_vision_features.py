"""core.vision.features: ORB features, masking, skipped frames, the in-memory cache."""

from __future__ import annotations

import numpy as np

from core import quaternion as quat
from core.panorama.render import render_view
from core.synthetic import load_world_image
from core.vision.features import FeatureParams, clear_cache, detect_features, valid_mask


def _textured(n: int, seed: int = 0) -> np.ndarray:
    world = load_world_image("st_fagans_interior_1k.jpg")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = quat.from_euler_zyx(np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2),
                                          rng.uniform(-np.pi, np.pi)]))
        out.append(render_view(world, quat.to_matrix(q)))
    return np.stack(out)


def test_blank_dark_and_constant_frames_are_skipped_and_counted() -> None:
    frames = _textured(4)
    frames[1] = 0  # all black
    frames[2] = 128  # constant grey
    frames[3] = 255  # clipped
    fs = detect_features(frames, np.arange(4.0), use_cache=False)
    assert fs.usable.tolist() == [True, False, False, False]
    assert fs.n_skipped == 3 and fs.n_usable == 1
    assert all(r for r in fs.reasons[1:]) and fs.reasons[0] == ""
    assert len(fs.frames[0]) >= FeatureParams().min_features
    assert len(fs.frames[1]) == 0


def test_clipped_pixels_carry_no_features() -> None:
    frame = _textured(1, seed=3)[0].copy()
    frame[:, :160] = 255  # left half clipped
    fs = detect_features(frame[None], np.zeros(1), use_cache=False)
    assert fs.usable[0]
    p = FeatureParams()
    # no keypoint centre inside the clipped area or its grown margin
    assert fs.frames[0].uv[:, 0].min() >= 160 + p.mask_grow_px - 1
    grey_mask = valid_mask(np.full((10, 10), 252, np.uint8), p)
    assert not grey_mask.any()


def test_features_are_cached_per_camera() -> None:
    clear_cache()
    frames = _textured(3, seed=1)
    ts = np.arange(3.0)
    a = detect_features(frames, ts)
    b = detect_features(frames, ts)
    assert b.seconds == 0.0 and a.frames[0] is b.frames[0]
    other = frames.copy()
    other[0] = 0
    c = detect_features(other, ts)  # another buffer: detected again
    assert not c.usable[0] and a.usable[0]


def test_course_layout_frames_give_the_same_features() -> None:
    frames = _textured(3, seed=2)
    course = np.ascontiguousarray(np.moveaxis(frames, 0, -1))  # (H, W, 3, K) as in cam.p
    view = np.moveaxis(course, -1, 0)  # the (K, H, W, 3) view core.io hands out
    a = detect_features(frames, np.arange(3.0), use_cache=False)
    b = detect_features(view, np.arange(3.0), use_cache=False)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.uv, fb.uv)
        np.testing.assert_array_equal(fa.desc, fb.desc)
