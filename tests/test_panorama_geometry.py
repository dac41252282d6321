"""Geometry of the panorama: camera rays, projections, where frames land, footprints, holes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import quaternion as Q
from core.panorama import (
    AngularCamera,
    Cylindrical,
    Equirectangular,
    PinholeCamera,
    Stitcher,
    make_camera,
    make_projection,
)
from core.panorama.regions import Box


def _R(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    return Q.to_matrix(Q.from_euler_zyx(np.radians([roll_deg, pitch_deg, yaw_deg])))


def _uniform_frame(cam, value: int = 200) -> np.ndarray:
    return np.full((cam.height, cam.width, 3), value, dtype=np.uint8)


# --- camera ---------------------------------------------------------------------------------

def test_pinhole_intrinsics_follow_the_field_of_view_formulas():
    c = PinholeCamera()
    assert (c.width, c.height) == (320, 240)
    assert c.fx == pytest.approx(160 / math.tan(math.radians(30)))
    assert c.fy == pytest.approx(120 / math.tan(math.radians(22.5)))
    assert (c.cx, c.cy) == (159.5, 119.5)


def test_pinhole_rays_match_formula_and_axes():
    c = PinholeCamera()
    rays = c.rays()
    assert rays.shape == (240, 320, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0)
    u, v = 17.0, 201.0
    d = np.array([1.0, -(u - c.cx) / c.fx, -(v - c.cy) / c.fy])
    np.testing.assert_allclose(rays[201, 17], d / np.linalg.norm(d))
    # image right = body -y, image up = body +z
    assert rays[120, 319, 1] < 0 and rays[120, 0, 1] > 0
    assert rays[0, 160, 2] > 0 and rays[239, 160, 2] < 0
    # the border ray through the outer pixel edge spans half the field of view
    edge = c.ray(np.array(-0.5), np.array(c.cy))
    assert math.degrees(math.atan2(edge[1], edge[0])) == pytest.approx(30.0)


@pytest.mark.parametrize("cam", [PinholeCamera(), AngularCamera(), PinholeCamera(160, 90, 50, 30)])
def test_project_inverts_ray(cam):
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.5, cam.width - 0.5, 200)
    v = rng.uniform(-0.5, cam.height - 0.5, 200)
    pu, pv, front = cam.project(cam.ray(u, v) * 3.0)  # any positive length
    assert front.all()
    np.testing.assert_allclose(pu, u, atol=1e-9)
    np.testing.assert_allclose(pv, v, atol=1e-9)
    _, _, behind = cam.project(np.array([[-1.0, 0.1, 0.0]]))
    assert not behind.any()


def test_angular_camera_is_linear_in_angle():
    c = AngularCamera()
    rays = c.ray(np.array([0.0, c.cx, c.width - 1.0]), np.array([c.cy] * 3))
    az = np.degrees(np.arctan2(rays[:, 1], rays[:, 0]))
    step = 60.0 / 320
    np.testing.assert_allclose(az, [c.cx * step, 0.0, -c.cx * step], atol=1e-9)
    top = c.ray(np.array(c.cx), np.array(0.0))
    assert math.degrees(math.asin(top[2])) == pytest.approx(c.cy * 45.0 / 240)


def test_make_camera_and_projection_names():
    assert isinstance(make_camera("angular"), AngularCamera)
    assert isinstance(make_projection("cylindrical"), Cylindrical)
    with pytest.raises(ValueError):
        make_camera("fisheye")
    with pytest.raises(ValueError):
        make_projection("mercator")


# --- projections ----------------------------------------------------------------------------

def test_equirectangular_convention():
    P = Equirectangular(1920)
    assert P.height == 960
    col, row = P.to_pixel(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]]))
    assert col[0] == pytest.approx(960)  # +x: centre column
    assert col[1] == pytest.approx(480)  # +y: left of centre (a quarter turn)
    assert col[2] == pytest.approx(1440)  # -y: right of centre
    assert row[0] == pytest.approx(480) and row[3] == pytest.approx(0)  # up at row 0


@given(st.floats(-math.pi + 1e-6, math.pi), st.floats(-1.5, 1.5))
@settings(max_examples=60, deadline=None)
def test_pixel_direction_round_trip(lon, lat):
    for P in (Equirectangular(800), Cylindrical(800, max_lat_deg=70)):
        d = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon),
                      math.sin(lat)])
        col, row = P.to_pixel(d)
        if abs(lat) < P.max_lat:
            np.testing.assert_allclose(P.from_pixel(col, row), d, atol=1e-9)


def test_cylindrical_consistent_with_spherical():
    E, C = Equirectangular(1000), Cylindrical(1000, max_lat_deg=60)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    ce, re = E.to_pixel(d)
    cc, rc = C.to_pixel(d)
    np.testing.assert_allclose(ce, cc)  # the same longitude
    lat = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    np.testing.assert_allclose(re, E.height * (0.5 - lat / math.pi))
    np.testing.assert_allclose(rc, C.height * (0.5 - np.tan(lat) / (2 * math.tan(math.pi / 3))))
    # rows are monotonic in latitude in both, and the horizon is the middle row of both
    order = np.argsort(lat)
    assert np.all(np.diff(re[order]) <= 0) and np.all(np.diff(rc[order]) <= 0)
    assert C.to_pixel(np.array([1.0, 0, 0]))[1] == pytest.approx(C.height / 2)
    assert C.height == round(1000 * math.tan(math.pi / 3) / math.pi)  # square pixels


def test_row_solid_angles_cover_the_sphere():
    e = Equirectangular(720)
    assert e.row_solid_angle().sum() * e.width == pytest.approx(4 * math.pi)
    c = Cylindrical(720, max_lat_deg=50)
    assert c.row_solid_angle().sum() * c.width == pytest.approx(
        4 * math.pi * math.sin(math.radians(50)))
    s = Stitcher(e)
    s._rgba[..., 3] = 255  # everything covered
    s._coverage = None
    assert s.coverage == pytest.approx(1.0)


# --- where frames land ----------------------------------------------------------------------

def _covered_centroid(st_: Stitcher) -> tuple[float, float]:
    rows, cols = np.nonzero(st_.coverage_mask())
    return float(rows.mean()), float(cols.mean())


def test_frame_looking_along_x_lands_at_the_centre():
    s = Stitcher(Equirectangular(720))
    s.add(_uniform_frame(s.camera), np.eye(3))
    r, c = _covered_centroid(s)
    assert c == pytest.approx(360, abs=1.0) and r == pytest.approx(180, abs=1.0)


def test_left_right_up_are_not_mirrored():
    cam = PinholeCamera()
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[:, :160] = (255, 0, 0)  # left half of the image red
    frame[:, 160:] = (0, 0, 255)  # right half blue
    frame[:20] = (0, 255, 0)  # top rows green
    s = Stitcher(Equirectangular(720), cam)
    s.add(frame, np.eye(3))
    img = s.image()
    red = np.argwhere(img[..., 0] == 255)
    blue = np.argwhere(img[..., 2] == 255)
    green = np.argwhere(img[..., 1] == 255)
    assert red[:, 1].mean() < 360 < blue[:, 1].mean()  # image left stays left
    assert green[:, 0].mean() < red[:, 0].mean()  # image top stays up
    # a frame looking along world +y lies left of centre
    s2 = Stitcher(Equirectangular(720), cam)
    s2.add(_uniform_frame(cam), _R(yaw_deg=90))
    assert _covered_centroid(s2)[1] == pytest.approx(180, abs=1.0)


def test_looking_up_lands_on_row_zero_side():
    s = Stitcher(Equirectangular(720))
    s.add(_uniform_frame(s.camera), _R(pitch_deg=-70))  # pitch -70: optical axis up
    r, _ = _covered_centroid(s)
    assert r < 60
    s_down = Stitcher(Equirectangular(720))
    s_down.add(_uniform_frame(s.camera), _R(pitch_deg=70))
    assert _covered_centroid(s_down)[0] > 300


@pytest.mark.parametrize("pitch", [-90.0, 90.0, -89.0, -75.0])
@pytest.mark.parametrize("cam", [PinholeCamera(), AngularCamera()])
def test_no_holes_near_the_poles(pitch, cam):
    """Every panorama pixel whose direction the camera sees (1 px inside its border) is
    covered, also when the view contains a pole."""
    P = Equirectangular(720)
    s = Stitcher(P, cam)
    R = _R(roll_deg=13.0, pitch_deg=pitch, yaw_deg=40.0)
    s.add(_uniform_frame(cam), R)
    u, v, front = cam.project(P.directions(np.float64) @ R)
    seen = front & (u >= 1) & (u <= cam.width - 2) & (v >= 1) & (v <= cam.height - 2)
    assert seen.sum() > 1000
    mask = s.coverage_mask()
    assert not np.any(seen & ~mask)
    # and nothing the camera cannot see is covered
    nearly = front & (u > -1.5) & (u < cam.width + 0.5) & (v > -1.5) & (v < cam.height + 0.5)
    assert not np.any(mask & ~nearly)


def _reference_image(s: Stitcher, frame: np.ndarray, R: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: exact per-pixel maps over the whole panorama (no footprint boxes).
    Returns the image and a mask of the band where bilinear support straddles the frame
    border (cv2 variants differ there: pixels up to 1 px outside the frame)."""
    import cv2

    ex, ey = s.exact_maps(R.T, Box(0, s.height, 0, s.width))
    ex = np.nan_to_num(ex, nan=-1e6)
    ey = np.nan_to_num(ey, nan=-1e6)
    out = np.zeros((s.height, s.width, 4), np.uint8)
    src = cv2.cvtColor(frame, cv2.COLOR_RGB2RGBA)
    cv2.remap(src, ex, ey, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_TRANSPARENT)
    h, w = frame.shape[:2]
    edge = np.zeros(ex.shape, bool)
    for val, n in ((ex, w), (ey, h)):
        edge |= ((val > -1.05) & (val < 0.1)) | ((val > n - 1.1) & (val < n + 0.05))
    return out, edge


@pytest.mark.parametrize("proj", [Equirectangular(480), Cylindrical(480, max_lat_deg=70)])
def test_footprint_boxes_lose_nothing(proj):
    """Stitching through the footprint boxes equals a brute-force stitch over the whole
    panorama, for rotations at the lon = +-pi seam, near and at the poles, rolled, random."""
    import cv2

    rng = np.random.default_rng(2)
    cam = PinholeCamera()
    frame = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    frame = cv2.GaussianBlur(frame, (0, 0), 3)
    rots = [_R(0, 0, 180), _R(30, 10, -179), _R(0, -88, 0), _R(45, 85, 120), _R(90, 0, 0)]
    rots += list(Q.to_matrix(Q.normalize(rng.normal(size=(25, 4)))))
    for R in rots:
        s = Stitcher(proj, cam)
        s.add(frame, R)
        assert len(s.footprint(R)) <= 2
        img = s.image()
        ref, edge = _reference_image(s, frame, R)
        differ = (img[..., 3] > 0) != (ref[..., 3] > 0)
        assert not np.any(differ & ~edge)
        both = (img[..., 3] > 0) & (ref[..., 3] > 0) & ~edge
        assert np.abs(img[both].astype(int) - ref[both]).max() <= 2


def test_coarse_maps_match_exact_projection():
    for cam in (PinholeCamera(), AngularCamera()):
        s = Stitcher(Equirectangular(1920), cam)
        for R in (_R(10, 20, 30), _R(0, -80, 170), _R(-30, 60, -100)):
            for bx in s.footprint(R):
                m = s.maps(R.T, bx)
                ex, ey = s.exact_maps(R.T, bx)
                inside = (ex > -2) & (ex < cam.width + 1) & (ey > -2) & (ey < cam.height + 1)
                assert np.abs(m[..., 0] - ex)[inside].max() < 0.03
                assert np.abs(m[..., 1] - ey)[inside].max() < 0.03


def test_cylindrical_skips_frames_outside_its_extent():
    s = Stitcher(Cylindrical(480, max_lat_deg=30))
    assert not s.add(_uniform_frame(s.camera), _R(pitch_deg=-90))
    assert s.frames_outside == 1 and s.coverage == 0.0
    assert s.add(_uniform_frame(s.camera), np.eye(3))
