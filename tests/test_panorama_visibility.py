"""The batch overwrite plan (blend ``last``): skipping what later frames repaint must give the
same panorama bit for bit, mark only cells that really are fully seen, and skip a lot on a
panning camera."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from core import quaternion as Q
from core.data import Camera
from core.panorama import (
    AngularCamera,
    Cylindrical,
    Equirectangular,
    PinholeCamera,
    Stitcher,
    frame_orientations,
    stitch,
)
from core.panorama.regions import Box
from core.panorama.visibility import OverwritePlan, plan_overwrites


def _pan(k: int, turns: float = 1.5, tilt_deg: float = 20.0, roll_deg: float = 15.0,
         lat0_deg: float = 0.0) -> np.ndarray:
    """(k, 3, 3) a panning camera (several yaw turns, crossing the lon = +-180 seam) with
    pitch and roll excursions around latitude ``lat0_deg``."""
    t = np.linspace(0.0, 1.0, k)
    yaw = 2.0 * math.pi * turns * t - math.pi
    pitch = -math.radians(lat0_deg) + math.radians(tilt_deg) * np.sin(5.0 * math.pi * t)
    roll = math.radians(roll_deg) * np.sin(3.0 * math.pi * t)
    return Q.to_matrix(Q.from_euler_zyx(np.stack([roll, pitch, yaw], -1)))


def _random_rotations(k: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(k, 4))
    return Q.to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def _stitch_both(projection, camera, R, seed=0):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(R.shape[0], camera.height, camera.width, 3),
                          dtype=np.uint8)
    ts = np.arange(R.shape[0]) * 0.05
    cam = Camera("mem", ts, frames)
    ori = frame_orientations(ts, ts, Q.from_matrix(R))
    full = Stitcher(projection, camera)
    rep_full = stitch(full, cam, ori, skip_overwritten=False)
    skip = Stitcher(projection, camera)
    rep_skip = stitch(skip, cam, ori)
    return full, rep_full, skip, rep_skip


SMALL_PIN = PinholeCamera(160, 120)
SMALL_ANG = AngularCamera(160, 120)

CASES = [
    ("spherical pan", Equirectangular(960), SMALL_PIN, _pan(240)),
    ("spherical pan, width not a multiple of the cell", Equirectangular(1000, 500), SMALL_PIN,
     _pan(240)),
    ("looking up through the pole", Equirectangular(960), SMALL_PIN, _pan(200, lat0_deg=70.0)),
    ("looking down, angular camera", Equirectangular(960), SMALL_ANG,
     _pan(200, lat0_deg=-65.0)),
    ("random orientations", Equirectangular(960), SMALL_PIN, _random_rotations(150, 3)),
    ("cylindrical pan", Cylindrical(960), SMALL_PIN, _pan(240, tilt_deg=30.0)),
    ("cylindrical, angular camera", Cylindrical(960), SMALL_ANG, _pan(240)),
]


@pytest.mark.parametrize("name,projection,camera,R", CASES, ids=[c[0] for c in CASES])
def test_skipping_overwritten_pixels_is_bit_identical(name, projection, camera, R):
    full, rep_full, skip, rep_skip = _stitch_both(projection, camera, R)
    np.testing.assert_array_equal(skip.image(), full.image())
    assert rep_skip.frames_used == rep_full.frames_used
    assert rep_skip.frames_outside == rep_full.frames_outside
    assert skip.coverage == pytest.approx(full.coverage)


@pytest.mark.parametrize("camera", [SMALL_PIN, SMALL_ANG], ids=["pinhole", "angular"])
@pytest.mark.parametrize("projection", [Equirectangular(960), Cylindrical(960)],
                         ids=["spherical", "cylindrical"])
def test_marked_cells_are_fully_seen_by_their_frame(projection, camera):
    """Every pixel of a cell the plan gives to frame k samples frame k with all four bilinear
    taps inside the image (exact per-pixel projection, not the stitcher's maps)."""
    R = np.concatenate([_pan(60), _random_rotations(60, 5), _pan(40, lat0_deg=60.0)])
    plan = plan_overwrites(projection, camera, R)
    st = Stitcher(projection, camera)
    c = plan.cell
    ii, jj = np.nonzero(plan.last_full >= 0)
    assert ii.size > 100
    for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
        k = int(plan.last_full[i, j])
        bx = Box(i * c, min((i + 1) * c, projection.height), j * c,
                 min((j + 1) * c, projection.width))
        u, v = st.exact_maps(R[k].T, bx)
        assert np.all(np.isfinite(u)), (i, j, k)
        assert u.min() >= 0.0 and u.max() <= camera.width - 1
        assert v.min() >= 0.0 and v.max() <= camera.height - 1


def test_a_panning_camera_skips_most_of_each_footprint():
    projection, camera = Equirectangular(960), SMALL_PIN
    R = _pan(300)
    plan = plan_overwrites(projection, camera, R)
    st = Stitcher(projection, camera)
    box_px = written_px = 0
    for k, r in enumerate(R):
        for bx in st.footprint(r):
            box_px += (bx.r1 - bx.r0) * (bx.c1 - bx.c0)
            written_px += sum((b.r1 - b.r0) * (b.c1 - b.c0) for b in plan.regions(k, bx))
    assert written_px < 0.5 * box_px
    # the last frame is never covered by a later one: it writes its whole footprint
    last = st.footprint(R[-1])
    assert sum((b.r1 - b.r0) * (b.c1 - b.c0) for bx in last for b in plan.regions(len(R) - 1, bx)) \
        >= 0.9 * sum((b.r1 - b.r0) * (b.c1 - b.c0) for b in last)


def test_regions_cover_exactly_the_needed_cells_of_the_box():
    rng = np.random.default_rng(0)
    cell = 8
    last_full = rng.integers(-1, 20, size=(12, 20)).astype(np.int32)
    plan = OverwritePlan(cell, last_full, merge_px=300)
    for _ in range(200):
        r0, c0 = int(rng.integers(0, 90)), int(rng.integers(0, 150))
        bx = Box(r0, int(rng.integers(r0 + 1, 97)), c0, int(rng.integers(c0 + 1, 160)))
        k = int(rng.integers(-1, 21))
        mask = np.zeros((96, 160), bool)
        for b in plan.regions(k, bx):
            assert bx.r0 <= b.r0 < b.r1 <= bx.r1 and bx.c0 <= b.c0 < b.c1 <= bx.c1
            assert not mask[b.r0:b.r1, b.c0:b.c1].any()  # no pixel written twice
            mask[b.r0:b.r1, b.c0:b.c1] = True
        need = np.repeat(np.repeat(last_full <= k, cell, 0), cell, 1)[:96, :160]
        inside = np.zeros_like(mask)
        inside[bx.r0:bx.r1, bx.c0:bx.c1] = True
        assert np.all(mask[need & inside])  # every needed pixel is written


def test_fully_hidden_frames_count_as_used():
    projection, camera = Equirectangular(960), SMALL_PIN
    R = np.repeat(_pan(5), 3, axis=0)  # each view three times: the first two are hidden
    full, rep_full, skip, rep_skip = _stitch_both(projection, camera, R)
    assert rep_skip.frames_used == rep_full.frames_used == 15
    np.testing.assert_array_equal(skip.image(), full.image())


def test_plan_keeps_what_an_earlier_stitch_left_and_needs_blend_last():
    projection, camera = Equirectangular(960), SMALL_PIN
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, size=(40, 120, 160, 3), dtype=np.uint8)
    R = _pan(40, turns=0.5)
    ts = np.arange(40) * 0.05
    cam = Camera("mem", ts, frames)
    ori = frame_orientations(ts, ts, Q.from_matrix(R))
    a, b = Stitcher(projection, camera), Stitcher(projection, camera)
    for s in (a, b):  # both start from the same non-empty panorama
        s.add(frames[0], _random_rotations(1, 9)[0])
    stitch(a, cam, ori, skip_overwritten=False)
    stitch(b, cam, ori)
    np.testing.assert_array_equal(a.image(), b.image())
    plan = plan_overwrites(projection, camera, R)
    with pytest.raises(ValueError, match="blend='last'"):
        Stitcher(projection, camera, blend="mean").prepare(R[0], plan, 0)
    with pytest.raises(ValueError, match=r"\(K, 3, 3\)"):
        plan_overwrites(projection, camera, R[0])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    model=st.sampled_from(["pinhole", "angular"]),
    hfov=st.floats(30.0, 100.0),
    aspect=st.floats(0.5, 1.0),
    cam_w=st.integers(40, 120),
    pano_w=st.integers(160, 700),
    cylindrical=st.booleans(),
    cell=st.sampled_from([4, 8, 16, 24, 32, 40]),
    seed=st.integers(0, 2**31 - 1),
    smooth=st.booleans(),
)
# found by this test: 90 deg cells and an angular camera whose elevation limits bow inwards
@example(model="angular", hfov=79.0, aspect=1.0, cam_w=40, pano_w=160, cylindrical=True,
         cell=40, seed=40, smooth=True)
def test_plan_is_bit_identical_for_random_cameras_and_motions(model, hfov, aspect, cam_w, pano_w,
                                                              cylindrical, cell, seed, smooth):
    from core.panorama import make_camera

    cam_h = max(8, round(cam_w * aspect))
    camera = make_camera(model, cam_w, cam_h, hfov, hfov * aspect)
    projection = Cylindrical(pano_w) if cylindrical else Equirectangular(pano_w, pano_w // 2)
    rng = np.random.default_rng(seed)
    k = 40
    if smooth:  # a random smooth motion: small random steps
        steps = Q.from_rotvec(rng.normal(0.0, 0.15, (k, 3)))
        q = [Q.from_rotvec(rng.normal(0.0, 1.0, 3))]
        for s_ in steps[1:]:
            q.append(Q.multiply(q[-1], s_))
        R = Q.to_matrix(np.array(q))
    else:
        R = _random_rotations(k, seed % 1000)
    frames = rng.integers(0, 256, size=(k, cam_h, cam_w, 3), dtype=np.uint8)
    plan = plan_overwrites(projection, camera, R, cell=cell)
    full, skip = Stitcher(projection, camera), Stitcher(projection, camera)
    for n in range(k):
        full.add(frames[n], R[n])
        skip.add_prepared(frames[n], skip.prepare(R[n], plan, n))
    np.testing.assert_array_equal(skip.image(), full.image())
    assert skip.frames_outside == full.frames_outside
