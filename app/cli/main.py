"""Entry point of the ``imu-panorama`` command.

Each subcommand lives in its own module of :mod:`app.cli` and exposes
``add_parser(subparsers) -> argparse.ArgumentParser`` whose ``func(args) -> int`` runs it. The
modules are imported lazily so ``imu-panorama --help`` stays fast and a subcommand's heavy
imports (JAX, viser) only load when it runs.

User errors (:class:`core.errors.ImuPanoramaError`) print one line to stderr and exit with
status 2; there is never a traceback for a bad input.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: subcommand -> (module in app.cli, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "estimate": ("estimate", "estimate the orientation trajectory from an IMU file"),
    "calibrate": ("calibrate", "fit the IMU calibration (axis order, signs, scales) against VICON"),
    "panorama": ("panorama", "stitch camera frames into a panorama PNG"),
    "compare": ("compare", "benchmark every estimator on every dataset found"),
    "serve": ("serve", "start the interactive viser app"),
    "synth": ("synth", "write the synthetic rig (IMU, VICON, camera) in the course layout"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; only the module of subcommand ``only`` is imported (none for ``--help``)."""
    parser = argparse.ArgumentParser(
        prog="imu-panorama",
        description="Orientation tracking from an IMU and panorama stitching.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        if name != only:
            sub.add_parser(name, help=help_text)
            continue
        mod = importlib.import_module(f"app.cli.{module}")
        mod.add_parser(sub, name, help_text)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the process exit status (0 ok, 2 bad input, 130 interrupted)."""
    from core.errors import ImuPanoramaError

    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if not argv else 2
    try:
        return int(args.func(args) or 0)
    except ImuPanoramaError as err:
        print(f"imu-panorama {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"imu-panorama {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
