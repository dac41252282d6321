"""Write the README's panorama figures from the synthetic rig (no download, deterministic).

- ``docs/img/panorama_synthetic.png``: the seed's pipeline on the embedded default: the
  synthetic rig's IMU -> PGD estimate -> frames stitched (spherical, ``last`` blend), 1280x640.
- ``docs/img/panorama_synthetic_integration.png``: the same frames placed with plain gyro
  integration (drift shows at the loop closure), 960x480.

    PYTHONPATH=. python scripts/make_readme_panorama.py [--force]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from core.calibration import calibrate
from core.errors import OutputExistsError
from core.estimators import estimate
from core.io import atomic_write_bytes
from core.panorama import Equirectangular, Stitcher, frame_orientations, overlap_error, stitch
from core.synthetic import make_rig

OUT = Path(__file__).resolve().parents[1] / "docs" / "img"
MAX_BYTES = 1_500_000


def _png(rgba: np.ndarray) -> bytes:
    """PNG bytes; uncovered pixels stay transparent (alpha = coverage)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA),
                           [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    return buf.tobytes()


def _write(name: str, rgba: np.ndarray, force: bool) -> None:
    data = _png(rgba)
    while len(data) > MAX_BYTES:  # keep README images small
        h, w = rgba.shape[:2]
        rgba = cv2.resize(rgba, (w * 3 // 4, h * 3 // 4), interpolation=cv2.INTER_AREA)
        data = _png(rgba)
    path = atomic_write_bytes(OUT / name, data, force=force)
    print(f"wrote {path} ({rgba.shape[1]}x{rgba.shape[0]}, {len(data) / 1e6:.2f} MB)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--force", action="store_true", help="overwrite existing images")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    for name in ("panorama_synthetic.png", "panorama_synthetic_integration.png"):
        if (OUT / name).exists() and not args.force:
            raise SystemExit(str(OutputExistsError(OUT / name)))

    # the README figures show the IMU estimates on the ideal camera (no delay, misalignment,
    # blur or low-texture stretches), as they always have
    rig = make_rig(seed=0, camera_preset="ideal", progress=True)
    cam = rig.camera
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    figures = {}
    for method, name, width in (("pgd", "panorama_synthetic.png", 1280),
                                ("integrate", "panorama_synthetic_integration.png", 960)):
        res = estimate(samples, method)
        ori = frame_orientations(cam.ts, res.ts, res.quat)
        st = Stitcher(Equirectangular(width))
        rep = stitch(st, cam, ori, progress=True)
        ov = overlap_error(cam, ori)
        figures[name] = {"method": method, **rep.to_dict(), **ov.to_dict()}
        _write(name, st.image(), args.force)
    truth = frame_orientations(cam.ts, rig.truth.ts, rig.truth.quat)
    figures["truth"] = overlap_error(cam, truth).to_dict()
    print(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
