"""Per-frame image features for camera-aided orientation (ORB on grey frames).

Each frame is converted to grey, pixels that carry no geometry are masked out (clipped
``>= clip_level`` and very dark ``<= dark_level`` pixels, grown by a few pixels so corners on
the clip boundary are not detected either), and ORB keypoints with their 256-bit descriptors
are computed. Keypoint pixel coordinates are in the *full-resolution* frame (column ``u``,
row ``v``, integer = pixel centre, the convention of :mod:`core.panorama.camera`), so the
camera model turns them into body-frame bearings directly.

Frames with fewer than ``min_features`` keypoints (blank wall, dark, heavy motion blur,
constant frames) are marked unusable and counted; that is never an error.

Results are cached in memory per camera (keyed by the frame buffer, its shape and strides,
the time stamps and the parameters): the app and the CLI can refine twice without detecting
again. Why ORB: see docs/vision.md (measured against SIFT: ~8x faster per frame at the same
pair accuracy on the synthetic webcam frames; AKAZE is not in this OpenCV build).
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from core.panorama.pipeline import iter_frames


@dataclass(frozen=True)
class FeatureParams:
    """Feature detection settings.

    Attributes:
        max_features: ORB keypoints per frame at most. Default 300.
        fast_threshold: ORB's FAST corner threshold, grey levels; lower than OpenCV's 20 so
            that low-texture frames still give corners. Default 12.
        edge_threshold: ORB border (and patch size), pixels. Default 19 (the default 31 drops
            a fifth of a 320x240 frame).
        levels: ORB pyramid levels (scale factor 1.2). Default 3: a rotating camera sees no
            scale change, and fewer levels are faster and localise better.
        retry_fast_threshold: a frame with fewer than ``retry_below`` keypoints is detected
            again with this FAST threshold (low-contrast scenes: sky, dusk). Default 4.
        retry_below: see ``retry_fast_threshold``. Default 0 (off: on the dusk scene it made
            145 instead of 288 frames usable but the yaw error rose 0.57 -> 0.98 deg, the
            low-threshold corners give weak, biased pairs).
        downscale: detect on the frame resized by this factor (<= 1; keypoints are mapped
            back to full-resolution pixels). Default 1.0 (measured: 0.5 loses accuracy on
            320x240 frames; use it for large frames).
        clip_level: grey level from which a pixel counts as clipped (masked). Default 250.
        dark_level: grey level up to which a pixel counts as too dark (masked). Default 8.
        mask_grow_px: the masked areas are grown by this many pixels. Default 3.
        min_features: a frame with fewer keypoints is skipped. Default 25.
        min_contrast: a frame whose grey standard deviation (over unmasked pixels) is below
            this is skipped without detection (constant / black frames). Default 2.0.
    """

    max_features: int = 300
    fast_threshold: int = 12
    edge_threshold: int = 19
    levels: int = 3
    retry_fast_threshold: int = 4
    retry_below: int = 0
    downscale: float = 1.0
    clip_level: int = 250
    dark_level: int = 8
    mask_grow_px: int = 3
    min_features: int = 25
    min_contrast: float = 2.0


@dataclass(frozen=True)
class FrameFeatures:
    """Keypoints of one frame.

    Attributes:
        uv: (N, 2) float64 pixel coordinates (column, row) in the full-resolution frame.
        desc: (N, 32) uint8 ORB descriptors.
    """

    uv: np.ndarray
    desc: np.ndarray

    def __len__(self) -> int:
        return int(self.uv.shape[0])


@dataclass(frozen=True)
class FeatureSet:
    """Features of every frame of a camera.

    Attributes:
        frames: per frame :class:`FrameFeatures` (empty for skipped frames).
        usable: (K,) bool, True where the frame has at least ``min_features`` keypoints.
        reasons: per-frame skip reason ('' for usable frames): 'constant', 'few features'.
        seconds: detection wall time (0 when served from the cache).
    """

    frames: tuple[FrameFeatures, ...]
    usable: np.ndarray
    reasons: tuple[str, ...]
    seconds: float

    @property
    def n_usable(self) -> int:
        return int(self.usable.sum())

    @property
    def n_skipped(self) -> int:
        return int((~self.usable).sum())


_EMPTY = FrameFeatures(np.zeros((0, 2)), np.zeros((0, 32), dtype=np.uint8))

#: in-memory cache: key -> FeatureSet (a few cameras at most)
_CACHE: OrderedDict[str, FeatureSet] = OrderedDict()
_CACHE_SIZE = 4


def _cache_key(frames: np.ndarray, ts: np.ndarray, params: FeatureParams) -> str:
    h = hashlib.sha1()
    h.update(repr((frames.__array_interface__["data"][0], frames.shape, frames.strides,
                   params)).encode())
    h.update(np.ascontiguousarray(ts, dtype=np.float64).tobytes())
    # a few bytes of content too (a reused buffer with new frames is another camera)
    for k in (0, frames.shape[0] // 2, frames.shape[0] - 1):
        h.update(np.ascontiguousarray(frames[k, ::17, ::13]).tobytes())
    return h.hexdigest()


def clear_cache() -> None:
    """Forget all cached features."""
    _CACHE.clear()


def valid_mask(grey: np.ndarray, params: FeatureParams) -> np.ndarray:
    """uint8 mask (255 = usable) of a grey frame: not clipped, not too dark, grown margins."""
    bad = ((grey >= params.clip_level) | (grey <= params.dark_level)).astype(np.uint8)
    if params.mask_grow_px > 0 and bad.any():
        k = 2 * params.mask_grow_px + 1
        bad = cv2.dilate(bad, np.ones((k, k), np.uint8))
    return np.where(bad > 0, 0, 255).astype(np.uint8)


def frame_features(frame: np.ndarray, params: FeatureParams,
                   orb: cv2.ORB | None = None) -> tuple[FrameFeatures, str]:
    """Features of one RGB frame ``(H, W, 3)`` uint8; returns ``(features, skip_reason)``
    with ``skip_reason`` '' when the frame is usable."""
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    mask = valid_mask(grey, params)
    good = mask > 0
    if np.count_nonzero(good) < 0.05 * good.size:
        return _EMPTY, "clipped or dark"
    _, std = cv2.meanStdDev(grey, mask=mask)
    if float(std[0, 0]) < params.min_contrast:
        return _EMPTY, "constant"
    s = float(params.downscale)
    if s < 1.0:
        size = (max(16, round(grey.shape[1] * s)), max(16, round(grey.shape[0] * s)))
        grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    if orb is None:
        orb = _make_orb(params)
    kps, desc = orb.detectAndCompute(grey, mask)
    if len(kps) < params.retry_below and params.retry_fast_threshold < params.fast_threshold:
        orb.setFastThreshold(int(params.retry_fast_threshold))
        try:
            kps2, desc2 = orb.detectAndCompute(grey, mask)
        finally:
            orb.setFastThreshold(int(params.fast_threshold))
        if len(kps2) > len(kps):
            kps, desc = kps2, desc2
    if desc is None or len(kps) < params.min_features:
        return _EMPTY, "few features"
    uv = np.array([kp.pt for kp in kps], dtype=np.float64)
    if s < 1.0:
        # keypoint (x, y) are continuous coordinates with pixel centres at +0.5 in OpenCV's
        # resize convention: map back to full-resolution pixel centres
        uv = (uv + 0.5) / np.array([grey.shape[1] / frame.shape[1],
                                    grey.shape[0] / frame.shape[0]]) - 0.5
    return FrameFeatures(uv=uv, desc=np.ascontiguousarray(desc, dtype=np.uint8)), ""


def _make_orb(params: FeatureParams) -> cv2.ORB:
    return cv2.ORB_create(nfeatures=int(params.max_features),
                          edgeThreshold=int(params.edge_threshold),
                          patchSize=int(params.edge_threshold),
                          fastThreshold=int(params.fast_threshold),
                          nlevels=int(params.levels))


def detect_features(frames: np.ndarray, ts: np.ndarray, params: FeatureParams | None = None,
                    progress: Callable[[float], None] | None = None,
                    use_cache: bool = True, workers: int = 2) -> FeatureSet:
    """ORB features of every frame of a ``(K, H, W, 3)`` uint8 stack (any layout
    :func:`core.panorama.pipeline.iter_frames` reads), cached in memory per camera.

    Args:
        frames: the frames.
        ts: (K,) frame time stamps, seconds (part of the cache key).
        params: :class:`FeatureParams`.
        progress: called with the fraction done (0..1) every 64 frames.
        use_cache: look up / store the result in the in-memory cache.
        workers: detection threads. Default 2.
    """
    import time

    p = params or FeatureParams()
    key = _cache_key(frames, ts, p) if use_cache else ""
    if use_cache and key in _CACHE:
        _CACHE.move_to_end(key)
        fs = _CACHE[key]
        return FeatureSet(fs.frames, fs.usable, fs.reasons, 0.0)
    t0 = time.perf_counter()
    K = frames.shape[0]
    out: list[FrameFeatures] = []
    reasons: list[str] = []
    # two worker threads (OpenCV releases the GIL); one ORB object per thread
    local = threading.local()

    def work(frame: np.ndarray) -> tuple[FrameFeatures, str]:
        orb = getattr(local, "orb", None)
        if orb is None:
            orb = local.orb = _make_orb(p)
        return frame_features(frame, p, orb)

    with ThreadPoolExecutor(max(1, int(workers))) as pool:
        pending: list = []
        for k, frame in iter_frames(frames):
            pending.append(pool.submit(work, frame.copy()))
            if len(pending) >= 64:
                for fut in pending:
                    f, why = fut.result()
                    out.append(f)
                    reasons.append(why)
                pending = []
                if progress is not None:
                    progress((k + 1) / K)
        for fut in pending:
            f, why = fut.result()
            out.append(f)
            reasons.append(why)
    usable = np.array([r == "" for r in reasons], dtype=bool)
    fs = FeatureSet(tuple(out), usable, tuple(reasons), time.perf_counter() - t0)
    if use_cache:
        _CACHE[key] = fs
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return fs
