"""Reference image and coverage-masked PSNR used for the panorama quality figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.panorama import Cylindrical, Equirectangular
from core.panorama.quality import masked_psnr, world_reference


def _rgba(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.dstack([rgb, alpha]).astype(np.uint8)


def test_masked_psnr_counts_only_covered_pixels_and_fits_a_gain():
    rng = np.random.default_rng(0)
    ref = rng.integers(40, 200, (20, 30, 3)).astype(np.float64)
    alpha = np.full((20, 30), 255, np.uint8)
    assert masked_psnr(_rgba(ref, alpha), ref) == math.inf
    off = ref + 4.0  # constant error of 4 grey levels
    assert masked_psnr(_rgba(off, alpha), ref) == pytest.approx(20 * math.log10(255 / 4), abs=1e-9)
    # garbage where alpha < 255 does not count
    bad = off.copy()
    bad[:5] = 0
    alpha2 = alpha.copy()
    alpha2[:5] = 128
    assert masked_psnr(_rgba(bad, alpha2), ref) == pytest.approx(20 * math.log10(255 / 4))
    # a global exposure error is removed by fit_gain only
    dark = np.round(ref * 0.8)
    assert masked_psnr(_rgba(dark, alpha), ref) < 20
    assert masked_psnr(_rgba(dark, alpha), ref, fit_gain=True) > 40
    assert math.isnan(masked_psnr(_rgba(ref, np.zeros_like(alpha)), ref))


def test_world_reference_reproduces_the_world_on_its_own_grid_and_wraps():
    rng = np.random.default_rng(1)
    world = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    ref = world_reference(world, Equirectangular(128, 64))
    np.testing.assert_allclose(ref, world, atol=1.0)
    # half-resolution panorama: each pixel centre falls between four world pixels
    half = world_reference(world, Equirectangular(64, 32))
    expected = world.astype(float).reshape(32, 2, 64, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(half, expected, atol=1.0)
    cyl = world_reference(world, Cylindrical(128))
    assert cyl.shape == (Cylindrical(128).height, 128, 3)
    # the cylinder's centre row (odd height: 71) is the equator, between world rows 31 and 32
    assert cyl.shape[0] % 2 == 1
    np.testing.assert_allclose(cyl[cyl.shape[0] // 2], world[31:33].astype(float).mean(0),
                               atol=1.0)
