"""Stitching quality against the synthetic world image, blends, the incremental API, rendering,
per-frame orientation lookup and frame access."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core import quaternion as Q
from core.data import Camera, Trajectory
from core.errors import DataError
from core.panorama import (
    AngularCamera,
    Cylindrical,
    Equirectangular,
    PinholeCamera,
    Stitcher,
    frame_orientations,
    iter_frames,
    render_camera_frames,
    render_view,
    stitch,
)
from core.panorama.quality import masked_psnr, world_reference
from core.synthetic import load_world_image


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    return load_world_image()


def _sweep(k: int = 120) -> np.ndarray:
    """(k, 3, 3) a full yaw turn with pitch and roll excursions."""
    yaw = np.linspace(-math.pi, math.pi, k, endpoint=False)
    rpy = np.stack([0.1 * np.sin(3 * yaw), math.radians(25) * np.sin(2 * yaw), yaw], -1)
    return Q.to_matrix(Q.from_euler_zyx(rpy))


@pytest.fixture(scope="module")
def clean_frames(world):
    R = _sweep()
    return R, render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)


@pytest.mark.parametrize("blend", ["last", "mean"])
def test_true_rotations_reproduce_the_world(world, clean_frames, blend):
    R, frames = clean_frames
    s = Stitcher(Equirectangular(world.shape[1]), blend=blend)
    for f, r in zip(frames, R, strict=True):
        s.add(f, r)
    img = s.image()
    assert 0.3 < s.coverage < 0.6
    good = masked_psnr(img, world)
    assert good >= 38.0
    # a rotation error of 3 degrees (yaw, as gyro drift gives) is clearly worse
    s.reset()
    assert s.coverage == 0.0 and s.frames_added == 0
    err = Q.to_matrix(Q.from_rotvec(np.array([0.0, 0.0, math.radians(3.0)])))
    for f, r in zip(frames, R, strict=True):
        s.add(f, r @ err)
    assert masked_psnr(s.image(), world) < good - 10.0


def test_noisy_frames_still_above_30db(world):
    R = _sweep(90)
    frames = render_camera_frames(world, R, rng=3)  # default exposure jitter and noise
    s = Stitcher(Equirectangular(world.shape[1]), blend="mean")
    for f, r in zip(frames, R, strict=True):
        s.add(f, r)
    assert masked_psnr(s.image(), world) >= 30.0


def test_angular_camera_round_trip(world):
    cam = AngularCamera()
    R = _sweep(90)
    frames = render_camera_frames(world, R, camera=cam, noise_std=0.0, exposure_jitter=0.0)
    s = Stitcher(Equirectangular(world.shape[1]), cam)
    for f, r in zip(frames, R, strict=True):
        s.add(f, r)
    assert masked_psnr(s.image(), world) >= 38.0
    # frames of one model stitched with the other model are misplaced
    s2 = Stitcher(Equirectangular(world.shape[1]), PinholeCamera())
    for f, r in zip(frames, R, strict=True):
        s2.add(f, r)
    assert masked_psnr(s2.image(), world) < masked_psnr(s.image(), world) - 5.0


def test_cylindrical_matches_spherical_content(world, clean_frames):
    R, frames = clean_frames
    E, C = Equirectangular(1024), Cylindrical(1024, max_lat_deg=60)
    se, sc = Stitcher(E), Stitcher(C)
    for f, r in zip(frames, R, strict=True):
        se.add(f, r)
        sc.add(f, r)
    # resample the spherical result at the cylindrical pixels' directions: the same image
    col, row = E.to_pixel(C.directions(np.float64))
    res = cv2.remap(se.image(), (col - 0.5).astype(np.float32), (row - 0.5).astype(np.float32),
                    cv2.INTER_LINEAR)
    cyl = sc.image()
    both = (res[..., 3] == 255) & (cyl[..., 3] == 255)
    assert both.mean() > 0.4
    diff = np.abs(res[..., :3].astype(int) - cyl[..., :3])[both]
    assert np.mean(diff) < 3.0
    # the cylinder shows less of the sphere (no poles)
    assert sc.coverage <= se.coverage + 1e-9


def test_mean_blend_softens_exposure_seams(world):
    R = _sweep(60)
    frames = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    frames[::2] = np.clip(frames[::2].astype(int) * 1.3, 0, 255).astype(np.uint8)
    out = {}
    for blend in ("last", "mean"):
        s = Stitcher(Equirectangular(1024), blend=blend)
        for f, r in zip(frames, R, strict=True):
            s.add(f, r)
        img = s.image().astype(float)
        m = img[..., 3] == 255
        gx = np.abs(np.diff(img[..., :3], axis=1)).sum(-1)[m[:, 1:] & m[:, :-1]]
        out[blend] = np.percentile(gx, 99.5)
    assert out["mean"] < out["last"]


def test_image_alpha_preview_and_input_checks():
    s = Stitcher(Equirectangular(960))
    frame = np.full((240, 320, 3), 90, np.uint8)
    assert s.image().shape == (480, 960, 4) and not s.image()[..., 3].any()
    s.add(frame, np.eye(3))
    img = s.image()
    a = img[..., 3]
    # alpha is 255 inside, 0 outside, partial only on the antialiased 1 px boundary
    partial = (a > 0) & (a < 255)
    near_empty = cv2.dilate((a == 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert partial.any() and not np.any(partial & ~near_empty)
    assert (a == 255).sum() > 50 * partial.sum()
    # colours are straight (not premultiplied) also on the boundary (up to the quantisation
    # of faint alpha)
    assert np.abs(img[a == 255][:, :3].astype(int) - 90).max() <= 1
    assert np.abs(img[a >= 64][:, :3].astype(int) - 90).max() <= 3
    img[...] = 0  # image() is a copy
    assert s.image()[..., 3].any()
    p = s.preview(240)
    assert p.shape == (120, 240, 4) and p.dtype == np.uint8
    assert s.preview(5000).shape == (480, 960, 4)
    sm = Stitcher(Equirectangular(960), blend="mean")
    sm.add(frame, np.eye(3))
    assert sm.preview(240).shape == (120, 240, 4)
    assert abs(int(sm.image()[240, 480, 0]) - 90) <= 1
    with pytest.raises(DataError):
        s.add(np.zeros((240, 320), np.uint8), np.eye(3))
    with pytest.raises(DataError):
        s.add(frame, np.full((3, 3), np.nan))
    with pytest.raises(ValueError):
        Stitcher(blend="median")
    # a non-contiguous frame is accepted
    s.add(np.asfortranarray(frame), np.eye(3))


def test_render_view_geometry_and_determinism(world):
    # looking along world +x the centre pixel shows the world's centre column at the horizon
    v = render_view(world, np.eye(3))
    h, w = world.shape[:2]
    centre = world[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1].reshape(-1, 3).mean(0)
    assert np.abs(v[119:121, 159:161].reshape(-1, 3).mean(0) - centre).max() < 12
    R = _sweep(8)
    a = render_camera_frames(world, R, rng=5)
    b = render_camera_frames(world, R, rng=np.random.default_rng(5))
    c = render_camera_frames(world, R, rng=6)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    clean = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    np.testing.assert_array_equal(clean[3], render_view(world, R[3]))
    # exposure varies between frames, noise has about the requested size
    ratio = a.reshape(8, -1).mean(1) / clean.reshape(8, -1).mean(1)
    assert ratio.std() > 0.005
    noise = render_camera_frames(world, R, noise_std=4.0, exposure_jitter=0.0).astype(float)
    assert 3.0 < np.std(noise - clean) < 5.0
    # course layout output through a transposed view
    store = np.empty((240, 320, 3, 8), np.uint8)
    render_camera_frames(world, R, rng=5, out=np.moveaxis(store, -1, 0))
    np.testing.assert_array_equal(np.moveaxis(store, -1, 0), a)


def test_frames_outside_the_trajectory_are_skipped_and_counted(world):
    R = _sweep(40)
    frames = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    cam_ts = 100.0 + np.arange(40) * 0.1
    q = Q.from_matrix(R)
    # the trajectory covers frames 5..34 only
    traj = Trajectory(ts=cam_ts[5:35], quat=q[5:35])
    ori = frame_orientations(cam_ts, traj.ts, traj.quat)
    assert ori.n_used == 30 and ori.n_skipped == 10
    assert not ori.used[:5].any() and not ori.used[35:].any()
    np.testing.assert_allclose(ori.R[10], R[10], atol=1e-9)
    s = Stitcher(Equirectangular(720))
    rep = stitch(s, Camera("mem", cam_ts, frames), ori)
    assert rep.frames_used == 30 and rep.frames_skipped == 10 and s.frames_added == 30
    assert rep.coverage == pytest.approx(s.coverage) and rep.frames_per_second > 0
    # a time offset moves the window
    ori2 = frame_orientations(cam_ts, traj.ts, traj.quat, time_offset=1.0)
    assert ori2.n_used == 25 and ori2.used[0] and not ori2.used[25]


def test_slerp_between_trajectory_samples():
    ts = np.array([0.0, 1.0])
    q = Q.from_euler_zyx(np.array([[0, 0, 0], [0, 0, math.radians(40)]]))
    ori = frame_orientations(np.array([0.25]), ts, q)
    yaw = math.degrees(math.atan2(ori.R[0, 1, 0], ori.R[0, 0, 0]))
    assert yaw == pytest.approx(10.0)


@pytest.mark.parametrize("read_ahead", [False, True])
def test_iter_frames_course_layout_is_exact_and_blocked(read_ahead):
    rng = np.random.default_rng(0)
    store = rng.integers(0, 255, (24, 32, 3, 150), dtype=np.uint8)
    view = np.moveaxis(store, -1, 0)
    idx = np.array([0, 3, 63, 64, 65, 100, 149])
    got = [(k, f.copy()) for k, f in iter_frames(view, idx, block=64, read_ahead=read_ahead)]
    assert [k for k, _ in got] == list(idx)
    for k, f in got:
        assert f.flags.c_contiguous
        np.testing.assert_array_equal(f, view[k])
    # a (K, H, W, 3) contiguous stack yields views without copies
    stack = np.ascontiguousarray(view)
    k, f = next(iter_frames(stack))
    assert np.shares_memory(f, stack)


@pytest.mark.parametrize("blend", ["last", "mean"])
def test_prefetching_stitch_equals_serial_adds(world, blend):
    R = _sweep(50)
    frames = render_camera_frames(world, R, rng=2)
    cam = Camera("mem", np.arange(50) * 0.1, frames)
    ori = frame_orientations(cam.ts, cam.ts, Q.from_matrix(R))
    a = Stitcher(Equirectangular(1920), blend=blend)
    rep = stitch(a, cam, ori, prefetch=True)
    b = Stitcher(Equirectangular(1920), blend=blend)
    for f, r in zip(frames, ori.R, strict=True):
        b.add(f, r)
    assert rep.frames_used == 50
    np.testing.assert_array_equal(a.image(), b.image())


def test_frame_reader_random_access():
    from core.panorama import FrameReader

    rng = np.random.default_rng(1)
    store = rng.integers(0, 255, (12, 16, 3, 100), dtype=np.uint8)
    view = np.moveaxis(store, -1, 0)
    for read_ahead in (False, True):
        reader = FrameReader(view, block=16, read_ahead=read_ahead)
        # in order, across blocks, onto the read-ahead block, past it and backwards
        for k in (0, 1, 15, 16, 32, 99, 40, 41, 56, 3):
            f = reader[k]
            assert f.flags.c_contiguous
            np.testing.assert_array_equal(f, view[k])
        with pytest.raises(IndexError):
            reader[100]
        assert len(reader) == 100
        reader.close()
        np.testing.assert_array_equal(reader[7], view[7])  # still readable, synchronously


def test_exposure_matching_removes_gain_steps(world):
    R = _sweep(60)
    frames = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    for k in range(1, 60, 2):  # every other frame 25 % darker
        frames[k] = (frames[k] * 0.75).astype(np.uint8)
    psnr = {}
    for exposure in ("none", "match"):
        s = Stitcher(Equirectangular(world.shape[1]), exposure=exposure)
        for f, r in zip(frames, R, strict=True):
            s.add(f, r)
        # after one global gain: only the seams count
        psnr[exposure] = masked_psnr(s.image(), world, fit_gain=True)
        if exposure == "match":
            g = np.array(s.gains)
            assert g[0] == 1.0
            np.testing.assert_allclose(g[1::2], 1 / 0.75, rtol=0.03)
            np.testing.assert_allclose(g[2::2], 1.0, atol=0.03)
    assert psnr["match"] > psnr["none"] + 5.0
    with pytest.raises(ValueError):
        Stitcher(exposure="auto")


def test_exposure_matching_outputs_the_mean_exposure_not_the_first_frames(world):
    """The first frame is 15 % dark, the others vary around the true exposure: the matched
    panorama comes out at the frames' geometric-mean exposure (close to the truth), not at
    the first frame's."""
    R = _sweep(60)
    frames = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    e = np.exp(np.random.default_rng(4).normal(0.0, 0.04, 60))
    e[0] = 0.85
    for k in range(60):
        frames[k] = np.clip(frames[k] * e[k] + 0.5, 0, 255).astype(np.uint8)
    s = Stitcher(Equirectangular(world.shape[1]), blend="mean", exposure="match")
    for f, r in zip(frames, R, strict=True):
        s.add(f, r)
    img = s.image()
    m = (img[..., 3] == 255) & np.all(world < 200, axis=-1)  # no clipped pixels
    brightness = float(img[..., :3][m].astype(float).sum() / world[m].astype(float).sum())
    expected = float(np.exp(np.mean(np.log(e))))
    assert brightness == pytest.approx(expected, abs=0.02)
    assert abs(brightness - e[0]) > 0.1
    assert s.output_gain == pytest.approx(expected / e[0], rel=0.02)
    held = Stitcher(Equirectangular(world.shape[1]), blend="mean", exposure="none")
    assert held.output_gain == 1.0


def test_vicon_rotations_on_the_embedded_rig_reach_40db(world):
    """The panorama quality target (>= 40 dB PSNR): the embedded rig stitched with its (noisy,
    gappy) VICON rotations is >= 40 dB against the world image on noise-free frames, for both
    blends, and on the rig's own noisy, exposure-varying frames with the mean blend and exposure
    matching (the best setting there, far above the plain last blend)."""
    from core.panorama.pipeline import rotations_from_matrices
    from core.synthetic import make_rig

    rig = make_rig(seed=0, camera_preset="ideal")  # no delay / misalignment / blur
    cam = rig.camera
    ori = rotations_from_matrices(cam.ts, rig.vicon.ts, rig.vicon.rots)
    assert ori.n_used > 0.95 * len(cam)
    truth = frame_orientations(cam.ts, rig.truth.ts, rig.truth.quat)
    gt = world_reference(world, Equirectangular(1920))
    clean = render_camera_frames(world, truth.R, noise_std=0.0, exposure_jitter=0.0)
    got = {}
    for frames_name, frames in (("clean", clean), ("rig", cam.frames)):
        for blend, exposure in (("last", "none"), ("mean", "none"), ("mean", "match")):
            st = Stitcher(Equirectangular(1920), blend=blend, exposure=exposure)
            stitch(st, Camera("rig", cam.ts, frames), ori)
            got[frames_name, blend, exposure] = masked_psnr(st.image(), gt)
    assert got["clean", "last", "none"] >= 40.0, got
    assert got["clean", "mean", "none"] >= 40.0, got
    best = max((v, k) for k, v in got.items() if k[0] == "rig")[1]
    assert best == ("rig", "mean", "match"), got
    assert got["rig", "mean", "match"] >= 40.0, got
    assert got["rig", "mean", "match"] > got["rig", "last", "none"] + 5.0, got


def test_exposure_matched_mean_blend_trusts_unclipped_views(world):
    """Half the frames are over-exposed (x1.4, clipped at 255), half under-exposed (/1.4; the
    geometric mean is the world's exposure): with exposure matching the mean blend takes
    bright spots from the frames that did not clip them, and a spot seen only clipped is still
    covered."""
    R = _sweep(60)
    frames = render_camera_frames(world, R, noise_std=0.0, exposure_jitter=0.0)
    over = frames.copy()
    for k in range(60):
        gain = 1.4 if k % 2 == 0 else 1 / 1.4
        over[k] = np.clip(frames[k] * gain + 0.5, 0, 255).astype(np.uint8)
    assert (over[0] == 255).mean() > 0.01  # the bright parts really clip

    def stitched(fr, sat_weight, rots=R):
        import core.panorama.stitcher as stitcher_module

        saved = stitcher_module.SATURATED_WEIGHT
        stitcher_module.SATURATED_WEIGHT = sat_weight
        try:
            s = Stitcher(Equirectangular(world.shape[1]), blend="mean", exposure="match")
            for f, r in zip(fr, rots, strict=True):
                s.add(f, r)
            return s.image()
        finally:
            stitcher_module.SATURATED_WEIGHT = saved

    img = stitched(over, 1e-3)
    plain = stitched(over, 1.0)  # clipped pixels at full weight
    bright = (world.max(axis=2) > 200) & (img[..., 3] == 255)
    err = np.abs(img[..., :3][bright].astype(float) - world[bright]).mean()
    err_plain = np.abs(plain[..., :3][bright].astype(float) - world[bright]).mean()
    assert err < 0.5 * err_plain, (err, err_plain)
    # coverage does not depend on clipping: only-clipped spots stay in the panorama
    only_over = stitched(over[::2], 1e-3, R[::2])
    np.testing.assert_array_equal(only_over[..., 3], stitched(frames[::2], 1e-3, R[::2])[..., 3])
