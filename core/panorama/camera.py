"""Camera models: pixel (column u, row v) <-> ray direction in the body frame.

Fixed conventions (shared with the stitcher, the renderer and the app): the camera looks along body
+x (the rig's forward axis, see docs/panorama.md); image right is body -y, image up is body +z.
Pixel ``(u, v)`` is column ``u`` (0 at the left), row ``v`` (0 at the top); integer coordinates are
pixel centres. A body ray ``d`` maps to the world by ``d_w = R d`` with ``R`` the body -> world
rotation at the frame's timestamp.

- :class:`PinholeCamera` (default): ``fx = (W/2) / tan(hfov/2)``, ``fy = (H/2) / tan(vfov/2)``,
  ``cx = (W-1)/2``, ``cy = (H-1)/2`` and ``d = normalise([1, -(u-cx)/fx, -(v-cy)/fy])``.
- :class:`AngularCamera`: the seed report's linear pixel -> angle mapping (its equations 10-11),
  with pixel centres symmetric about the optical axis and the signs of the conventions above:
  azimuth ``az = -(u-cx) hfov/W``, elevation ``el = -(v-cy) vfov/H``,
  ``d = [cos el cos az, cos el sin az, sin el]``. (The seed's own mapping is mirrored.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Self

import numpy as np


def _grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return u, v


def _border_uv(width: int, height: int, n_per_edge: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop of border points (outer pixel edges), clockwise from the top-left corner."""
    t = np.linspace(0.0, 1.0, n_per_edge, endpoint=False)
    x0, x1 = -0.5, width - 0.5
    y0, y1 = -0.5, height - 0.5
    u = np.concatenate([x0 + t * (x1 - x0), np.full_like(t, x1), x1 - t * (x1 - x0),
                        np.full_like(t, x0)])
    v = np.concatenate([np.full_like(t, y0), y0 + t * (y1 - y0), np.full_like(t, y1),
                        y1 - t * (y1 - y0)])
    return u, v


@dataclass(frozen=True)
class _CameraBase:
    """Image size and fields of view shared by both camera models, and what follows from them
    (principal point, pixel grids, border rays, blending weight); ``ray`` is the model."""

    width: int = 320
    height: int = 240
    hfov_deg: float = 60.0
    vfov_deg: float = 45.0

    @property
    def cx(self) -> float:
        """Principal point (optical-axis) column, ``(W-1)/2``."""
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        """Principal point (optical-axis) row, ``(H-1)/2``."""
        return (self.height - 1) / 2.0

    def ray(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def rays(self) -> np.ndarray:
        """Unit body-frame rays of every pixel centre, ``(H, W, 3)`` float64."""
        return self.ray(*_grid(self.width, self.height))

    def border_rays(self, n_per_edge: int = 32) -> np.ndarray:
        """Unit body rays along the image border (outer pixel edges) as a closed loop, (4n, 3)."""
        return self.ray(*_border_uv(self.width, self.height, n_per_edge))

    def scaled(self, factor: float) -> Self:
        """The same camera at ``factor`` times the resolution (same fields of view)."""
        return replace(self, width=max(1, round(self.width * factor)),
                       height=max(1, round(self.height * factor)))

    def inside(self, d: np.ndarray, margin_px: float = 1.0) -> np.ndarray:
        """Whether body-frame directions ``(..., 3)`` (any positive length) project at least
        ``margin_px`` pixels inside the image, ``margin_px <= u <= W-1-margin_px`` and the same
        for ``v`` (pixel centres at integers): a bilinear sample there uses image pixels only.
        Bool array of shape ``d.shape[:-1]``."""
        u, v, front = self.project(d)
        with np.errstate(invalid="ignore"):
            return front & (u >= margin_px) & (u <= self.width - 1 - margin_px) \
                & (v >= margin_px) & (v <= self.height - 1 - margin_px)

    def centre_weight(self) -> np.ndarray:
        """Blending weight ``(H, W)`` float32: tent ``(1-|x|)(1-|y|)`` of the normalised pixel
        offset from the image centre, 1 at the centre, 0 half a pixel beyond the border."""
        return _tent(self.width, self.height)


@dataclass(frozen=True)
class PinholeCamera(_CameraBase):
    """Pinhole camera looking along body +x (image right = body -y, image up = body +z).

    Attributes:
        width: image width W in pixels (columns).
        height: image height H in pixels (rows).
        hfov_deg: horizontal field of view, degrees.
        vfov_deg: vertical field of view, degrees.
    """

    model = "pinhole"

    @property
    def fx(self) -> float:
        """Horizontal focal length in pixels, ``(W/2) / tan(hfov/2)``."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        """Vertical focal length in pixels, ``(H/2) / tan(vfov/2)``."""
        return (self.height / 2.0) / math.tan(math.radians(self.vfov_deg) / 2.0)

    def ray(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit body-frame rays ``(..., 3)`` of pixel coordinates (column ``u``, row ``v``)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        d = np.stack([np.ones_like(u), -(u - self.cx) / self.fx, -(v - self.cy) / self.fy], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Body-frame directions ``(..., 3)`` -> ``(u, v, in_front)``; ``u, v`` are NaN behind."""
        d = np.asarray(d, dtype=np.float64)
        x = d[..., 0]
        front = x > 1e-12
        xs = np.where(front, x, np.nan)
        u = self.cx - self.fx * d[..., 1] / xs
        v = self.cy - self.fy * d[..., 2] / xs
        return u, v, front

    def inside(self, d: np.ndarray, margin_px: float = 1.0) -> np.ndarray:
        """:meth:`_CameraBase.inside` as linear inequalities in ``d`` (no division, any float
        dtype): ``|fx y| <= (cx - m) x`` and ``|fy z| <= (cy - m) x`` with ``x > 0``."""
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        mu, mv = self.cx - margin_px, self.cy - margin_px
        return (x > 0) & (np.abs(y) * self.fx <= mu * x) & (np.abs(z) * self.fy <= mv * x)


@dataclass(frozen=True)
class AngularCamera(_CameraBase):
    """The seed's linear pixel -> angle camera (equations 10-11), in this project's signs.

    Azimuth ``az = -(u - cx) hfov / W`` and elevation ``el = -(v - cy) vfov / H`` (radians;
    ``cx = (W-1)/2``, ``cy = (H-1)/2``), body ray ``[cos el cos az, cos el sin az, sin el]``:
    looking along body +x, image right = body -y, image up = body +z.

    Attributes:
        width: image width W in pixels.
        height: image height H in pixels.
        hfov_deg: horizontal field of view, degrees (< 180).
        vfov_deg: vertical field of view, degrees (< 180).
    """

    model = "angular"

    @property
    def px_per_rad_x(self) -> float:
        """Columns per radian of azimuth, ``W / hfov``."""
        return self.width / math.radians(self.hfov_deg)

    @property
    def px_per_rad_y(self) -> float:
        """Rows per radian of elevation, ``H / vfov``."""
        return self.height / math.radians(self.vfov_deg)

    def ray(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit body-frame rays ``(..., 3)`` of pixel coordinates (column ``u``, row ``v``)."""
        az = -(np.asarray(u, dtype=np.float64) - self.cx) / self.px_per_rad_x
        el = -(np.asarray(v, dtype=np.float64) - self.cy) / self.px_per_rad_y
        ce = np.cos(el)
        return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)

    def project(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Body-frame directions ``(..., 3)`` -> ``(u, v, in_front)`` (NaN where ``x <= 0``);
        float32 input stays float32 (the stitcher's coarse maps), anything else is float64."""
        d = _float_array(d)
        front = d[..., 0] > 1e-12
        az = np.arctan2(d[..., 1], d[..., 0])
        el = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
        u = np.where(front, d.dtype.type(self.cx) - az * d.dtype.type(self.px_per_rad_x),
                     d.dtype.type(np.nan))
        v = np.where(front, d.dtype.type(self.cy) - el * d.dtype.type(self.px_per_rad_y),
                     d.dtype.type(np.nan))
        return u, v, front



CameraModel = PinholeCamera | AngularCamera
#: alias used inside this package
Camera = CameraModel


def _float_array(d: np.ndarray) -> np.ndarray:
    """``d`` as float32 if it is float32, else as float64."""
    d = np.asarray(d)
    return d if d.dtype == np.float32 else d.astype(np.float64, copy=False)


def _tent(width: int, height: int) -> np.ndarray:
    x = 1.0 - np.abs((np.arange(width) - (width - 1) / 2.0) / (width / 2.0))
    y = 1.0 - np.abs((np.arange(height) - (height - 1) / 2.0) / (height / 2.0))
    return (y[:, None] * x[None, :]).astype(np.float32)


def make_camera(model: str = "pinhole", width: int = 320, height: int = 240,
                hfov_deg: float = 60.0, vfov_deg: float = 45.0) -> Camera:
    """Camera by model name, ``"pinhole"`` (default) or ``"angular"``."""
    if model == "pinhole":
        return PinholeCamera(width, height, hfov_deg, vfov_deg)
    if model == "angular":
        return AngularCamera(width, height, hfov_deg, vfov_deg)
    raise ValueError(f"unknown camera model {model!r} (pinhole or angular)")
