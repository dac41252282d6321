"""Command-line options shared by the subcommands that read camera frames (``estimate --cam``,
``panorama``): the camera model and the camera-aided refinement's progress bar."""

from __future__ import annotations

import argparse
import math
from typing import Any

from core.errors import DataError


def add_camera_model_args(p: argparse.ArgumentParser) -> None:
    """``--camera-model``, ``--hfov``, ``--vfov`` (the frames' camera model)."""
    p.add_argument("--camera-model", choices=("pinhole", "angular"), default="pinhole",
                   help="camera model of the frames")
    p.add_argument("--hfov", type=float, default=60.0, help="horizontal field of view, deg")
    p.add_argument("--vfov", type=float, default=45.0, help="vertical field of view, deg")


def check_camera_model_args(args: argparse.Namespace) -> None:
    """One-line errors for fields of view outside [1, 120] degrees."""
    for name in ("hfov", "vfov"):
        v = getattr(args, name)
        if not (math.isfinite(v) and 1.0 <= v <= 120.0):
            raise DataError(f"--{name}", f"must be in [1, 120] degrees, got {v}")


def camera_model_from_args(args: argparse.Namespace, frames_shape: tuple[int, ...]) -> Any:
    """The camera model for frames of shape ``(K, H, W, 3)``."""
    from core.panorama import make_camera

    h, w = int(frames_shape[1]), int(frames_shape[2])
    return make_camera(args.camera_model, w, h, args.hfov, args.vfov)


class StageProgress:
    """A tqdm bar over the refinement's stages, fed by ``progress(stage, fraction)``."""

    STAGES = ("features", "pairs", "calibration", "fusion", "smoother", "guard")

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.bar: Any = None

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=len(self.STAGES), desc="camera refinement", unit="stage",
                            leave=False, bar_format="{desc}: {n:.1f}/{total} stages {postfix}")
        i = self.STAGES.index(stage) if stage in self.STAGES else 0
        self.bar.n = min(len(self.STAGES), i + max(0.0, min(1.0, fraction)))
        self.bar.set_postfix_str(stage)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
