"""Stitch camera frames into a panorama.

Places the synthetic rig's camera frames on the sphere with an estimated orientation (or the
true one) and stitches them into an equirectangular RGBA panorama.

Shows: :func:`core.panorama.frame_orientations`, :class:`core.panorama.Stitcher`,
:class:`core.panorama.Equirectangular`, :func:`core.panorama.stitch`,
:class:`core.panorama.StitchReport`.

    PYTHONPATH=. python examples/03_stitch_panorama.py [--duration 20] [--truth] [--out p.png]
"""

from __future__ import annotations

import argparse

import cv2

from core.calibration import calibrate
from core.estimators import estimate
from core.panorama import Equirectangular, Stitcher, frame_orientations, stitch
from core.synthetic import make_rig


def main(*, seed: int = 0, duration_s: float = 20.0, camera_rate_hz: float = 17.0,
         width: int = 960, truth: bool = False, out: str | None = None) -> dict[str, float]:
    """Stitch the rig's frames; returns the :class:`StitchReport` as a dict."""
    rig = make_rig(seed, duration_s=duration_s, camera_rate_hz=camera_rate_hz)
    if rig.camera is None:
        raise SystemExit("the rig has no camera")
    if truth:
        ts, q = rig.truth.ts, rig.truth.quat
    else:
        samples, _ = calibrate(rig.raw_imu, rig.calibration)
        res = estimate(samples, "smoother")
        ts, q = res.ts, res.quat
    orientations = frame_orientations(rig.camera.ts, ts, q)
    stitcher = Stitcher(Equirectangular(width=width))
    report = stitch(stitcher, rig.camera, orientations)
    print(f"{report.frames_used} frames, coverage {100 * report.coverage:.1f} % of the sphere, "
          f"{report.frames_per_second:.0f} frames/s")
    if out is not None:
        rgba = stitcher.image()
        cv2.imwrite(out, cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
        print(f"wrote {out}")
    return report.to_dict()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds")
    parser.add_argument("--width", type=int, default=960, help="panorama width, pixels")
    parser.add_argument("--truth", action="store_true", help="use the true orientation")
    parser.add_argument("--out", default=None, help="write the panorama PNG here")
    args = parser.parse_args()
    main(seed=args.seed, duration_s=args.duration, width=args.width, truth=args.truth,
         out=args.out)
