"""Files shipped with imu-panorama (fitted IMU calibration, the world image of the synthetic rig).

Use :func:`asset_path` to locate one; it works from a checkout and from an installed wheel.
"""

from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent


def asset_path(name: str) -> Path:
    """Absolute path of the shipped asset ``name`` (e.g. ``"ece276a_calibration.json"``)."""
    path = ASSETS_DIR / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: shipped asset is missing (broken install?)")
    return path
