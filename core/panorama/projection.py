"""Panorama projections: world direction <-> panorama pixel.

Both projections share one longitude convention, so a panorama reads the same in either: ``lon =
atan2(y, x)`` of the world direction and ``column = W (0.5 - lon / 2pi)``. World +x is the centre
column, world +y (left) lies left of centre, up is row 0: the panorama as seen from inside the
sphere, not mirrored. Continuous pixel coordinates place pixel ``i`` on ``[i, i+1)``, its centre at
``i + 0.5``.

- :class:`Equirectangular`: ``lat = asin(z)``, ``row = H (0.5 - lat / pi)``.
- :class:`Cylindrical`: ``row = H (0.5 - tan(lat) / (2 tan(max_lat)))``; latitudes beyond
  ``+-max_lat`` are outside the image. The default height gives square pixels at the equator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TWO_PI = 2.0 * math.pi


class _Projection:
    """Shared longitude handling; subclasses define the latitude <-> row mapping."""

    width: int
    height: int
    name: str = ""
    #: largest |latitude| (radians) the projection shows
    max_lat: float = math.pi / 2

    # --- longitude <-> column --------------------------------------------------------------
    def lon_to_col(self, lon: np.ndarray) -> np.ndarray:
        """Continuous column of longitude (radians): ``W (0.5 - lon / 2pi)``."""
        return self.width * (0.5 - np.asarray(lon, dtype=np.float64) / TWO_PI)

    def col_to_lon(self, col: np.ndarray) -> np.ndarray:
        """Longitude (radians) of a continuous column (inverse of :meth:`lon_to_col`)."""
        return TWO_PI * (0.5 - np.asarray(col, dtype=np.float64) / self.width)

    def col_lon(self) -> np.ndarray:
        """(W,) longitude of every column centre, radians."""
        return self.col_to_lon(np.arange(self.width) + 0.5)

    def row_lat(self) -> np.ndarray:
        """(H,) latitude of every row centre, radians."""
        return self.row_to_lat(np.arange(self.height) + 0.5)

    def lat_to_row(self, lat: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def row_to_lat(self, row: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # --- direction <-> pixel ---------------------------------------------------------------
    def to_pixel(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World directions ``(..., 3)`` (any positive length) -> continuous ``(col, row)``.

        Rows outside ``[0, H)`` mean the direction is beyond the projection's latitude range.
        """
        d = np.asarray(d, dtype=np.float64)
        lon = np.arctan2(d[..., 1], d[..., 0])
        lat = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
        return self.lon_to_col(lon), self.lat_to_row(lat)

    def from_pixel(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Unit world directions ``(..., 3)`` of continuous pixel coordinates."""
        lon = self.col_to_lon(col)
        lat = self.row_to_lat(row)
        c = np.cos(lat)
        return np.stack([c * np.cos(lon), c * np.sin(lon), np.sin(lat)], axis=-1)

    def directions(self, dtype: type = np.float32) -> np.ndarray:
        """Unit world direction of every pixel centre, ``(H, W, 3)``."""
        lon = self.col_lon()
        lat = self.row_lat()
        c = np.cos(lat)[:, None]
        out = np.empty((self.height, self.width, 3), dtype=dtype)
        out[..., 0] = c * np.cos(lon)[None, :]
        out[..., 1] = c * np.sin(lon)[None, :]
        out[..., 2] = np.sin(lat)[:, None]
        return out

    def row_solid_angle(self) -> np.ndarray:
        """(H,) solid angle of one pixel in each row, steradians (sums to the shown area)."""
        edges = np.sin(np.clip(self.row_to_lat(np.arange(self.height + 1)), -math.pi / 2,
                               math.pi / 2))
        return np.abs(np.diff(edges)) * (TWO_PI / self.width)


@dataclass(frozen=True)
class Equirectangular(_Projection):
    """Equirectangular (spherical) panorama, W x H (default 1920 x 960, H = W/2).

    ``row = H (0.5 - lat / pi)`` with ``lat = asin(z)``; ``column = W (0.5 - lon / 2pi)``.
    """

    width: int = 1920
    height: int = 0
    name: str = field(default="spherical", init=False)

    def __post_init__(self) -> None:
        if self.height <= 0:
            object.__setattr__(self, "height", max(1, self.width // 2))
        if self.width < 2:
            raise ValueError("panorama width must be at least 2")

    def lat_to_row(self, lat: np.ndarray) -> np.ndarray:
        """Continuous row of latitude (radians): ``H (0.5 - lat / pi)``."""
        return self.height * (0.5 - np.asarray(lat, dtype=np.float64) / math.pi)

    def row_to_lat(self, row: np.ndarray) -> np.ndarray:
        """Latitude (radians) of a continuous row."""
        return math.pi * (0.5 - np.asarray(row, dtype=np.float64) / self.height)


@dataclass(frozen=True)
class Cylindrical(_Projection):
    """Cylindrical panorama: equirectangular longitude, height from ``tan(lat)``.

    ``row = H (0.5 - tan(lat) / (2 tan(max_lat)))``; rows cover ``|lat| <= max_lat_deg``.
    The default height ``round(W tan(max_lat) / pi)`` gives square pixels at the equator.

    Attributes:
        width: W in pixels.
        height: H in pixels (0 = default).
        max_lat_deg: vertical extent, degrees above and below the horizon (< 90).
    """

    width: int = 1920
    height: int = 0
    max_lat_deg: float = 60.0
    name: str = field(default="cylindrical", init=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.max_lat_deg < 89.0:
            raise ValueError("cylindrical max_lat_deg must be in (0, 89)")
        if self.width < 2:
            raise ValueError("panorama width must be at least 2")
        if self.height <= 0:
            h = round(self.width * math.tan(math.radians(self.max_lat_deg)) / math.pi)
            object.__setattr__(self, "height", max(1, h))

    @property
    def max_lat(self) -> float:  # type: ignore[override]
        """Vertical extent in radians."""
        return math.radians(self.max_lat_deg)

    def lat_to_row(self, lat: np.ndarray) -> np.ndarray:
        """Continuous row of latitude (radians): ``H (0.5 - tan(lat) / (2 tan(max_lat)))``."""
        t = np.tan(np.clip(np.asarray(lat, dtype=np.float64), -1.5707, 1.5707))
        return self.height * (0.5 - t / (2.0 * math.tan(self.max_lat)))

    def row_to_lat(self, row: np.ndarray) -> np.ndarray:
        """Latitude (radians) of a continuous row."""
        t = (0.5 - np.asarray(row, dtype=np.float64) / self.height) * 2.0 * math.tan(self.max_lat)
        return np.arctan(t)


Projection = Equirectangular | Cylindrical


def make_projection(name: str = "spherical", width: int = 1920, height: int = 0,
                    max_lat_deg: float = 60.0) -> Projection:
    """Projection by name: ``"spherical"`` (equirectangular, alias ``"equirectangular"``) or
    ``"cylindrical"``; ``height`` 0 picks the default for the width."""
    if name in ("spherical", "equirectangular"):
        return Equirectangular(width, height)
    if name == "cylindrical":
        return Cylindrical(width, height, max_lat_deg)
    raise ValueError(f"unknown projection {name!r} (spherical or cylindrical)")
