"""``imu-panorama serve``: start the interactive viser app.

Prints the URL that actually serves (viser moves to the next free port when the requested one
is taken). Binds 127.0.0.1 unless ``--host`` says otherwise.
"""

from __future__ import annotations

import argparse

from app.cli.help_format import DefaultsHelpFormatter


def add_parser(subparsers: argparse._SubParsersAction, name: str, help_text: str
               ) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help=help_text, description=help_text + ".",
                              formatter_class=DefaultsHelpFormatter)
    p.add_argument("--port", type=int, default=8080,
                   help="preferred port; the next free one is used if it is taken")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind: 127.0.0.1 is this machine only; 0.0.0.0 exposes "
                        "the app, and its upload button, to the network")
    p.add_argument("--data", metavar="DIR", default=None,
                   help="folder in the course layout (imu/imuRawN.p, vicon/viconRotN.p, "
                        "cam/camN.p); default: the synthetic rig")
    p.add_argument("--export-dir", metavar="D", default=None,
                   help="also write exported panoramas here (never overwriting a file)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from core.errors import DataError

    if args.data is not None and not Path(args.data).is_dir():
        raise DataError(args.data, "not a directory")
    if args.export_dir is not None:
        d = Path(args.export_dir)
        if not d.is_dir():
            raise DataError(args.export_dir, "export directory does not exist")
    if not 0 < args.port < 65536:
        raise DataError("--port", f"{args.port} is not a valid port")
    from app.server import serve

    return serve(args.data, host=args.host, port=args.port, export_dir=args.export_dir,
                 print_fn=lambda s: print(s, flush=True))
