"""``imu-panorama panorama``: stitch camera frames into a panorama PNG (RGBA, alpha = coverage).

The orientation of each frame comes from an IMU file (estimated here, same options as
``estimate``), a VICON file, a saved trajectory (``est.npz``), or for ``--synthetic`` the rig's
own estimate / VICON / truth. Frames outside the trajectory's time range are skipped and
counted. All geometry lives in :mod:`core.panorama`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.camera_args import (
    StageProgress,
    add_camera_model_args,
    camera_model_from_args,
    check_camera_model_args,
)
from app.cli.help_format import DefaultsHelpFormatter
from core.errors import DataError, OutputExistsError


@dataclass
class _Source:
    """Where the frames' orientations come from."""

    camera: Any  # core.data.Camera
    traj: Any  # core.data.Trajectory, wxyz body -> world
    description: str
    samples: Any = None  # ImuSamples when the trajectory was estimated here (refinable)
    estimate: Any = None  # its EstimateResult


def add_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """Register the ``panorama`` subcommand."""
    p = subparsers.add_parser(
        name, help=help_text, description=help_text + ".",
        formatter_class=DefaultsHelpFormatter,
    )
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--cam", type=Path, help="camera file (course .p / .npz: cam, ts)")
    cam.add_argument("--synthetic", action="store_true",
                     help="use the embedded synthetic rig (camera, IMU, VICON)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic rig")
    ori = p.add_mutually_exclusive_group()
    ori.add_argument("--imu", type=Path, help="IMU file: estimate the orientation from it")
    ori.add_argument("--vicon", type=Path, help="VICON file: use its rotations")
    ori.add_argument("--orientation", type=Path,
                     help="trajectory .npz (ts, quat wxyz) from `imu-panorama estimate --out`")
    p.add_argument("--use", choices=("estimate", "vicon", "truth"), default="estimate",
                   help="with --synthetic and no orientation file: which orientation to use")
    p.add_argument("--method", default="smoother",
                   help="estimator for --imu / --synthetic (see `imu-panorama estimate --help`)")
    p.add_argument("--iters", type=int, default=None,
                   help="estimator iterations (default: the method's own)")
    p.add_argument("--learning-rate", "--lr", dest="learning_rate", metavar="RATE", type=float,
                   default=None,
                   help="PGD step size (--lr is the short spelling; default: the method's own)")
    p.add_argument("--tol", type=float, default=None,
                   help="estimator tolerance, 0 = all iterations (default: the method's own)")
    p.add_argument("--calib", type=Path, help="calibration JSON for --imu (default: shipped)")
    p.add_argument("--time-offset", type=float, default=0.0,
                   help="trajectory clock minus camera clock, seconds (used as given for "
                   "VICON / trajectory sources and with --no-refine; the camera refinement "
                   "estimates its own)")
    p.add_argument("--out", type=Path, required=True, help="output PNG")
    p.add_argument("--projection", choices=("spherical", "cylindrical"), default="spherical",
                   help="panorama projection (spherical = equirectangular)")
    p.add_argument("--width", type=int, default=1920, help="panorama width in pixels")
    p.add_argument("--height", type=int, default=0,
                   help="panorama height (0 = W/2 spherical, square pixels cylindrical)")
    p.add_argument("--max-lat", type=float, default=60.0,
                   help="cylindrical vertical extent, degrees above/below the horizon")
    p.add_argument("--blend", choices=("last", "mean"), default="last",
                   help="where frames overlap: the last frame wins, or their weighted mean")
    p.add_argument("--exposure", choices=("none", "match"), default="none",
                   help="match each frame's exposure (gain) to the panorama over the overlap; "
                   "output at the frames' mean exposure (with --blend mean: clipped pixels "
                   "yield to unclipped views; best quality, ~3x slower)")
    add_camera_model_args(p)
    p.add_argument("--no-refine", action="store_true",
                   help="with an IMU estimate (--imu, or --synthetic --use estimate): place the "
                   "frames with the IMU-only estimate; by default the frames first refine it "
                   "(time offset, camera rotation, yaw drift; core.vision)")
    p.add_argument("--no-overlap", action="store_true",
                   help="skip the overlap consistency score (overlap_error)")
    p.add_argument("--report", type=Path, help="write a JSON report")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.set_defaults(func=run)
    return p


def _check_outputs(args: argparse.Namespace) -> None:
    outs = [o for o in (args.out, args.report) if o is not None]
    if len({o.resolve() for o in outs}) != len(outs):
        raise DataError("outputs", "--out and --report must be different files")
    if args.out.suffix.lower() != ".png":
        raise DataError(args.out, "the panorama is written as PNG; use a .png name")
    for o in outs:
        if o.is_dir():
            raise DataError(o, "is a directory; cannot write a file there")
        if o.exists() and not args.force:
            raise OutputExistsError(o)
        if not o.parent.is_dir():
            raise DataError(o, f"directory {o.parent} does not exist")


def _check_numbers(args: argparse.Namespace) -> None:
    if not 16 <= args.width <= 16384:
        raise DataError("--width", f"must be in [16, 16384], got {args.width}")
    if args.height and not 8 <= args.height <= 16384:
        raise DataError("--height", f"must be 0 or in [8, 16384], got {args.height}")
    if not 1.0 <= args.max_lat <= 85.0:
        raise DataError("--max-lat", f"must be in [1, 85] degrees, got {args.max_lat}")
    check_camera_model_args(args)
    if not math.isfinite(args.time_offset):
        raise DataError("--time-offset", "must be finite")


def _estimate(cam: Any, samples: Any, args: argparse.Namespace, where: str) -> _Source:
    from core.data import Trajectory
    from core.estimators import estimate

    res = estimate(samples, args.method, iters=args.iters, learning_rate=args.learning_rate,
                   tol=args.tol)
    return _Source(cam, Trajectory(ts=res.ts, quat=res.quat),
                   f"estimate ({args.method}) of {where}", samples=samples, estimate=res)


def _load(args: argparse.Namespace) -> _Source:
    """The camera data and the orientation source."""
    from core import quaternion as Q
    from core.data import Trajectory
    from core.io import load_camera, load_trajectory, load_vicon

    rig = None
    if args.synthetic:
        from core.synthetic import make_rig

        rig = make_rig(seed=args.seed, progress=not args.quiet)
        cam = rig.camera
    else:
        if not args.cam.exists():
            raise DataError(args.cam, "no such file")
        cam = load_camera(args.cam)
    if args.orientation is not None:
        return _Source(cam, load_trajectory(args.orientation), f"trajectory {args.orientation}")
    if args.vicon is not None:
        v = load_vicon(args.vicon)
        return _Source(cam, Trajectory(ts=v.ts, quat=Q.from_matrix(v.rots)),
                       f"VICON {args.vicon}")
    if args.imu is not None:
        from core.calibration import Calibration, calibrate, default_calibration
        from core.io import load_imu

        if not args.imu.exists():
            raise DataError(args.imu, "no such file")
        calib = Calibration.from_json(args.calib) if args.calib else default_calibration()
        samples, _ = calibrate(load_imu(args.imu), calib)
        return _estimate(cam, samples, args, str(args.imu))
    if rig is None:
        raise DataError("orientation", "give one of --imu, --vicon or --orientation "
                        "(or use --synthetic)")
    if args.use == "truth":
        # the camera's own truth (the webcam rig's frames are delayed and misaligned)
        return _Source(cam, rig.camera_trajectory(), "synthetic truth")
    if args.use == "vicon":
        v = rig.vicon
        return _Source(cam, Trajectory(ts=v.ts, quat=Q.from_matrix(v.rots)), "synthetic VICON")
    from core.calibration import calibrate

    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    return _estimate(cam, samples, args, "the synthetic IMU")


def _refine(args: argparse.Namespace, src: _Source, camera: Any) -> tuple[Any, Any]:
    """Refine the IMU estimate with the frames; (refinement, frame orientations). The
    refinement's own time offset and camera rotation place the frames (``--time-offset`` is
    the starting point only when given with ``--no-refine``)."""
    from core.initial import initial_orientation
    from core.vision import camera_aided_estimate

    bar = StageProgress(not args.quiet)
    try:
        cae = camera_aided_estimate(src.samples, src.camera, q0=initial_orientation(src.samples),
                                    imu_only=src.estimate, camera_model=camera,
                                    stage_progress=bar)
    finally:
        bar.close()
    return cae.refinement, cae.frame_orientations(src.camera.ts)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, int)) and not isinstance(x, bool):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def encode_png(rgba: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 4) uint8 RGBA image."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    if not ok:  # pragma: no cover - cv2 failure
        raise DataError("png", "could not encode the panorama")
    return buf.tobytes()


def run(args: argparse.Namespace) -> int:
    """Run the panorama subcommand; returns 0 (user errors are raised as ImuPanoramaError)."""
    from core.io import atomic_write_bytes
    from core.panorama import Stitcher, make_projection
    from core.panorama.consistency import overlap_error
    from core.panorama.pipeline import frame_orientations, stitch

    t_start = time.perf_counter()
    _check_numbers(args)
    _check_outputs(args)
    src = _load(args)
    cam_data, traj, source = src.camera, src.traj, src.description
    camera = camera_model_from_args(args, cam_data.frames.shape)
    projection = make_projection(args.projection, args.width, args.height, args.max_lat)
    refinement = None
    if src.samples is not None and not args.no_refine:
        refinement, ori = _refine(args, src, camera)
        source = f"{source} + camera"
    else:
        ori = frame_orientations(cam_data.ts, traj.ts, traj.quat, time_offset=args.time_offset)
    if ori.n_used == 0:
        raise DataError(cam_data.source, "no camera frame lies inside the trajectory's time "
                        f"range ({traj.ts[0]:.3f}-{traj.ts[-1]:.3f} s); check --time-offset")
    stitcher = Stitcher(projection, camera, blend=args.blend, exposure=args.exposure)
    rep = stitch(stitcher, cam_data, ori, progress=not args.quiet)
    png = encode_png(stitcher.image())
    atomic_write_bytes(args.out, png, force=args.force)
    report: dict[str, Any] = {
        "camera": cam_data.source,
        "orientation_source": source,
        **rep.to_dict(),
        "projection": projection.name,
        "width": projection.width,
        "height": projection.height,
        "blend": args.blend,
        "exposure": args.exposure,
        "camera_model": args.camera_model,
        "time_offset_s": args.time_offset if refinement is None else refinement.time_offset_s,
        "out": str(args.out),
    }
    if refinement is not None:
        report["camera_refinement"] = refinement.report()
    if not args.no_overlap:
        res = overlap_error(cam_data, ori, camera=camera)
        report.update(res.to_dict())
    report["seconds"] = time.perf_counter() - t_start
    if args.report is not None:
        text = json.dumps(_jsonable(report), indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(args.report, text.encode(), force=args.force)
    if not args.quiet:
        ov = report.get("overlap_error")
        print(f"{args.out}: {projection.width}x{projection.height} {projection.name}, "
              f"{rep.frames_used} frames used, {rep.frames_skipped} skipped, coverage "
              f"{100 * rep.coverage:.1f}% of the sphere, stitched in {rep.stitch_seconds:.2f} s "
              f"({rep.frames_per_second:.0f} frames/s)"
              + (f", overlap error {ov:.2f} grey levels" if ov is not None else ""))
    return 0
