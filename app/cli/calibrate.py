"""``imu-panorama calibrate``: fit the IMU calibration (axis order, signs, scales, biases) to VICON.

    imu-panorama calibrate --imu imuRaw1.p --vicon viconRot1.p [--imu F --vicon F ...] \
        --out calib.json [--force]
    imu-panorama calibrate --data ../shared/data/ece276a --out calib.json

Prints the fitted calibration (vs the datasheet), the per-set residuals against VICON, and the
per-set static-period check and gyro saturation found with it. All the math is in
:mod:`core.calibration`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.cli.help_format import DefaultsHelpFormatter
from core.errors import DataError, OutputExistsError


def add_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """Register the ``calibrate`` subcommand."""
    p = subparsers.add_parser(
        name, help=help_text,
        description=help_text + ". Pass --imu/--vicon pairs (in order) or --data DIR.",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--imu", type=Path, action="append", default=[],
                   help="IMU file (repeat; paired with --vicon in order)")
    p.add_argument("--vicon", type=Path, action="append", default=[],
                   help="VICON file (repeat; one per --imu)")
    p.add_argument("--data", type=Path, default=None,
                   help="a course folder (imu/, vicon/): use every set that has VICON")
    p.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    p.add_argument("--base", type=Path, default=None,
                   help="calibration JSON giving the clip levels and the gyro bias of sets "
                        "without a static start (default: the shipped calibration)")
    p.add_argument("--report", type=Path, default=None,
                   help="also write the per-set fit diagnostics as JSON")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=run)
    return p


def _pairs(args: argparse.Namespace) -> list[tuple[Path, Path]]:
    pairs = []
    if args.data is not None:
        from core.io import find_course_sets

        for s in find_course_sets(args.data):
            if s.vicon is not None and not s.is_broad:
                pairs.append((s.imu, s.vicon))
        if not pairs:
            raise DataError(args.data, "no IMU set with a VICON file found")
    if len(args.imu) != len(args.vicon):
        raise DataError(
            "calibrate", f"{len(args.imu)} --imu but {len(args.vicon)} --vicon; give them in pairs"
        )
    pairs += list(zip(args.imu, args.vicon, strict=True))
    if not pairs:
        raise DataError("calibrate", "nothing to fit: give --imu F --vicon F (or --data DIR)")
    return pairs


def run(args: argparse.Namespace) -> int:
    """Fit, print, write. Returns 0; user errors raise core.errors types (exit 2)."""
    from tqdm import tqdm

    from core.calibration import calibrate, fit_calibration_detailed
    from core.io import load_imu, load_vicon

    outs = [p for p in (args.out, args.report) if p is not None]
    for p in outs:
        if p.exists() and not args.force:
            raise OutputExistsError(p)
    files = _pairs(args)
    loaded = []
    for imu_path, vicon_path in tqdm(files, desc="loading", unit="set", disable=args.quiet):
        loaded.append((load_imu(imu_path), load_vicon(vicon_path)))
    from core.calibration import Calibration, default_calibration

    base = default_calibration() if args.base is None else Calibration.from_json(args.base)
    fit = fit_calibration_detailed(
        loaded, base=base, progress=None if args.quiet else (lambda m: tqdm.write("  " + m))
    )
    text = fit.calibration.to_json()
    from core.io import atomic_write_bytes

    atomic_write_bytes(args.out, text.encode(), force=args.force)
    reports = [calibrate(raw, fit.calibration)[1] for raw, _ in loaded]
    if args.report is not None:
        doc = {
            "calibration": fit.calibration.to_dict(),
            "sets": [s.__dict__ for s in fit.sets],
            "static_checks": [r.to_dict() for r in reports],
            "gyro_permutation_cost": fit.gyro_perm_cost,
            "acc_permutation_cost": fit.acc_perm_cost,
        }
        atomic_write_bytes(args.report, (json.dumps(doc, indent=2, default=float) + "\n").encode(),
                           force=args.force)
    if not args.quiet:
        print(fit.summary())
        for r in reports:
            print(r.summary())
        print(f"wrote {args.out}")
    return 0
