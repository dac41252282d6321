"""The 3D panorama surface (sphere / cylinder) and frame outlines of core.panorama.surface,
plus the per-frame VICON error and the continuous Euler angles of core.evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import quaternion as Q
from core.data import Vicon
from core.evaluation import continuous_euler_deg, orientation_error_deg
from core.panorama import PinholeCamera, make_projection
from core.panorama.surface import frame_outline, projection_surface


def _texel_of_direction(mesh, d: np.ndarray, W: int, H: int) -> tuple[float, float]:
    """Texture pixel (col, row) the surface shows in world direction ``d``: barycentric
    interpolation of the uv of the triangle that the ray from the centre hits."""
    v, f, uv = mesh.vertices, mesh.faces, mesh.uv
    d = d / np.linalg.norm(d)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]  # Moller-Trumbore, all faces at once
    e1, e2 = p1 - p0, p2 - p0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    s = -p0
    a = np.einsum("ij,ij->i", s, h) / det
    q = np.cross(s, e1)
    b = (q @ d) / det
    t = np.einsum("ij,ij->i", e2, q) / det
    hit = ok & (a >= -1e-9) & (b >= -1e-9) & (a + b <= 1 + 1e-9) & (t > 0)
    if hit.any():
        k = int(np.flatnonzero(hit)[0])
        tri = f[k]
        w = (1 - a[k] - b[k]) * uv[tri[0]] + a[k] * uv[tri[1]] + b[k] * uv[tri[2]]
        return float(w[0] * W), float((1.0 - w[1]) * H)
    raise AssertionError("no triangle hit")


@pytest.mark.parametrize("name", ["spherical", "cylindrical"])
def test_a_world_direction_lands_on_its_panorama_texel(name):
    P = make_projection(name, 360)
    mesh = projection_surface(P, radius=2.0, n_lon=180, n_lat=90)
    # body x forward = world +x at yaw 0 is lon 0: the centre column; +y (left) is left of it
    for d in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, -0.8, 0.25], [-1.0, 0.05, -0.3]):
        d = np.array(d)
        col, row = P.to_pixel(d)
        c, r = _texel_of_direction(mesh, d, P.width, P.height)
        # the mesh is piecewise linear: within a fraction of a grid cell (2 px here)
        assert abs(((c - col + P.width / 2) % P.width) - P.width / 2) < 0.6, (name, d)
        assert abs(r - row) < 0.6, (name, d)
    c, _ = _texel_of_direction(mesh, np.array([1.0, 0, 0]), P.width, P.height)
    assert c == pytest.approx(P.width / 2, abs=0.6)
    c, _ = _texel_of_direction(mesh, np.array([0.0, 1.0, 0]), P.width, P.height)
    assert c == pytest.approx(P.width / 4, abs=0.6)  # lon +90 deg: a quarter from the left


@pytest.mark.parametrize("name", ["spherical", "cylindrical"])
def test_surface_faces_point_inwards_and_has_the_projection_shape(name):
    P = make_projection(name, 128)
    m = projection_surface(P, radius=3.0, n_lon=32, n_lat=16)
    v, f = m.vertices, m.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    big = np.linalg.norm(n, axis=1) > 1e-9  # pole triangles of the sphere are degenerate
    assert np.all(np.einsum("ij,ij->i", n[big], v[f[big]].mean(axis=1)) < 0)
    assert m.uv.min() >= 0.0 and m.uv.max() <= 1.0
    horiz = np.hypot(v[:, 0], v[:, 1])
    if name == "spherical":
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 3.0)
    else:
        np.testing.assert_allclose(horiz, 3.0)
        assert np.abs(v[:, 2]).max() == pytest.approx(3.0 * math.tan(P.max_lat))


def test_frame_outline_surrounds_the_optical_axis_and_splits_at_the_seam():
    P = make_projection("spherical", 720)
    cam = PinholeCamera(320, 240, 60.0, 45.0)
    yaw = math.radians(40.0)
    R = Q.to_matrix(np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]))
    lines = frame_outline(P, cam, R)
    assert len(lines) == 1
    pts = lines[0]
    col0, row0 = P.to_pixel(R[:, 0])  # optical axis = body x
    assert pts[:, 0].min() < col0 < pts[:, 0].max() and pts[:, 1].min() < row0 < pts[:, 1].max()
    # 60 deg wide at the horizon: 120 px of 720
    assert pts[:, 0].max() - pts[:, 0].min() == pytest.approx(120.0, abs=1.0)
    # looking backwards (lon 180): the outline crosses the seam and comes in two pieces
    Rb = Q.to_matrix(np.array([0.0, 0, 0, 1.0]))
    back = frame_outline(P, cam, Rb)
    assert len(back) == 2
    for p in back:
        assert np.all(np.abs(np.diff(p[:, 0])) < P.width / 2)
    assert sum(len(p) for p in back) >= 4 * 16


def test_orientation_error_and_continuous_yaw():
    ts = np.linspace(0.0, 10.0, 101)
    yaw = np.radians(np.linspace(0.0, 400.0, 101))  # more than a full turn
    q = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    e = continuous_euler_deg(q)
    np.testing.assert_allclose(e[:, 2], np.linspace(0.0, 400.0, 101), atol=1e-6)
    # VICON = the same motion turned 5 deg about world z plus a 2 deg roll
    tilt = np.array([math.cos(math.radians(1.0)), math.sin(math.radians(1.0)), 0.0, 0.0])
    qz = np.array([math.cos(math.radians(2.5)), 0, 0, math.sin(math.radians(2.5))])
    ref = Q.multiply(qz, Q.multiply(q, tilt))
    vic = Vicon(ts=ts, rots=Q.to_matrix(ref), source="v")
    err = orientation_error_deg(ts, q, vic, np.array([2.05, 7.5, 11.0]), yaw_offset_deg=5.0)
    np.testing.assert_allclose(err[:2], 2.0, atol=1e-6)
    assert np.isnan(err[2])  # outside the time range
