"""Render the synthetic rig's camera in a child process (keeps the server's GIL free).

``core.synthetic.make_rig(with_camera=True)`` renders every camera frame in Python/numpy for
several seconds; doing that in the server process would starve viser's event loop (one GIL)
and freeze the page while it loads. :func:`render_in_subprocess` runs this module as a child
process that writes ``ts`` and ``frames`` to an uncompressed ``.npz``, then loads it and removes
the file. Run directly: ``python -m app.synthetic_camera --seed 0 --out cam.npz``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from core.data import Camera
from core.errors import DataError

ROOT = Path(__file__).resolve().parents[1]


def render_in_subprocess(seed: int = 0, timeout: float = 600.0) -> Camera:
    """The synthetic rig's camera (same frames as ``make_rig(seed).camera``)."""
    fd, out = tempfile.mkstemp(prefix="imu-panorama-cam-", suffix=".npz")
    os.close(fd)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "app.synthetic_camera", "--seed", str(seed), "--out", out],
            cwd=str(ROOT), env=env, capture_output=True, text=True, timeout=timeout,
        )
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            raise DataError("synthetic camera", f"rendering failed: {tail[0]}")
        with np.load(out) as z:
            return Camera(source="synthetic camera", ts=np.array(z["ts"]),
                          frames=np.array(z["frames"]))
    finally:
        try:
            os.unlink(out)
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if hasattr(os, "nice"):
        os.nice(10)  # lower priority: the server's JIT compile and the page come first
    from core.synthetic import make_rig

    cam = make_rig(seed=args.seed, with_camera=True).camera
    if cam is None:
        return 1
    with open(args.out, "wb") as f:
        np.savez(f, ts=cam.ts, frames=np.ascontiguousarray(cam.frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
