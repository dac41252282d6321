"""Batch stitching: orientation per camera frame, memory-friendly frame access, the stitch loop.

The orientation of each frame is the slerp of the trajectory (estimate or VICON, wxyz body ->
world) at the frame's timestamp; frames outside the trajectory's time range are skipped and
counted. Frames are read block by block: the course stores frames as ``(H, W, 3, K)`` so one
frame of the ``(K, H, W, 3)`` view touches a byte in every cache line of the whole stack;
transposing blocks of frames keeps the reads sequential and the memory bounded.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from core import quaternion as quat
from core.data import Camera, Trajectory
from core.errors import DataError

from .stitcher import Stitcher
from .visibility import plan_overwrites

#: frames transposed at a time when the stack is in the course's (H, W, 3, K) layout
FRAME_BLOCK = 64


@dataclass(frozen=True)
class FrameOrientations:
    """Orientation per camera frame.

    Attributes:
        R: (K, 3, 3) rotation body -> world per frame (NaN rows where skipped).
        used: (K,) bool, True where the frame time lies inside the trajectory's range.
    """

    R: np.ndarray
    used: np.ndarray

    @property
    def n_used(self) -> int:
        return int(self.used.sum())

    @property
    def n_skipped(self) -> int:
        return int((~self.used).sum())


def frame_orientations(cam_ts: np.ndarray, traj_ts: np.ndarray, traj_quat: np.ndarray,
                       time_offset: float = 0.0) -> FrameOrientations:
    """Slerp the trajectory at the camera timestamps (seconds, same clock).

    Args:
        cam_ts: (K,) frame timestamps, seconds.
        traj_ts: (N,) trajectory timestamps, seconds, increasing.
        traj_quat: (N, 4) wxyz body -> world.
        time_offset: added to ``cam_ts`` before the lookup (trajectory clock minus camera
            clock), seconds.
    """
    cam_ts = np.asarray(cam_ts, dtype=np.float64)
    q = quat.slerp(np.asarray(traj_ts, dtype=np.float64), np.asarray(traj_quat, np.float64),
                   cam_ts + time_offset)
    used = np.all(np.isfinite(q), axis=1)
    R = np.full((cam_ts.shape[0], 3, 3), np.nan)
    if used.any():
        R[used] = quat.to_matrix(q[used])
    return FrameOrientations(R=R, used=used)


def rotations_from_matrices(cam_ts: np.ndarray, ref_ts: np.ndarray,
                            ref_rots: np.ndarray) -> FrameOrientations:
    """:func:`frame_orientations` for a reference given as rotation matrices (VICON)."""
    return frame_orientations(cam_ts, ref_ts, quat.from_matrix(ref_rots))


class FrameReader:
    """Random access to frames as C-contiguous ``(H, W, 3)`` arrays, cheap in time order.

    For the course's ``(H, W, 3, K)`` layout (seen as a ``(K, H, W, 3)`` view) the block of
    ``block`` frames containing the requested one is transposed once and kept (one block of
    memory), so reading frames in order costs one sequential pass over the stack instead of
    a strided gather per frame. With ``read_ahead`` the next block is transposed on a helper
    thread while the current one is used (one ``cv2.transpose`` call per block, which releases
    the GIL: the transposition runs on the second core; memory two blocks); call
    :meth:`close` when done. Other layouts are returned as they are (copied only if not
    contiguous). ``reader[k]`` is valid until the next access to another block.
    """

    def __init__(self, frames: np.ndarray, block: int = FRAME_BLOCK,
                 read_ahead: bool = False) -> None:
        if frames.ndim != 4 or frames.shape[3] != 3:
            raise DataError("frames", f"expected (K, H, W, 3), got {frames.shape}")
        self.frames = frames
        self.block = int(block)
        K = frames.shape[0]
        course = np.moveaxis(frames, 0, -1)  # (H, W, 3, K)
        self._transposed = K > 1 and not frames[0].flags.c_contiguous and \
            course.flags.c_contiguous
        self._flat = course.reshape(-1, K) if self._transposed else None
        self._start = -1
        self._blk: np.ndarray | None = None
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="frame-read-ahead") \
            if read_ahead and self._transposed else None
        self._ahead: tuple[int, Future[np.ndarray]] | None = None

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def _transpose(self, start: int) -> np.ndarray:
        stop = min(start + self.block, len(self))
        return cv2.transpose(self._flat[:, start:stop])  # (stop-start, H*W*3)

    def __getitem__(self, k: int) -> np.ndarray:
        k = int(k)
        if not 0 <= k < len(self):
            raise IndexError(k)
        if not self._transposed:
            f = self.frames[k]
            return f if f.flags.c_contiguous else np.ascontiguousarray(f)
        if self._blk is None or not self._start <= k < self._start + self._blk.shape[0]:
            ahead, self._ahead = self._ahead, None
            if ahead is not None and ahead[0] == k:
                self._blk = ahead[1].result()
            else:
                self._blk = self._transpose(k)
            self._start = k
            nxt = k + self._blk.shape[0]
            if self._pool is not None and nxt < len(self):
                self._ahead = (nxt, self._pool.submit(self._transpose, nxt))
        return self._blk[k - self._start].reshape(self.frames.shape[1:])

    def close(self) -> None:
        """Stop the read-ahead thread (a no-op without read-ahead)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self._ahead = None


def iter_frames(frames: np.ndarray, indices: np.ndarray | None = None,
                block: int = FRAME_BLOCK,
                read_ahead: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(k, frame)`` with ``frame`` a C-contiguous ``(H, W, 3)`` uint8 array.

    ``frames`` is ``(K, H, W, 3)``; if it is the course's ``(H, W, 3, K)`` array seen through
    a transposed view, frames are transposed ``block`` at a time (memory: one block, two with
    ``read_ahead``), never the whole stack (see :class:`FrameReader`). ``indices``
    (increasing) selects frames (default: all).
    """
    reader = FrameReader(frames, block, read_ahead=read_ahead)
    idx = np.arange(len(reader)) if indices is None else np.asarray(indices, dtype=np.int64)
    try:
        for k in idx:
            yield int(k), reader[int(k)]
    finally:
        reader.close()


@dataclass(frozen=True)
class StitchReport:
    """Result of a batch stitch.

    Attributes:
        frames_used: frames placed on the panorama.
        frames_skipped: frames without an orientation (outside the trajectory's time range).
        frames_outside: frames whose view lies outside the projection (cylindrical poles).
        coverage: fraction of the sphere covered, [0, 1].
        stitch_seconds: wall time of the stitch loop (no loading or estimation).
        frames_per_second: frames placed per second of ``stitch_seconds``.
    """

    frames_used: int
    frames_skipped: int
    frames_outside: int
    coverage: float
    stitch_seconds: float
    frames_per_second: float

    def to_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def stitch(stitcher: Stitcher, camera: Camera, orientations: FrameOrientations,
           progress: bool = False,
           on_frame: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
           prefetch: bool | None = None, skip_overwritten: bool = True) -> StitchReport:
    """Add every frame with an orientation to ``stitcher`` (in time order).

    Args:
        stitcher: the (possibly non-empty) stitcher to fill.
        camera: frames ``(K, H, W, 3)`` and timestamps.
        orientations: per-frame rotations from :func:`frame_orientations`.
        progress: show a tqdm progress bar.
        on_frame: optional callback ``(k, frame, R)`` after each added frame (the stitcher
            then holds every frame in full: no overwrite skipping).
        prefetch: prepare the next frame's geometry on a helper thread (same result). The
            default (None) does so only without overwrite skipping: with it, the remaining
            per-frame work is mostly Python holding the GIL, and the thread hand-offs cost
            more than they save (measured in docs/panorama.md).
        skip_overwritten: with ``blend="last"`` and no exposure matching, skip the pixels of
            each frame that a later frame repaints completely (:mod:`.visibility`; the same
            panorama, bit for bit, for a fraction of the sampling). The plan is built inside
            the timed loop.
    """
    if orientations.R.shape[0] != len(camera):
        raise DataError(camera.source, f"{len(camera)} frames but {orientations.R.shape[0]} "
                        "orientations")
    idx = np.flatnonzero(orientations.used)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=idx.size, desc="stitch", unit="frame", mininterval=0.2)
    outside0 = stitcher.frames_outside
    added = 0
    t0 = time.perf_counter()
    plan = None
    if skip_overwritten and on_frame is None and stitcher.blend == "last" \
            and stitcher.exposure == "none" and idx.size > 1:
        plan = plan_overwrites(stitcher.projection, stitcher.camera, orientations.R[idx])
    # The geometry of frame n+1 (footprint, what to write, maps) is prepared on a helper thread
    # while frame n is sampled on this one (cv2 releases the GIL; the helper's numpy work
    # overlaps the sampling); two map buffer slots.
    if prefetch is None:
        prefetch = plan is None
    pool = ThreadPoolExecutor(1, thread_name_prefix="stitch-prepare") if prefetch else None
    try:
        pending = None
        if pool is not None and idx.size:
            pending = pool.submit(stitcher.prepare, orientations.R[idx[0]], plan, 0, 0)
        for n, (k, frame) in enumerate(iter_frames(camera.frames, idx, read_ahead=True)):
            if pool is not None:
                prepared = pending.result()
                if n + 1 < idx.size:
                    pending = pool.submit(stitcher.prepare, orientations.R[idx[n + 1]], plan,
                                          n + 1, (n + 1) % 2)
            else:
                prepared = stitcher.prepare(orientations.R[k], plan, n)
            if stitcher.add_prepared(frame, prepared):
                added += 1
            if on_frame is not None:
                on_frame(k, frame, orientations.R[k])
            if bar is not None:
                bar.update(1)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    return StitchReport(
        frames_used=added,
        frames_skipped=orientations.n_skipped,
        frames_outside=stitcher.frames_outside - outside0,
        coverage=stitcher.coverage,
        stitch_seconds=seconds,
        frames_per_second=added / seconds if seconds > 0 else float("nan"),
    )


def stitch_trajectory(camera: Camera, traj: Trajectory, stitcher: Stitcher | None = None,
                      progress: bool = False) -> tuple[Stitcher, StitchReport]:
    """Convenience: orientations from ``traj`` then :func:`stitch` (default stitcher)."""
    st = stitcher if stitcher is not None else Stitcher()
    ori = frame_orientations(camera.ts, traj.ts, traj.quat)
    return st, stitch(st, camera, ori, progress=progress)
