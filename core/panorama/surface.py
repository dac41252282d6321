"""Geometry for showing a panorama in 3D: the textured projection surface and frame outlines.

* :func:`projection_surface` is the surface a panorama texture lies on, seen from inside: a
  sphere for the equirectangular projection, a cylinder (height ``+-r tan(max_lat)``) for the
  cylindrical one, centred on the rig at the world origin, in world coordinates (z up). Its
  texture coordinates follow the projection exactly: a vertex in world direction ``d`` gets
  ``uv = (col / W, 1 - row / H)`` with ``(col, row) = projection.to_pixel(d)`` (u to the right,
  v up from the bottom row: the OpenGL / trimesh convention; glTF export flips v). Triangles
  wind so their normals point inwards (towards the centre): a viewer inside sees the front
  faces, a viewer outside sees the far inner wall through the culled near side.
* :func:`frame_outline` is a camera frame's border on the panorama: the camera's border rays
  rotated to the world by ``R`` and projected, split into polylines where they cross the
  lon = +-pi seam. It is the exact outline of what :class:`core.panorama.Stitcher` paints for
  that frame (its :meth:`~core.panorama.Stitcher.footprint` is the bounding box of the same
  rays plus a margin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .projection import Cylindrical, Projection


@dataclass(frozen=True)
class SurfaceMesh:
    """A triangle mesh with texture coordinates.

    Attributes:
        vertices: (V, 3) float64 world positions (metres, z up), centred on the origin.
        faces: (F, 3) int64 vertex indices, wound so the normals point towards the centre.
        uv: (V, 2) float64 texture coordinates in [0, 1]: u = col / W (left to right),
            v = 1 - row / H (bottom to top).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def projection_surface(projection: Projection, radius: float = 3.0, n_lon: int = 96,
                       n_lat: int = 48) -> SurfaceMesh:
    """The surface the panorama of ``projection`` is seen on, as a textured mesh.

    Args:
        projection: :class:`~core.panorama.Equirectangular` (sphere of ``radius``) or
            :class:`~core.panorama.Cylindrical` (cylinder of ``radius``, height
            ``+-radius tan(max_lat)``).
        radius: metres.
        n_lon: segments around (columns of the grid, the seam column is duplicated so the
            texture does not wrap backwards across it).
        n_lat: segments from the top row to the bottom row of the panorama.

    Returns:
        :class:`SurfaceMesh` with ``(n_lat + 1) * (n_lon + 1)`` vertices on a regular grid of
        panorama pixel coordinates (rows 0..H, columns 0..W).
    """
    if n_lon < 3 or n_lat < 1:
        raise ValueError("projection_surface needs n_lon >= 3 and n_lat >= 1")
    W, H = projection.width, projection.height
    cols = np.linspace(0.0, W, n_lon + 1)
    rows = np.linspace(0.0, H, n_lat + 1)
    cc, rr = np.meshgrid(cols, rows)  # (n_lat + 1, n_lon + 1)
    d = projection.from_pixel(cc, rr)  # unit world directions
    if isinstance(projection, Cylindrical):
        horiz = np.hypot(d[..., 0], d[..., 1])[..., None]
        pts = d / horiz  # on the unit cylinder: (cos lon, sin lon, tan lat)
    else:
        pts = d
    vertices = (float(radius) * pts).reshape(-1, 3)
    uv = np.stack([cc / W, 1.0 - rr / H], axis=-1).reshape(-1, 2)
    stride = n_lon + 1
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    a = (i * stride + j).ravel()  # top-left of each cell (row i, column j)
    b = a + 1                     # top-right
    c = a + stride                # bottom-left
    e = c + 1                     # bottom-right
    # Columns run towards decreasing longitude, rows downwards: (a, b, c) is counter-clockwise
    # seen from outside, so (a, c, b) puts the normal inwards (tested).
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, e], 1)]).astype(np.int64)
    return SurfaceMesh(vertices=vertices, faces=faces, uv=uv)


def frame_outline(projection: Projection, camera: Camera, R: np.ndarray,
                  n_per_edge: int = 16) -> list[np.ndarray]:
    """A frame's border on the panorama, as polylines of continuous pixel coordinates.

    Args:
        projection: the panorama's projection.
        camera: the camera model (its border rays, camera frame: x forward, y left, z up).
        R: (3, 3) camera -> world rotation of the frame (body -> world times R_body_cam).
        n_per_edge: border samples per image edge.

    Returns:
        Polylines ``(M, 2)`` of ``(col, row)`` (float64, columns in [0, W)), in order around
        the border; the closed loop is cut where it crosses the lon = +-pi seam (more than half
        the width between neighbours), so each polyline can be drawn without wrapping. Rows may
        lie outside ``[0, H)`` for a cylindrical projection (beyond its latitude range).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise ValueError(f"frame_outline needs a finite (3, 3) rotation, got {R.shape}")
    world = camera.border_rays(n_per_edge) @ R.T
    col, row = projection.to_pixel(world)
    col = np.mod(col, projection.width)
    pts = np.stack([col, row], axis=-1)
    pts = np.concatenate([pts, pts[:1]])  # close the loop
    jumps = np.flatnonzero(np.abs(np.diff(pts[:, 0])) > projection.width / 2) + 1
    pieces = np.split(pts, jumps)
    if len(pieces) > 1:  # the loop's first and last pieces are one piece across the start
        pieces = [np.concatenate([pieces[-1], pieces[0][1:]]), *pieces[1:-1]]
    return [p for p in pieces if len(p) >= 2]
