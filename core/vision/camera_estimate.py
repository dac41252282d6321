"""The camera-aided estimate: an IMU-only estimate, then :func:`refine_with_camera` on it.

One function used by the CLI (``estimate --cam``, ``panorama``, ``compare``) and the app, so
"smoother + camera" means the same everywhere: the default smoother on the IMU samples, then
the camera frames correct it (time offset, camera-to-body rotation, pair rotations and loop
closures fused back into the smoother). If the guard rejects the refinement (or it is skipped),
the result is the IMU-only trajectory and the refinement says why.

Conventions: quaternions wxyz body -> world, one per IMU sample; ``time_offset`` = IMU clock
minus camera clock (s); ``R_body_cam`` maps camera-frame rays into the body frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from core.data import Camera, ImuSamples
from core.estimate_types import EstimateResult, ProgressFn
from core.panorama.camera import Camera as CameraModel
from core.panorama.pipeline import FrameOrientations

from .refine import CameraRefinement, RefineParams, refine_with_camera

#: Name of the camera-aided estimate in reports, tables and the app.
CAMERA_METHOD = "smoother + camera"

#: The IMU-only estimator the camera refines.
BASE_METHOD = "smoother"


@dataclass(frozen=True)
class CameraAidedEstimate:
    """Result of :func:`camera_aided_estimate`.

    Attributes:
        result: the camera-aided :class:`EstimateResult` (``method`` = the IMU-only method
            + ``" + camera"``, :data:`CAMERA_METHOD` for the default smoother;
            ``quat`` refined if accepted, else the IMU-only one; ``seconds`` covers both steps;
            ``info["camera_refinement"]`` is the report block).
        imu_only: the IMU-only :class:`EstimateResult` it started from.
        refinement: the :class:`CameraRefinement` (time offset, camera rotation, guard).
    """

    result: EstimateResult
    imu_only: EstimateResult
    refinement: CameraRefinement

    def frame_orientations(self, cam_ts: np.ndarray) -> FrameOrientations:
        """Camera -> world rotation per frame stamped ``cam_ts`` (camera clock, s), for the
        stitcher: the estimate at ``cam_ts + time_offset_s`` times ``R_body_cam``."""
        R = self.refinement.frame_rotations(self.result.ts, np.asarray(cam_ts, np.float64))
        return FrameOrientations(R=R, used=np.all(np.isfinite(R), axis=(1, 2)))


def camera_aided_estimate(
    samples: ImuSamples,
    camera: Camera,
    *,
    q0: np.ndarray | None = None,
    imu_only: EstimateResult | None = None,
    camera_model: CameraModel | None = None,
    params: RefineParams | None = None,
    progress: ProgressFn | None = None,
    stage_progress: Callable[[str, float], None] | None = None,
) -> CameraAidedEstimate:
    """The default smoother on ``samples``, refined with ``camera``'s frames.

    Args:
        samples: calibrated IMU samples (``ts`` s, gyro rad/s, acc g, body frame).
        camera: frames ``(K, H, W, 3)`` uint8 and their stamps (camera clock, s).
        q0: (4,) initial orientation wxyz body -> world (default
            :func:`core.initial.initial_orientation`).
        imu_only: an IMU-only estimate already computed on ``samples`` with ``q0`` (skips
            running the smoother again).
        camera_model: the frames' camera model (default: 60 x 45 deg pinhole at the frames'
            size).
        params: :class:`RefineParams`.
        progress: the smoother's iteration progress ``(done, total, cost)``.
        stage_progress: the refinement's ``(stage, fraction)`` progress.

    Returns:
        :class:`CameraAidedEstimate`. Bad camera content never raises (the refinement is
        skipped with a reason and the IMU-only trajectory returned).
    """
    from core.estimators import estimate
    from core.initial import initial_orientation
    from core.panorama.camera import make_camera

    t0 = time.perf_counter()
    q0 = initial_orientation(samples) if q0 is None else np.asarray(q0, dtype=np.float64)
    ran_base = imu_only is None
    if imu_only is None:
        imu_only = estimate(samples, BASE_METHOD, q0=q0, progress=progress)
    if camera_model is None:
        h, w = np.asarray(camera.frames).shape[1:3]
        camera_model = make_camera("pinhole", int(w), int(h))
    ref = refine_with_camera(samples, q0, imu_only.quat, camera, camera_model=camera_model,
                             params=params, progress=stage_progress)
    info = dict(imu_only.info)
    info["camera_refinement"] = ref.report()
    info["base_method"] = imu_only.method
    result = replace(imu_only, method=f"{imu_only.method} + camera", quat=np.asarray(ref.quat),
                     seconds=(time.perf_counter() - t0) + (0.0 if ran_base
                                                          else imu_only.seconds),
                     info=info)
    return CameraAidedEstimate(result=result, imu_only=imu_only, refinement=ref)
