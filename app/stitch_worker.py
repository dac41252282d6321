"""Keeps a :class:`core.panorama.Stitcher` filled up to a target time, in a worker thread.

The app sets a *target*: "all camera frames with timestamp <= t" (following the timeline) or
"every frame" (the Stitch all button). The worker feeds frames one by one with ``add(frame,
R)``, where ``R`` comes from the current estimate slerped at the frame's timestamp; scrubbing
backwards or a new estimate / projection resets the stitcher and refills it. The full-resolution
panorama stays here; the views ask for a small preview and the exporter for the full image.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from core import quaternion as Q
from core.data import Camera

#: Frames added between two checks for a new target (keeps scrubbing responsive).
BATCH = 8


@dataclass(frozen=True)
class StitchProgress:
    """Immutable progress report.

    Attributes:
        done: frames fed so far (used or skipped).
        target: frames requested.
        total: frames in the camera stream.
        used: frames actually stitched (a rotation was available).
        coverage: fraction of the panorama covered (0..1).
        projection: ``"spherical"`` or ``"cylindrical"``.
        version: increases whenever the panorama image changed.
    """

    done: int = 0
    target: int = 0
    total: int = 0
    used: int = 0
    coverage: float = 0.0
    projection: str = "spherical"
    version: int = 0


def make_projection(name: str, width: int = 1920) -> Any:
    """``"spherical"`` (equirectangular) or ``"cylindrical"`` projection of ``width`` pixels."""
    from core.panorama import make_projection as core_make_projection

    return core_make_projection(name, width)


def camera_model(camera: Camera) -> Any:
    """The pinhole model of ``camera``'s frame size with the project's default FOV."""
    from core.panorama import PinholeCamera

    _, h, w, _ = camera.frames.shape
    return PinholeCamera(width=int(w), height=int(h))


def make_stitcher(projection: Any, camera: Camera) -> Any:
    """A mean-blend stitcher with exposure matching for ``camera``'s frame size (pinhole, the
    project's default FOV): exposure seams would look like misalignment in the live view
    (embedded rig: 45 dB against the world image instead of 35; ~2.5 ms per frame)."""
    from core.panorama.stitcher import Stitcher

    return Stitcher(projection, camera_model(camera), blend="mean", exposure="match")


class StitchWorker:
    """Fills the panorama frame by frame in a daemon thread.

    Args:
        camera: the camera stream (frames are indexed one at a time, never copied whole).
        on_update: called from the worker thread after every batch of frames.
        width: panorama width in pixels.
    """

    def __init__(
        self,
        camera: Camera,
        on_update: Callable[[StitchProgress], None] | None = None,
        width: int = 1920,
        projection: str = "spherical",
    ) -> None:
        from core.panorama.pipeline import FrameReader

        self.camera = camera
        # block-transposed sequential reads of the course's (H, W, 3, K) layout: ~120 us per
        # frame instead of ~700 us for a strided gather (one 15 MB block kept)
        self._frames = FrameReader(camera.frames)
        self.width = int(width)
        self._on_update = on_update
        self._lock = threading.RLock()  # guards the stitcher and the fields below
        self._wake = threading.Condition(self._lock)
        self._projection_name = projection
        self._stitcher: Any = None
        self._rotations: np.ndarray | None = None  # (K, 3, 3), NaN rows = no orientation
        self._target = 0
        self._done = 0
        self._used = 0
        self._dirty_reset = True
        self._closed = False
        self._version = 0
        self.error: str | None = None
        self.progress = StitchProgress(total=len(camera), projection=projection)
        self._thread = threading.Thread(target=self._loop, name="stitcher", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ control
    def set_orientation(self, ts: np.ndarray, quat: np.ndarray) -> None:
        """New trajectory (ts (N,), quat (N, 4) wxyz body -> world): restitch with it."""
        q = Q.slerp(np.asarray(ts, np.float64), np.asarray(quat, np.float64), self.camera.ts)
        rots = Q.to_matrix(np.nan_to_num(q, nan=1.0))
        rots[~np.isfinite(q).all(axis=1)] = np.nan
        with self._lock:
            self._rotations = rots
            self._dirty_reset = True
            self._wake.notify_all()

    def set_rotations(self, rotations: np.ndarray) -> None:
        """New per-frame camera -> world rotations (K, 3, 3) (NaN rows are skipped): restitch.

        For estimates that place frames themselves (the camera-aided one: its time offset and
        camera-to-body rotation, :meth:`core.vision.CameraRefinement.frame_rotations`)."""
        rots = np.array(rotations, dtype=np.float64)
        if rots.shape != (len(self.camera), 3, 3):
            raise ValueError(f"expected ({len(self.camera)}, 3, 3) rotations, got {rots.shape}")
        with self._lock:
            self._rotations = rots
            self._dirty_reset = True
            self._wake.notify_all()

    def frame_rotation(self, k: int) -> np.ndarray | None:
        """(3, 3) camera -> world rotation frame ``k`` is stitched with, or None."""
        rots = self._rotations
        if rots is None or not 0 <= k < len(rots) or not np.isfinite(rots[k]).all():
            return None
        return rots[k].copy()

    def frame_outline(self, k: int) -> list[np.ndarray]:
        """Frame ``k``'s border on the full-resolution panorama: polylines of (col, row)
        pixels (:func:`core.panorama.surface.frame_outline`); empty without a rotation."""
        from core.panorama.surface import frame_outline

        R = self.frame_rotation(k)
        if R is None:
            return []
        proj = make_projection(self._projection_name, self.width)
        return frame_outline(proj, camera_model(self.camera), R)

    @property
    def panorama_size(self) -> tuple[int, int]:
        """(W, H) of the full-resolution panorama in the current projection."""
        proj = make_projection(self._projection_name, self.width)
        return int(proj.width), int(proj.height)

    def set_projection(self, name: str) -> None:
        make_projection(name, 8)  # validates the name
        with self._lock:
            if name != self._projection_name:
                self._projection_name = name
                self._stitcher = None
                self._dirty_reset = True
                self._wake.notify_all()

    @property
    def projection(self) -> str:
        return self._projection_name

    def set_target_time(self, t: float) -> None:
        """Stitch every frame with timestamp <= ``t`` (same clock as the camera)."""
        self.set_target_count(int(np.searchsorted(self.camera.ts, t, side="right")))

    def set_target_count(self, n: int) -> None:
        n = int(np.clip(n, 0, len(self.camera)))
        with self._lock:
            if n < self._done:
                self._dirty_reset = True
            self._target = n
            self._wake.notify_all()

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until the stitcher reached its target (tests, export)."""
        end = time.monotonic() + timeout
        with self._lock:
            while self._dirty_reset or self._done < self._target:
                left = end - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._wake.wait(min(left, 0.1))
        return True

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._wake.notify_all()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    # ------------------------------------------------------------------ read
    def image(self) -> np.ndarray | None:
        """Full-resolution RGBA panorama (H, W, 4) uint8, or None before the first frame."""
        with self._lock:
            if self._stitcher is None:
                return None
            return np.array(self._stitcher.image())

    def preview(self, max_width: int = 640) -> np.ndarray | None:
        """Downscaled RGBA panorama for the live view."""
        with self._lock:
            if self._stitcher is None:
                return None
            return np.array(self._stitcher.preview(max_width))

    # ------------------------------------------------------------------ worker
    def _loop(self) -> None:
        while True:
            with self._lock:
                while not self._closed and not self._dirty_reset and self._done >= self._target:
                    self._wake.wait()
                if self._closed:
                    return
                try:
                    if self._dirty_reset:
                        self._reset_locked()
                        continue
                    self._add_batch_locked()
                except Exception as err:  # report, keep the server alive
                    self.error = f"panorama: {err}"
                    self._target = self._done
                    self._publish_locked()
                    continue
            time.sleep(0)  # let GUI readers take the lock between batches

    def _reset_locked(self) -> None:
        self._dirty_reset = False
        if self._stitcher is None:
            self._stitcher = make_stitcher(
                make_projection(self._projection_name, self.width), self.camera
            )
        else:
            self._stitcher.reset()
        self._done = 0
        self._used = 0
        self._version += 1
        self.error = None
        self._publish_locked()

    def _add_batch_locked(self) -> None:
        end = min(self._target, self._done + BATCH)
        rots = self._rotations
        for k in range(self._done, end):
            if rots is not None and np.isfinite(rots[k]).all():
                self._stitcher.add(self._frames[k], rots[k])
                self._used += 1
        self._done = end
        self._version += 1
        self._publish_locked()

    def _publish_locked(self) -> None:
        cov = float(self._stitcher.coverage) if self._stitcher is not None else 0.0
        self.progress = StitchProgress(
            done=self._done, target=self._target, total=len(self.camera), used=self._used,
            coverage=cov, projection=self._projection_name, version=self._version,
        )
        self._wake.notify_all()
        cb = self._on_update
        if cb is not None:
            cb(self.progress)
