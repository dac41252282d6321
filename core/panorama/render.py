"""Render camera frames from an equirectangular world image (the synthetic camera).

The world image is the ground truth of the synthetic rig: an equirectangular RGB image in the
projection convention of :mod:`core.panorama.projection` (column ``W (0.5 - lon/2pi)``, row
``H (0.5 - lat/pi)``). A frame is rendered by casting the camera's body rays through the
body -> world rotation ``R`` and sampling the world image bilinearly (wrapping in longitude and
over the poles). :func:`render_camera_frames` adds a slowly varying per-frame exposure gain and
pixel noise, reproducibly from a seeded generator, and optionally what a webcam adds: motion
blur (the mean of sub-renders over the exposure), defocus, contrast loss and darker exposure.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import cv2
import numpy as np

from core.errors import DataError

from .camera import Camera, PinholeCamera

_PAD = 2  # pixels of spherical wrap-around padding of the world image


def pad_world(world_rgb: np.ndarray) -> np.ndarray:
    """World image padded by 2 pixels with its spherical neighbours (wrap in longitude; rows
    beyond a pole continue on the opposite meridian), ``(H+4, W+4, 3)`` uint8 contiguous."""
    w = _check_world(world_rgb)
    h, wd = w.shape[:2]
    p = _PAD
    half = wd // 2
    top = np.roll(w[:p][::-1], half, axis=1)  # row -1-i == row i at lon + pi
    bottom = np.roll(w[-p:][::-1], half, axis=1)
    mid = np.concatenate([top, w, bottom], axis=0)
    return np.ascontiguousarray(np.concatenate([mid[:, -p:], mid, mid[:, :p]], axis=1))


def _check_world(world_rgb: np.ndarray) -> np.ndarray:
    w = np.asarray(world_rgb)
    if w.ndim != 3 or w.shape[2] != 3 or w.dtype != np.uint8:
        raise DataError("world image", f"expected (H, W, 3) uint8, got {w.shape} {w.dtype}")
    if w.shape[1] < 8 or w.shape[0] < 4:
        raise DataError("world image", f"too small: {w.shape[1]}x{w.shape[0]}")
    return w


class _Renderer:
    """Precomputed rays + padded world image; :meth:`view` renders one noise-free frame.

    ``lon = atan2(y, x)``, column ``W (0.5 - lon / 2pi)``; rows from the colatitude
    ``atan2(rho, z)`` in ``[0, pi]`` (``rho = hypot(x, y)``): ``row = H colat / pi``.
    """

    def __init__(self, world_rgb: np.ndarray, camera: Camera | None) -> None:
        self.camera = camera if camera is not None else PinholeCamera()
        self.world = pad_world(world_rgb)  # columns -pad .. W+pad-1, rows likewise
        self.h, self.w = self.world.shape[0] - 2 * _PAD, self.world.shape[1] - 2 * _PAD
        rays = self.camera.rays().reshape(-1, 3).T  # (3, h*w) body rays
        self.rays = np.ascontiguousarray(rays.astype(np.float32))
        n = self.rays.shape[1]
        self._xyz = np.empty((3, n), dtype=np.float32)
        self._rho = np.empty(n, dtype=np.float32)
        self._mx = np.empty(n, dtype=np.float32)
        self._my = np.empty(n, dtype=np.float32)

    def view(self, R: np.ndarray, dst: np.ndarray | None = None) -> np.ndarray:
        R = np.asarray(R, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise DataError("rotation", f"expected a finite (3, 3) matrix, got {R.shape}")
        np.matmul(R.astype(np.float32), self.rays, out=self._xyz)  # d_w = R d_body
        x, y, z = self._xyz
        np.arctan2(y, x, out=self._mx)  # lon
        cv2.magnitude(x, y, magnitude=self._rho)
        np.arctan2(self._rho, z, out=self._my)  # colatitude
        self._mx *= np.float32(-self.w / (2 * math.pi))
        self._mx += np.float32(self.w / 2.0 - 0.5 + _PAD)
        self._my *= np.float32(self.h / math.pi)
        self._my += np.float32(_PAD - 0.5)
        hw = (self.camera.height, self.camera.width)
        return cv2.remap(self.world, self._mx.reshape(hw), self._my.reshape(hw),
                         cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_REPLICATE)


def render_view(world_rgb: np.ndarray, R: np.ndarray, camera: Camera | None = None) -> np.ndarray:
    """One noise-free camera frame ``(h, w, 3)`` uint8 seen with body -> world rotation ``R``.

    Args:
        world_rgb: (H, W, 3) uint8 equirectangular world image (project convention).
        R: (3, 3) rotation body -> world at the frame.
        camera: camera model (default :class:`PinholeCamera`, 320x240, 60x45 deg).
    """
    return _Renderer(world_rgb, camera).view(R)


def exposure_gains(n: int, rng: np.random.Generator, jitter: float,
                   correlation: float = 0.9) -> np.ndarray:
    """(n,) per-frame exposure gains: ``exp(s_k)`` with ``s`` an AR(1) process of stationary
    standard deviation ``jitter`` (auto-exposure drifts slowly, it does not flicker)."""
    if n == 0:
        return np.zeros(0)
    e = rng.standard_normal(n) * jitter
    s = np.empty(n)
    s[0] = e[0]
    k = math.sqrt(1.0 - correlation**2)
    for i in range(1, n):
        s[i] = correlation * s[i - 1] + k * e[i]
    return np.exp(s)


def render_camera_frames(
    world_rgb: np.ndarray,
    R: np.ndarray,
    camera: Camera | None = None,
    rng: np.random.Generator | int | None = None,
    exposure_jitter: float = 0.05,
    noise_std: float = 2.0,
    out: np.ndarray | None = None,
    progress: bool | Iterable = False,
    *,
    exposure_R: Sequence[np.ndarray] | None = None,
    gain: np.ndarray | None = None,
    defocus_px: np.ndarray | None = None,
    contrast: np.ndarray | None = None,
    noise_scale: np.ndarray | None = None,
) -> np.ndarray:
    """Render camera frames ``(K, h, w, 3)`` uint8 through the camera model.

    Bilinear sampling of the world image (or, with ``exposure_R``, the mean of the views at
    the sub-exposure rotations: motion blur), then optional per-frame defocus (Gaussian blur)
    and contrast loss (blend towards the frame's mean colour), then per frame
    ``clip(g_k * frame + noise)`` with ``g_k`` a slowly varying exposure gain (log-gain AR(1),
    std ``exposure_jitter``, times ``gain``) and Gaussian pixel noise of ``noise_std`` grey
    levels. Deterministic for a seeded ``rng``; the random draws do not depend on the optional
    effects, so a frame they leave alone is bit-identical to a render without them.

    Args:
        world_rgb: (H, W, 3) uint8 equirectangular world image.
        R: (K, 3, 3) rotations body -> world, one per frame.
        camera: camera model (default :class:`PinholeCamera`).
        rng: numpy Generator or seed (None = seed 0, so results are reproducible).
        exposure_jitter: std of the log exposure gain (0 = constant exposure).
        noise_std: pixel noise std in grey levels (0 = none).
        out: optional (K, h, w, 3) uint8 array to fill (may be a view of the course's
            (h, w, 3, K) layout); frames are written one at a time.
        progress: show a tqdm progress bar.
        exposure_R: optional K arrays ``(S_k, 3, 3)``: rotations body -> world over frame k's
            exposure; the frame is the mean of their views (``R[k]`` is then unused; S_k = 1
            renders that one rotation).
        gain: optional (K,) extra exposure factors (e.g. < 1 for a dark stretch).
        defocus_px: optional (K,) Gaussian blur std in pixels (0 or < 0.3 = none).
        contrast: optional (K,) contrast factors: ``mean + c (frame - mean)`` (1 = none).
        noise_scale: optional (K,) factors on ``noise_std`` (e.g. > 1 for a dim stretch where
            the webcam raises its sensor gain).
    """
    R, exposure_R = _check_rotations(R, exposure_R)
    k = R.shape[0]
    per_frame = _check_per_frame(
        k, gain=gain, defocus_px=defocus_px, contrast=contrast, noise_scale=noise_scale
    )
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(
        0 if rng is None else rng)
    rend = _Renderer(world_rgb, camera)
    shape = (k, rend.camera.height, rend.camera.width, 3)
    if out is None:
        out = np.empty(shape, dtype=np.uint8)
    elif out.shape != shape or out.dtype != np.uint8:
        raise DataError("out", f"expected {shape} uint8, got {out.shape} {out.dtype}")
    gains = exposure_gains(k, gen, exposure_jitter) if exposure_jitter > 0 else np.ones(k)
    # Gaussian noise: a pool of 4 frames' worth, read at a random offset per frame (drawing
    # fresh normals per frame would cost more than the rendering itself).
    size = int(np.prod(shape[1:]))
    pool = (gen.standard_normal(4 * size, dtype=np.float32) * np.float32(noise_std)
            if noise_std > 0 else None)
    maker = _FrameMaker(rend, gen, pool, shape[1:])
    _render_into(out, maker, R, exposure_R, gains, per_frame, progress)
    return out


def _check_rotations(
    R: np.ndarray, exposure_R: Sequence[np.ndarray] | None
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """``R`` as (K, 3, 3) float64 and ``exposure_R`` as K float64 (S_k, 3, 3) arrays (or None);
    DataError on other shapes."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise DataError("rotations", f"expected (K, 3, 3), got {R.shape}")
    k = R.shape[0]
    if exposure_R is None:
        return R, None
    if len(exposure_R) != k:
        raise DataError("exposure_R", f"expected {k} arrays, got {len(exposure_R)}")
    subs = [np.asarray(e, dtype=np.float64) for e in exposure_R]
    for e in subs:
        if e.ndim != 3 or e.shape[1:] != (3, 3) or e.shape[0] < 1:
            raise DataError("exposure_R", f"expected (S, 3, 3) with S >= 1, got {e.shape}")
    return R, subs


def _check_per_frame(k: int, **arrays: np.ndarray | None) -> dict[str, np.ndarray]:
    """The given per-frame factors as (K,) float64 arrays by name (None ones left out);
    DataError unless each is K finite values >= 0."""
    per_frame = {}
    for name, arr in arrays.items():
        if arr is not None:
            a = np.asarray(arr, dtype=np.float64).reshape(-1)
            if a.shape != (k,) or not np.all(np.isfinite(a)) or np.any(a < 0):
                raise DataError(name, f"expected ({k},) finite values >= 0, got {a.shape}")
            per_frame[name] = a
    return per_frame


def _render_into(
    out: np.ndarray, maker: _FrameMaker, R: np.ndarray, exposure_R: list[np.ndarray] | None,
    gains: np.ndarray, per_frame: dict[str, np.ndarray], progress: bool | Iterable,
) -> None:
    """Render every frame into ``out`` (K, h, w, 3). Frames are rendered into a contiguous
    block; a course-layout (h, w, 3, K) target is then written block-transposed (frame by
    frame it would touch every cache line of the stack)."""
    k = out.shape[0]
    course = np.moveaxis(out, 0, -1)
    transposed = k > 1 and not out[0].flags.c_contiguous and course.flags.c_contiguous
    block = 64 if transposed else 1
    blk = np.empty((block, *out.shape[1:]), dtype=np.uint8)
    g_extra = per_frame.get("gain")
    sigmas = per_frame.get("defocus_px")
    contr = per_frame.get("contrast")
    nscale = per_frame.get("noise_scale")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=k, desc="render frames", unit="frame")
    for b0 in range(0, k, block):
        b1 = min(b0 + block, k)
        for i in range(b0, b1):
            dst = blk[i - b0] if transposed else out[i]
            if not dst.flags.c_contiguous:
                dst = blk[0]
            maker.frame(
                dst,
                R[i] if exposure_R is None else exposure_R[i],
                gain=float(gains[i]) * (1.0 if g_extra is None else float(g_extra[i])),
                sigma=0.0 if sigmas is None else float(sigmas[i]),
                contrast=1.0 if contr is None else float(contr[i]),
                noise_scale=1.0 if nscale is None else float(nscale[i]),
            )
            if not transposed and dst is not out[i]:
                out[i] = dst
        if transposed:
            flat = course.reshape(-1, k)
            flat[:, b0:b1] = cv2.transpose(blk[:b1 - b0].reshape(b1 - b0, -1))
        if bar is not None:
            bar.update(b1 - b0)
    if bar is not None:
        bar.close()


class _FrameMaker:
    """Renders one frame at a time into a given (h, w, 3) uint8 buffer: the view (or the mean
    of the sub-exposure views), then defocus, contrast, exposure gain and pooled pixel noise."""

    def __init__(
        self, rend: _Renderer, gen: np.random.Generator, pool: np.ndarray | None,
        frame_shape: tuple[int, ...],
    ) -> None:
        self.rend, self.gen, self.pool = rend, gen, pool
        self.size = int(np.prod(frame_shape))
        self.frame_shape = frame_shape
        self.fbuf = np.empty(frame_shape, dtype=np.float32)
        self.sub = np.empty(frame_shape, dtype=np.uint8)

    def frame(
        self, dst: np.ndarray, R: np.ndarray, *, gain: float, sigma: float, contrast: float,
        noise_scale: float,
    ) -> None:
        """Fill ``dst`` with the frame at ``R``: (3, 3) one rotation, or (S, 3, 3) over the
        exposure (S > 1: motion blur, the mean of the S views)."""
        fbuf = self.fbuf
        blurred = R.ndim == 3 and R.shape[0] > 1
        if blurred:
            fbuf.fill(0.0)
            for Rs in R:
                self.rend.view(Rs, dst=self.sub)
                cv2.accumulate(self.sub, fbuf)
            fbuf *= np.float32(1.0 / R.shape[0])
        else:
            self.rend.view(R if R.ndim == 2 else R[0], dst=dst)
        if blurred or sigma >= 0.3 or contrast != 1.0 or noise_scale != 1.0:
            if not blurred:
                fbuf[...] = dst
            self._effects(sigma, contrast)
            fbuf *= np.float32(gain)
            self._add_noise(noise_scale)
        elif self.pool is not None or gain != 1.0:
            np.multiply(dst, np.float32(gain), out=fbuf, dtype=np.float32)
            self._add_noise(1.0)
        else:
            return
        fbuf += 0.5
        np.clip(fbuf, 0.0, 255.0, out=fbuf)
        dst[...] = fbuf

    def _effects(self, sigma: float, contrast: float) -> None:
        """Defocus (Gaussian blur of ``sigma`` px, none below 0.3) and contrast loss (blend
        towards the mean colour) of the float frame buffer."""
        fbuf = self.fbuf
        if sigma >= 0.3:
            cv2.GaussianBlur(fbuf, (0, 0), sigma, dst=fbuf, borderType=cv2.BORDER_REFLECT)
        if contrast != 1.0:
            mean = fbuf.reshape(-1, 3).mean(axis=0)
            fbuf -= mean
            fbuf *= np.float32(contrast)
            fbuf += mean

    def _add_noise(self, scale: float) -> None:
        """Add a random window of the noise pool (times ``scale``) to the float frame buffer."""
        if self.pool is None:
            return
        off = int(self.gen.integers(0, 3 * self.size))
        noise = self.pool[off:off + self.size].reshape(self.frame_shape)
        if scale == 1.0:
            self.fbuf += noise
        else:
            self.fbuf += noise * np.float32(scale)
