"""Panorama quality against a known world: the reference image and coverage-masked PSNR.

On the synthetic rig the world is an equirectangular image, so the ideal panorama is known:
:func:`world_reference` samples it at every panorama pixel's direction (any projection, any
size), and :func:`masked_psnr` compares a stitched RGBA panorama with it where alpha is 255.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .projection import Equirectangular, Projection


def world_reference(world_rgb: np.ndarray, projection: Projection) -> np.ndarray:
    """The world image ``(h, w, 3)`` uint8 (equirectangular, same conventions as the panorama)
    sampled bilinearly at the pixel-centre directions of ``projection``: ``(H, W, 3)``
    float64, wrapping in longitude."""
    W = Equirectangular(world_rgb.shape[1], world_rgb.shape[0])
    col, row = W.to_pixel(projection.directions(np.float64))
    pad = np.concatenate([world_rgb[:, -2:], world_rgb, world_rgb[:, :2]], axis=1)
    return cv2.remap(pad, (col - 0.5 + 2).astype(np.float32), (row - 0.5).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def masked_psnr(rgba: np.ndarray, reference: np.ndarray, fit_gain: bool = False) -> float:
    """PSNR in dB (peak 255) of the panorama's RGB against ``reference`` (same size) over the
    fully covered pixels (alpha 255); ``inf`` if identical, NaN if nothing is covered.

    ``fit_gain``: compare after the least-squares global gain of the panorama (its absolute
    exposure is not observable from the frames), so only seams, noise and geometry count.
    """
    m = rgba[..., 3] == 255
    if not m.any():
        return math.nan
    a = rgba[..., :3][m].astype(np.float64)
    b = np.asarray(reference, dtype=np.float64)[m]
    if fit_gain:
        den = float((a * a).sum())
        a = a * (float((a * b).sum()) / den if den > 0 else 1.0)
    err = float(np.mean((a - b) ** 2))
    return 10.0 * math.log10(255.0**2 / err) if err > 0 else math.inf
