"""Ground-truth-free orientation check: photometric disagreement where frames overlap.

Each frame is placed (with its estimated rotation) on a low-resolution equirectangular
panorama and compared with the panorama accumulated before it, over their overlap. The frame
is exposure-normalised by the least-squares gain ``g = <p, n> / <n, n>`` over the overlap
(auto-exposure differs between frames; a gain is not an orientation error; clipped values
>= 250 are left out), and the frame's
error is ``mean |p - g n|`` in grey levels (0-255, over RGB). ``overlap_error`` is the mean over
frames weighted by overlap size. ``revisit_error`` compares each frame with the panorama built
only from frames older than ``revisit_s`` seconds: consecutive frames agree even under slow
drift, a revisit (the loop closure of a 360 degree sweep) shows the accumulated error.

Lower is better; on the synthetic rig it ranks true rotations < an estimate with small errors
< plain gyro integration (tests/test_panorama_consistency.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from core.data import Camera as CameraData
from core.errors import DataError

from .camera import Camera, PinholeCamera
from .pipeline import FrameOrientations, iter_frames
from .projection import Equirectangular
from .stitcher import Stitcher


@dataclass(frozen=True)
class OverlapResult:
    """Overlap consistency of a set of frames and rotations.

    Attributes:
        overlap_error: overlap-weighted mean abs difference, grey levels (NaN if no overlap).
        revisit_error: the same over revisited content only (older than ``revisit_s``).
        per_frame: (K,) per-frame error, NaN where a frame had too little overlap.
        frames_compared: frames with enough overlap.
        overlap_fraction: mean overlap of the compared frames, as a fraction of the frame.
    """

    overlap_error: float
    revisit_error: float
    per_frame: np.ndarray
    frames_compared: int
    overlap_fraction: float

    def to_dict(self) -> dict[str, float | int]:
        return {"overlap_error": self.overlap_error, "revisit_error": self.revisit_error,
                "frames_compared": self.frames_compared,
                "overlap_fraction": self.overlap_fraction}


def overlap_error(camera_data: CameraData, orientations: FrameOrientations,
                  camera: Camera | None = None, width: int = 720,
                  min_overlap: float = 0.1, revisit_s: float = 8.0) -> OverlapResult:
    """Photometric overlap consistency of frames placed with ``orientations``.

    Args:
        camera_data: frames (K, H, W, 3) uint8 and timestamps (seconds).
        orientations: rotation body -> world per frame (skipped frames are ignored).
        camera: the camera model of the frames (default :class:`PinholeCamera`).
        width: width of the comparison panorama (frames are area-downscaled to match its
            resolution, which also suppresses aliasing).
        min_overlap: minimum overlap, as a fraction of the frame's footprint, to score a frame.
        revisit_s: content older than this counts as revisited.
    """
    cam = camera if camera is not None else PinholeCamera()
    frames = camera_data.frames
    if frames.shape[1:3] != (cam.height, cam.width):
        raise DataError(camera_data.source, f"frames are {frames.shape[2]}x{frames.shape[1]}, "
                        f"the camera model is {cam.width}x{cam.height}")
    proj = Equirectangular(width)
    scale = min(1.0, (width / 360.0) / (cam.width / cam.hfov_deg))
    small_cam = cam.scaled(scale)
    st = Stitcher(proj, small_cam, blend="last")
    pano = np.zeros((proj.height, proj.width, 4), dtype=np.uint8)
    # the same panorama built only from frames older than revisit_s (a delayed copy)
    old_pano = np.zeros_like(pano)
    pending: deque[tuple[float, list]] = deque()
    K = len(camera_data)
    per = np.full(K, np.nan)
    rev_num = rev_den = 0.0
    num = den = 0.0
    fractions = []
    ts = np.asarray(camera_data.ts, dtype=np.float64)
    size = (small_cam.width, small_cam.height)
    for k, frame in iter_frames(frames, np.flatnonzero(orientations.used), read_ahead=True):
        while pending and pending[0][0] < ts[k] - revisit_s:
            _paste(old_pano, pending.popleft()[1])
        small = frame if scale == 1.0 else cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        parts = st.warp(small, orientations.R[k])
        n_new = sum(int(np.count_nonzero(w[..., 3] == 255)) for _, w in parts)
        acc = _Acc()
        racc = _Acc()
        for bx, warped in parts:
            new = warped[..., 3] == 255
            for target, a_ in ((pano, acc), (old_pano, racc)):
                view = target[bx.r0:bx.r1, bx.c0:bx.c1]
                ov = new & (view[..., 3] == 255)
                a_.add(view[ov, :3], warped[ov, :3])
        _paste(pano, parts)
        pending.append((float(ts[k]), parts))
        if n_new and acc.n >= min_overlap * n_new:
            e = acc.error()
            per[k] = e
            num += e * acc.n
            den += acc.n
            fractions.append(acc.n / n_new)
        if n_new and racc.n >= min_overlap * n_new:
            rev_num += racc.error() * racc.n
            rev_den += racc.n
    return OverlapResult(
        overlap_error=num / den if den else math.nan,
        revisit_error=rev_num / rev_den if rev_den else math.nan,
        per_frame=per,
        frames_compared=len(fractions),
        overlap_fraction=float(np.mean(fractions)) if fractions else 0.0,
    )


#: grey level from which a value counts as clipped (excluded from the gain fit and the error)
_CLIPPED = 250.0


def _paste(target: np.ndarray, parts: list) -> None:
    """Write warped frame parts where they are valid (the ``last`` blend)."""
    for bx, warped in parts:
        view = target[bx.r0:bx.r1, bx.c0:bx.c1]
        new = warped[..., 3] == 255
        view[new] = warped[new]


class _Acc:
    """Sums for the exposure-normalised difference of pixel pairs (p: panorama, n: frame)."""

    def __init__(self) -> None:
        self.p: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.n = 0

    def add(self, p: np.ndarray, q: np.ndarray) -> None:
        if p.size:
            self.p.append(p.astype(np.float32).ravel())
            self.q.append(q.astype(np.float32).ravel())
            self.n += p.shape[0]

    def error(self) -> float:
        p = np.concatenate(self.p)
        q = np.concatenate(self.q)
        keep = (p < _CLIPPED) & (q < _CLIPPED)  # clipped values do not follow a gain
        if np.count_nonzero(keep) >= 0.1 * p.size:
            p, q = p[keep], q[keep]
        qq = float(q @ q)
        g = float(p @ q) / qq if qq > 0 else 1.0
        return float(np.mean(np.abs(p - g * q)))
