"""``imu-panorama synth``: write the synthetic rig (IMU, VICON, camera) in the course layout.

    imu-panorama synth --out DIR [--seed N] [--duration S] [--no-camera] [--saturate] [--force]
        [--world NAME] [--camera-preset webcam|ideal] [--camera-delay S]
        [--camera-misalignment DEG] [--camera-exposure S] [--low-texture | --no-low-texture]

Writes ``DIR/imu/imuRaw<name>.p``, ``DIR/vicon/viconRot<name>.p`` and (unless --no-camera)
``DIR/cam/cam<name>.p`` plus ``DIR/cam/cam<name>.truth.json`` (the camera's true delay,
misalignment, exposure and low-texture windows); the rig itself is
:func:`core.synthetic.make_rig`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from app.cli.help_format import DefaultsHelpFormatter
from core.errors import OutputExistsError


def add_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """Register the ``synth`` subcommand."""
    p = subparsers.add_parser(name, help=help_text, description=help_text + ".",
                              formatter_class=DefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="output folder (course layout)")
    p.add_argument("--name", default="1", help="set number/name in the file names")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--duration", type=float, default=40.0, help="IMU duration, seconds")
    p.add_argument("--static", type=float, default=3.0, help="static start, seconds")
    p.add_argument("--no-camera", action="store_true", help="skip the camera frames")
    p.add_argument("--saturate", action="store_true",
                   help="add a fast spin that saturates the gyro")
    p.add_argument("--world", default=None,
                   help="world image for the camera (viser hdri name or an image path; "
                        "default: one per seed, seed 0 st_fagans_interior_1k.jpg)")
    p.add_argument("--camera-preset", choices=("webcam", "ideal"), default="webcam",
                   help="webcam: delay, misalignment, motion blur and low-texture stretches "
                        "drawn per seed; ideal: none of them")
    p.add_argument("--camera-delay", type=float, default=None, metavar="S",
                   help="camera stamps frames late by S seconds (true time offset = -S; "
                        "default: the preset's)")
    p.add_argument("--camera-misalignment", type=float, default=None, metavar="DEG",
                   help="camera-body rotation angle, degrees (default: the preset's)")
    p.add_argument("--camera-exposure", type=float, default=None, metavar="S",
                   help="exposure time for the motion blur, seconds (default: the preset's)")
    p.add_argument("--low-texture", action=argparse.BooleanOptionalAction, default=None,
                   help="defocused / dark stretches (default: the preset's)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Build and write the rig. Returns 0; user errors raise core.errors types (exit 2)."""
    from core.synthetic import make_rig, rig_paths, write_rig

    paths = rig_paths(args.out, args.name)
    if args.no_camera:
        paths.pop("cam")
        paths.pop("cam_truth")
    if not args.force:
        for p in paths.values():
            if p.exists():
                raise OutputExistsError(p)
    rig = make_rig(
        args.seed, duration_s=args.duration, static_s=args.static,
        with_camera=not args.no_camera, saturation=args.saturate,
        world_image=args.world, progress=not args.quiet,
        camera_preset=args.camera_preset, camera_delay_s=args.camera_delay,
        camera_misalignment_deg=args.camera_misalignment, camera_exposure_s=args.camera_exposure,
        low_texture=args.low_texture,
    )
    written = write_rig(rig, args.out, args.name, force=args.force)
    if not args.quiet:
        n = rig.raw_imu.ts.shape[0]
        k = 0 if rig.camera is None else len(rig.camera)
        print(f"synthetic rig seed {args.seed}: {n} IMU samples over {args.duration:g} s, "
              f"{len(rig.vicon)} VICON frames ({rig.vicon.n_dropped} NaN dropouts), "
              f"{k} camera frames; gyro saturated samples "
              f"{int(rig.gyro_saturated.any(axis=1).sum())}")
        if rig.camera is not None:
            e = rig.camera_effects
            print(f"camera ({e.preset}, {rig.world_image}): delay {1e3 * e.delay_s:.1f} ms "
                  f"(time offset {1e3 * e.time_offset_s:.1f} ms), misalignment "
                  f"{e.misalignment_deg:.2f} deg, exposure {1e3 * e.exposure_s:.1f} ms, "
                  f"{len(e.low_texture)} low-texture stretches")
        for kind, p in written.items():
            print(f"  {kind}: {p}")
    return 0
