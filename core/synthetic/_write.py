"""Writing a rig in the course layout (``imu/imuRawN.p``, ``vicon/viconRotN.p``, ``cam/camN.p``
as plain pickles the project's safe loader reads back, plus ``cam/camN.truth.json``) and
reading the camera truth back."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np

from core.errors import DataError, OutputExistsError
from core.synthetic._camera import CameraEffects
from core.synthetic._rig import SyntheticRig


def rig_paths(out_dir: str | os.PathLike[str], name: str = "1") -> dict[str, Path]:
    """Files :func:`write_rig` writes: ``imu``, ``vicon``, ``cam``, ``cam_truth`` -> path
    (``cam_truth`` is ``cam/cam<name>.truth.json``, the camera's true delay / misalignment /
    exposure; the course loaders ignore it)."""
    d = Path(out_dir)
    return {
        "imu": d / "imu" / f"imuRaw{name}.p",
        "vicon": d / "vicon" / f"viconRot{name}.p",
        "cam": d / "cam" / f"cam{name}.p",
        "cam_truth": d / "cam" / f"cam{name}.truth.json",
    }


def _write_bytes(path: Path, data: bytes, force: bool) -> None:
    try:
        from core.io import atomic_write_bytes
    except ImportError:  # core.io not available: same semantics here
        atomic_write_bytes = None
    if atomic_write_bytes is not None:
        atomic_write_bytes(path, data, force=force)
        return
    if path.exists() and not force:
        raise OutputExistsError(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_rig(
    rig: SyntheticRig, out_dir: str | os.PathLike[str], name: str = "1", *, force: bool = False
) -> dict[str, Path]:
    """Write the rig in the course layout under ``out_dir``; returns the written paths.

    ``imu/imuRaw<name>.p``: (7, N) float64 (unix time, six raw channels);
    ``vicon/viconRot<name>.p``: dict ``rots`` (3, 3, M) float64 with NaN dropouts, ``ts`` (1, M);
    ``cam/cam<name>.p`` (only with a camera): dict ``cam`` (H, W, 3, K) uint8, ``ts`` (1, K);
    ``cam/cam<name>.truth.json`` (only with a camera): what the course file cannot hold, the
    camera's truth (seed, world image, ``time_offset_s``, ``R_body_cam``, exposure, low-texture
    windows in seconds from the first IMU sample, VICON clock offset); read it back with
    :func:`read_camera_truth`.
    Pickle protocol 2 of plain numpy arrays and dicts. Refuses to overwrite any existing file
    unless ``force`` (checked for all files before anything is written).
    """
    paths = rig_paths(out_dir, name)
    if rig.camera is None:
        paths.pop("cam")
        paths.pop("cam_truth")
    if not force:
        for p in paths.values():
            if p.exists():
                raise OutputExistsError(p)
    for p in paths.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    imu = np.vstack([rig.raw_imu.ts[None, :], rig.raw_imu.counts.T]).astype(np.float64)
    _write_bytes(paths["imu"], pickle.dumps(np.ascontiguousarray(imu), protocol=2), force)
    vic = {
        "rots": np.ascontiguousarray(np.moveaxis(rig.vicon_raw_rots, 0, -1)),
        "ts": rig.vicon_raw_ts[None, :].astype(np.float64),
    }
    _write_bytes(paths["vicon"], pickle.dumps(vic, protocol=2), force)
    if rig.camera is not None:
        frames = rig.camera.frames
        base = frames.base if frames.base is not None else None
        cam = (
            base
            if isinstance(base, np.ndarray) and base.shape == frames.shape[1:] + frames.shape[:1]
            else np.ascontiguousarray(np.moveaxis(frames, 0, -1))
        )
        data = {"cam": cam, "ts": rig.camera.ts[None, :].astype(np.float64)}
        _write_bytes(paths["cam"], pickle.dumps(data, protocol=4), force)
        truth = {
            "seed": rig.seed,
            "world_image": rig.world_image,
            "imu_t0": float(rig.raw_imu.ts[0]),
            "vicon_clock_offset_s": rig.vicon_clock_offset_s,
            **rig.camera_effects.to_json(),
        }
        _write_bytes(paths["cam_truth"], (json.dumps(truth, indent=1) + "\n").encode(), force)
    return paths


def read_camera_truth(path: str | os.PathLike[str]) -> tuple[CameraEffects, dict]:
    """Read a ``cam<name>.truth.json`` written by :func:`write_rig`: the camera effects (with
    ``time_offset_s`` / ``R_body_cam``) and the whole JSON dict. DataError if unreadable."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise DataError(p, f"cannot read the camera truth: {err}") from err
    if not isinstance(d, dict):
        raise DataError(p, "camera truth is not a JSON object")
    return CameraEffects.from_json(d), d

