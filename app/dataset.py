"""One loaded dataset as the app shows it: calibrated samples plus what the views need.

Everything here comes from :mod:`core` (loaders, calibration, initial orientation, plain
integration, the VICON heading alignment); this module only bundles the results. Times stay on
the files' own clock (unix seconds for the course files); the GUI shows ``t - t0``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from core import quaternion as Q
from core.data import Camera, ImuSamples, RawImu, Vicon
from core.errors import DataError, SizeLimitError

#: Default upload limit in bytes (a course camera pickle is up to ~400 MB).
DEFAULT_UPLOAD_LIMIT = 512 * 1024 * 1024

#: Suffixes accepted for uploads (anything else is refused before it reaches a loader).
UPLOAD_SUFFIXES = (".p", ".pkl", ".pickle", ".npz", ".mat")


@dataclass(frozen=True)
class Dataset:
    """A dataset ready to display.

    Attributes:
        name: shown in the "Dataset" dropdown.
        raw: the raw IMU recording (None for pre-calibrated sources such as BROAD).
        samples: calibrated samples (rad/s, g, body frame).
        report: the calibration report (static period, biases, saturation), or None.
        vicon: reference orientations, or None.
        camera: camera frames, or None.
        q0: (4,) initial orientation, wxyz body -> world (tilt from gravity, yaw 0).
        integration: (N, 4) plain gyro integration from ``q0``.
        vicon_quat: (M, 4) VICON orientations at ``vicon.ts``, rotated about world z so their
            heading matches the estimate's at the start (yaw is unobservable, the estimate
            starts at yaw 0); None without VICON.
        vicon_yaw_offset_deg: the heading rotation that was removed from VICON for display.
    """

    name: str
    raw: RawImu | None
    samples: ImuSamples
    report: Any
    vicon: Vicon | None
    camera: Camera | None
    q0: np.ndarray
    integration: np.ndarray
    vicon_quat: np.ndarray | None
    vicon_yaw_offset_deg: float = 0.0

    @property
    def ts(self) -> np.ndarray:
        """(N,) IMU timestamps, seconds (the files' clock)."""
        return self.samples.ts

    @property
    def t0(self) -> float:
        return float(self.samples.ts[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last IMU sample."""
        return float(self.samples.ts[-1] - self.samples.ts[0])


def _integrate(samples: ImuSamples, q0: np.ndarray) -> np.ndarray:
    from core.integration import integrate

    try:
        return np.asarray(integrate(samples, q0), dtype=np.float64)
    except TypeError:  # the (ts, gyro, q0) spelling
        return np.asarray(integrate(samples.ts, samples.gyro, q0), dtype=np.float64)


def _align_vicon(
    ts: np.ndarray, integration: np.ndarray, vicon: Vicon | None
) -> tuple[np.ndarray | None, float]:
    """VICON quaternions with the heading of the estimate's frame (see :class:`Dataset`)."""
    if vicon is None or len(vicon) == 0:
        return None, 0.0
    from core.evaluation import evaluate_vicon, rotate_yaw

    vq = Q.from_matrix(np.asarray(vicon.rots, dtype=np.float64))
    try:
        psi_deg = evaluate_vicon(ts, integration, vicon).yaw_offset_deg
    except DataError:
        return vq, 0.0  # no overlap: show VICON as recorded
    return rotate_yaw(vq, -np.radians(psi_deg)), float(psi_deg)


def build_dataset(
    name: str,
    raw: RawImu | None,
    vicon: Vicon | None = None,
    camera: Camera | None = None,
    calibration: Any = None,
    samples: ImuSamples | None = None,
) -> Dataset:
    """Calibrate ``raw`` (or take ``samples``), integrate it and bundle the views' inputs."""
    report = None
    if samples is None:
        if raw is None:
            raise DataError(name, "no IMU data")
        from core.calibration import calibrate, default_calibration

        samples, report = calibrate(raw, calibration or default_calibration())
    from core.initial import initial_orientation

    q0 = np.asarray(initial_orientation(samples), dtype=np.float64)
    integ = _integrate(samples, q0)
    vq, psi = _align_vicon(samples.ts, integ, vicon)
    return Dataset(
        name=name,
        raw=raw,
        samples=samples,
        report=report,
        vicon=vicon,
        camera=camera,
        q0=q0,
        integration=integ,
        vicon_quat=vq,
        vicon_yaw_offset_deg=psi,
    )


def synthetic_dataset(seed: int = 0) -> tuple[Dataset, Callable[[], Camera | None]]:
    """The embedded default: the synthetic rig (IMU, VICON and camera).

    Rendering the camera frames takes several seconds, so this returns the IMU + VICON dataset
    at once (well under a second) and a callable that renders the camera of the *same* rig
    (deterministic per seed) in a child process; :class:`app.state.AppState` calls it in the
    background and attaches the frames when they are ready.
    """
    from core.synthetic import make_rig

    rig = make_rig(seed=seed, with_camera=False)
    ds = build_dataset("synthetic", rig.raw_imu, rig.vicon, None, calibration=rig.calibration)

    def camera() -> Camera | None:
        from app.synthetic_camera import render_in_subprocess

        return render_in_subprocess(seed)

    return ds, camera


def course_set_loader(course_set: Any) -> Callable[[], Dataset]:
    """A loader for one :class:`core.io.CourseSet` (paths; loaded on selection)."""

    def load() -> Dataset:
        from core import io

        imu_path = getattr(course_set, "imu", None)
        if imu_path is None:
            raise DataError(course_set.name, "no IMU file in this set")
        vicon_path = getattr(course_set, "vicon", None)
        cam_path = getattr(course_set, "cam", None)
        imu = io.load_imu_any(imu_path) if hasattr(io, "load_imu_any") else io.load_imu(imu_path)
        vicon = io.load_vicon(vicon_path) if vicon_path else None
        cam = io.load_camera(cam_path) if cam_path else None
        if isinstance(imu, RawImu):
            return build_dataset(course_set.name, imu, vicon, cam)
        samples = getattr(imu, "samples", imu)  # BroadTrial or ImuSamples
        return build_dataset(course_set.name, None, vicon, cam, samples=samples)

    return load


def load_uploaded(
    kind: str, filename: str, content: bytes, limit: int = DEFAULT_UPLOAD_LIMIT
) -> RawImu | ImuSamples | Vicon | Camera:
    """Validate and load an uploaded file with the same safe loaders as files on disk.

    ``kind`` is ``"imu"``, ``"vicon"`` or ``"camera"``. The bytes go to a private temporary file
    (removed afterwards) so the loaders' own checks (restricted unpickler, size limits, shape and
    timestamp validation) apply unchanged. Raises :class:`SizeLimitError` above ``limit`` bytes
    and :class:`DataError` for anything the loader refuses.
    """
    from core import io

    name = os.path.basename(filename or "upload") or "upload"
    if len(content) > limit:
        raise SizeLimitError(
            name, f"upload is {len(content) / 1e6:.1f} MB, above the {limit / 1e6:.1f} MB limit"
        )
    if len(content) == 0:
        raise DataError(name, "empty file")
    suffix = Path(name).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise DataError(name, f"unsupported file type {suffix or '(none)'}; "
                        f"expected one of {', '.join(UPLOAD_SUFFIXES)}")
    loaders: dict[str, Callable[[str], Any]] = {
        "imu": getattr(io, "load_imu_any", io.load_imu),
        "vicon": io.load_vicon,
        "camera": io.load_camera,
    }
    if kind not in loaders:
        raise DataError(name, f"unknown upload kind {kind!r}")
    fd, tmp = tempfile.mkstemp(prefix="imu-panorama-upload-", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(content)
        try:
            obj = loaders[kind](tmp)
        except DataError as err:
            # Name the uploaded file, not the temporary path.
            raise type(err)(name, err.problem) from None
        except Exception as err:  # a loader bug must not take the server down
            why = f"{type(err).__name__}: {err}"
            raise DataError(name, f"could not read the file ({why})") from None
        return _rename_source(obj, name)
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass


def _rename_source(obj: Any, name: str) -> Any:
    try:
        return replace(obj, source=name)
    except (TypeError, ValueError):
        return obj
