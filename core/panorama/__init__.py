"""Panorama stitching: camera models, projections, incremental stitcher, overlap error, render.

Conventions (one set for every module here, see ``docs/panorama.md``): rotations ``R`` are body ->
world ``(3, 3)``; quaternions ``(w, x, y, z)``. The camera looks along body +x, image right = body
-y, image up = body +z. Panoramas use ``column = W (0.5 - lon / 2pi)`` with ``lon = atan2(y, x)``
(world +x at the centre, +y left of centre, up at row 0). See ``docs/panorama.md``.
"""

from .camera import AngularCamera, CameraModel, PinholeCamera, make_camera
from .consistency import OverlapResult, overlap_error
from .pipeline import (
    FrameOrientations,
    FrameReader,
    StitchReport,
    frame_orientations,
    iter_frames,
    stitch,
)
from .projection import Cylindrical, Equirectangular, Projection, make_projection
from .render import render_camera_frames, render_view
from .stitcher import BLENDS, Stitcher

__all__ = [
    "AngularCamera",
    "BLENDS",
    "FrameOrientations",
    "FrameReader",
    "OverlapResult",
    "StitchReport",
    "Stitcher",
    "frame_orientations",
    "iter_frames",
    "overlap_error",
    "stitch",
    "CameraModel",
    "Cylindrical",
    "Equirectangular",
    "PinholeCamera",
    "Projection",
    "make_camera",
    "make_projection",
    "render_camera_frames",
    "render_view",
]
