"""The rig's world: equirectangular panoramas shipped inside the viser wheel (CC0 Poly Haven
images), chosen per seed and loaded as (H, W, 3) uint8 RGB."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import DataError

#: World images that ship in the viser wheel (``viser/_assets/hdri``) that the rig cycles
#: through per seed (``world_image=None``: seed k uses ``WORLD_IMAGES[k % len]``, skipping
#: names missing from the installed wheel). Seed 0 keeps the historical default. The mostly
#: sky ``lebombo_1k.jpg`` (a tenth of the others' corners) is left out of the cycle but can be
#: chosen explicitly.
WORLD_IMAGES = (
    "st_fagans_interior_1k.jpg",
    "empty_warehouse_01_1k.jpg",
    "studio_small_03_1k.jpg",
    "potsdamer_platz_1k.jpg",
    "forest_slope_1k.jpg",
    "venice_sunset_1k.jpg",
    "rooitou_park_1k.jpg",
    "kiara_1_dawn_1k.jpg",
    "dikhololo_night_1k.jpg",
)
DEFAULT_WORLD = "st_fagans_interior_1k.jpg"



def _hdri_dir() -> Path:
    # located without importing viser (its import costs ~0.4 s; make_rig(with_camera=False)
    # only needs the file names)
    import importlib.util

    spec = importlib.util.find_spec("viser")
    if spec is None or not spec.submodule_search_locations:  # pragma: no cover - a dependency
        raise DataError("viser", "viser is not installed; it ships the world images")
    return Path(next(iter(spec.submodule_search_locations))).resolve() / "_assets" / "hdri"


def list_world_images() -> list[str]:
    """Names of the equirectangular images available in the installed viser wheel."""
    d = _hdri_dir()
    return sorted(p.name for p in d.glob("*.jpg")) if d.is_dir() else []


def world_for_seed(seed: int) -> str:
    """The world image a rig of ``seed`` uses by default: ``WORLD_IMAGES[seed % n]`` among the
    names present in the installed viser wheel (seed 0: :data:`DEFAULT_WORLD`)."""
    have = set(list_world_images())
    names = [n for n in WORLD_IMAGES if n in have] or [DEFAULT_WORLD]
    return names[int(seed) % len(names)]


def load_world_image(name: str = DEFAULT_WORLD) -> np.ndarray:
    """An equirectangular world image ``(H, W, 3)`` uint8 RGB (2:1, row 0 = straight up).

    ``name`` is a file name in viser's ``_assets/hdri`` folder (see :func:`list_world_images`)
    or a path to any image file.
    """
    import cv2

    p = Path(name)
    if not p.is_file():
        p = _hdri_dir() / name
    if not p.is_file():
        raise DataError(
            name, f"world image not found (available: {', '.join(list_world_images()) or 'none'})"
        )
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(p, "cannot decode the world image")
    return np.ascontiguousarray(bgr[:, :, ::-1])

