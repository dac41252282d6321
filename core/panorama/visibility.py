"""Overwrite plan for a batch stitch with ``blend="last"``: which pixels a later frame repaints.

With the ``last`` blend a panorama pixel ends up with the value of the last frame that samples
it fully (all four bilinear taps inside that frame), blended with whatever frames after that
touch it at their 1 px fringe. Every earlier write of the pixel is lost. A batch stitch knows
all orientations in advance, so it can skip those writes: for ``cell x cell`` pixel cells of
the panorama the plan records the index of the last frame that covers the whole cell
(``last_full``); frame ``k`` then only needs the cells with ``last_full <= k``
(:meth:`OverwritePlan.regions`). A skipped pixel is repainted completely by frame
``last_full > k``, whose sample does not depend on what was there, and every frame from
``last_full`` on still writes it: the panorama is **bit-identical** to adding every frame in
full (tested), at a fraction of the sampling work (a panning camera repaints ~80 % of each
frame's footprint with the next frames).

Coverage of a cell is tested at its corners (pixel-edge positions): a frame covers the cell if
all four corners project at least a margin inside the image. The pinhole's inside is a convex
cone, so it holds every great-circle arc between corners; a cell's sides are meridians (great
circles) and parallels, which bow from the chord between their corners by at most
``dlon^2 / 16`` radians (``dlon`` the cell's longitude width, worst at 45 deg latitude). The
angular camera's elevation limits are small circles, which bow by at most ``d^2 / 16`` over a
chord ``d`` (the cell diagonal). The margin is 1 px (bilinear taps, the stitcher's maps within
~0.01 px of exact) plus these bows in frame pixels (at the camera's largest pixels per
radian); cells are kept below 8 deg so the small-angle bounds hold (default 32 px at 1920 wide:
6 deg, margin 1.3 px pinhole, 1.7 px angular). Only a window of cells around each frame's
optical axis is tested; a frame whose view is larger than the window (rare: high latitudes)
marks fewer cells, which costs speed, never correctness.

Memory: the (H/cell, W/cell) int32 grid and per-chunk work arrays, independent of the number of
frames. Cost: ~10-20 us per frame, vectorised over chunks of frames.
"""

from __future__ import annotations

import math

import numpy as np

from .camera import Camera, PinholeCamera
from .projection import Projection
from .regions import OverwritePlan

#: default cell size, panorama pixels (1920 wide: 60 x 30 cells)
CELL_PX = 32
#: frames evaluated together (bounds the work arrays: CHUNK x window cells)
_CHUNK = 256
#: largest cell, degrees of longitude (keeps the bow bounds' small-angle approximations valid)
_MAX_CELL_DEG = 8.0


def _cell_diagonal(projection: Projection, cell: int) -> float:
    """Largest angular diagonal (radians) of a cell: its longitude width and the largest
    latitude height of ``cell`` rows anywhere in the projection."""
    lat = projection.row_to_lat(np.arange(0, projection.height + 1, dtype=np.float64))
    step = cell * 2.0 * math.pi / projection.width
    rows = np.abs(lat[cell:] - lat[:-cell]) if lat.size > cell else np.abs(lat[-1:] - lat[:1])
    return math.hypot(step, float(rows.max()))


def _bow_px(camera: Camera, dlon: float, diagonal: float) -> float:
    """Upper bound (frame pixels) on how far a cell's interior can lie outside the image when
    its corners are inside: parallels bow by ``dlon^2 / 16``; the angular camera's elevation
    limits (small circles) by ``diagonal^2 / 16``; times the camera's largest pixels/radian."""
    bow = dlon * dlon / 16.0
    if not isinstance(camera, PinholeCamera):
        bow += diagonal * diagonal / 16.0
    return bow * _max_px_per_rad(camera)


def _max_px_per_rad(camera: Camera) -> float:
    """Largest pixels per radian between neighbouring pixels (image corners, edges, centre)."""
    w, h = camera.width, camera.height
    u = np.array([0.0, w - 2.0, 0.0, w - 2.0, (w - 1) / 2.0, 0.0, w - 2.0])
    v = np.array([0.0, 0.0, h - 2.0, h - 2.0, (h - 1) / 2.0, (h - 1) / 2.0, (h - 1) / 2.0])
    r0 = camera.ray(u, v)
    du = np.einsum("ij,ij->i", r0, camera.ray(u + 1.0, v))
    dv = np.einsum("ij,ij->i", r0, camera.ray(u, v + 1.0))
    angle = np.arccos(np.clip(np.concatenate([du, dv]), -1.0, 1.0))
    return float(1.0 / max(float(angle.min()), 1e-9))


def plan_overwrites(projection: Projection, camera: Camera, R: np.ndarray,
                    cell: int = CELL_PX, margin_px: float = 1.0) -> OverwritePlan:
    """Build the :class:`OverwritePlan` of a batch.

    Args:
        projection: the panorama projection (pixel <-> world direction).
        camera: the camera model (body frame: looks along +x).
        R: (K, 3, 3) body -> world rotation of each frame, in the order they will be added.
        cell: cell size, panorama pixels (reduced to at most 8 deg of longitude).
        margin_px: how far inside the image (frame pixels) a cell's corners must project, on
            top of the bow allowance described in the module docstring.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"expected (K, 3, 3) rotations, got {R.shape}")
    cell = int(cell)
    if cell < 1:
        raise ValueError(f"cell must be >= 1 pixel, got {cell}")
    P = projection
    H, W = P.height, P.width
    cell = max(1, min(cell, int(W * _MAX_CELL_DEG / 360.0)))
    margin_px = margin_px + _bow_px(camera, cell * 2.0 * math.pi / W,
                                    _cell_diagonal(P, cell))
    nr, nc = -(-H // cell), -(-W // cell)
    last_full = np.full(nr * nc, -1, dtype=np.int32)
    K = R.shape[0]
    if K == 0:
        return OverwritePlan(cell, last_full.reshape(nr, nc))
    # cell corners: pixel-edge positions; column lattice index j (mod nc) is at min(j c, W)
    lat = P.row_to_lat(np.minimum(np.arange(nr + 1) * cell, H).astype(np.float64))
    lon = P.col_to_lon(np.minimum(np.arange(nc) * cell, W).astype(np.float64))
    cl, sl = np.cos(lat).astype(np.float32), np.sin(lat).astype(np.float32)
    co, so = np.cos(lon).astype(np.float32), np.sin(lon).astype(np.float32)
    # window of cells around the optical axis (body +x): cells fully seen lie within the
    # largest off-axis angle of the image border
    half = float(np.arccos(np.clip(camera.border_rays(8)[:, 0], -1.0, 1.0)).max())
    axis = R[:, :, 0]
    lat_a = np.arcsin(np.clip(axis[:, 2], -1.0, 1.0))
    lon_a = np.arctan2(axis[:, 1], axis[:, 0])
    lat_lo = np.clip(lat_a - half, -P.max_lat, P.max_lat)
    lat_hi = np.clip(lat_a + half, -P.max_lat, P.max_lat)
    rows_needed = (P.lat_to_row(lat_lo) - P.lat_to_row(lat_hi)) / cell + 2.0
    cos_edge = np.cos(np.minimum(np.abs(lat_a) + half, math.radians(85.0)))
    cols_needed = W * 2.0 * half / cos_edge / (2.0 * math.pi) / cell + 2.0
    wr = int(min(nr, math.ceil(float(np.quantile(rows_needed, 0.9)))))
    wc = int(min(nc, math.ceil(float(np.quantile(cols_needed, 0.9)))))
    row_c = P.lat_to_row(np.clip(lat_a, -P.max_lat, P.max_lat)) / cell
    col_c = P.lon_to_col(lon_a) / cell
    i0 = np.clip(np.round(row_c - wr / 2.0).astype(np.int64), 0, nr - wr)
    j0 = np.round(col_c - wc / 2.0).astype(np.int64)
    ar_r, ar_c = np.arange(wr + 1), np.arange(wc + 1)
    Rt = np.ascontiguousarray(np.transpose(R, (0, 2, 1))).astype(np.float32)
    for s in range(0, K, _CHUNK):
        e = min(K, s + _CHUNK)
        ii = i0[s:e, None] + ar_r  # (k, wr+1) lattice rows
        jj = (j0[s:e, None] + ar_c) % nc  # (k, wc+1) lattice columns
        c_l, s_l = cl[ii][:, :, None], sl[ii][:, :, None]
        c_o, s_o = co[jj][:, None, :], so[jj][:, None, :]
        m = Rt[s:e]
        d = np.empty((e - s, wr + 1, wc + 1, 3), dtype=np.float32)
        for a in range(3):  # body = R^T d_w, d_w = (cos lat cos lon, cos lat sin lon, sin lat)
            d[..., a] = c_l * (m[:, a, 0, None, None] * c_o + m[:, a, 1, None, None] * s_o) \
                + m[:, a, 2, None, None] * s_l
        ins = camera.inside(d, margin_px)
        full = ins[:, :-1, :-1] & ins[:, 1:, :-1] & ins[:, :-1, 1:] & ins[:, 1:, 1:]
        k, a, b = np.nonzero(full)
        if k.size:
            flat = ii[k, a] * nc + jj[k, b]
            np.maximum.at(last_full, flat, (k + s).astype(np.int32))
    return OverwritePlan(cell, last_full.reshape(nr, nc))
