"""Ground-truth-free acceptance of a camera-refined trajectory.

The refined trajectory replaces the IMU-only one only if both checks agree:

* **panorama overlap error** (:func:`core.panorama.consistency.overlap_error`, photometric
  disagreement of each frame with the panorama built before it) with the refined frame
  rotations (time offset and camera rotation applied) is not larger than with the IMU-only
  ones (by more than ``overlap_margin``, relative);
* the **revisit error** (the same against the panorama of frames older than 8 s) does not
  rise by more than ``revisit_margin`` (relative): a locally consistent but globally wrong
  heading passes the first check, not this one;
* **gravity consistency** (:func:`core.evaluation.gravity_consistency`, mean angle between
  the measured and predicted gravity directions) is not worse by more than
  ``gravity_margin_deg``.

For speed the overlap error is computed on at most ``max_frames`` frames (every n-th).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.data import Camera, ImuSamples
from core.evaluation import gravity_consistency
from core.panorama.consistency import overlap_error
from core.panorama.pipeline import FrameOrientations


@dataclass(frozen=True)
class GuardParams:
    """Acceptance settings.

    Attributes:
        max_frames: frames used for the overlap error at most (every n-th). Default 160.
        overlap_margin: relative increase of the overlap error still accepted. Default 0.01.
        revisit_margin: relative increase of the revisit error (frames against the panorama
            of frames older than 8 s: sees a wrong heading after a loop, which the
            frame-to-frame overlap error does not) still accepted. Default 0.02 (a heading
            17 deg off after a saturating spin raised it 4.8 % while the overlap error fell).
        gravity_margin_deg: increase of the mean gravity angle still accepted, degrees.
            Default 0.05.
        width: width of the comparison panorama, pixels. Default 720.
    """

    max_frames: int = 160
    overlap_margin: float = 0.01
    revisit_margin: float = 0.02
    gravity_margin_deg: float = 0.05
    width: int = 720


@dataclass(frozen=True)
class GuardVerdict:
    """Outcome of :func:`check_refinement`.

    Attributes:
        accepted: whether the refined trajectory is to be used.
        reason: one line with the figures.
        overlap_imu, overlap_refined: overlap errors (grey levels; NaN if no overlap).
        gravity_imu_deg, gravity_refined_deg: mean gravity-consistency angles, degrees.
    """

    accepted: bool
    reason: str
    overlap_imu: float
    overlap_refined: float
    gravity_imu_deg: float
    gravity_refined_deg: float


def _subsample(camera: Camera, ori: FrameOrientations,
               step: int) -> tuple[Camera, FrameOrientations]:
    if step <= 1:
        return camera, ori
    cam = Camera(camera.source, np.asarray(camera.ts)[::step], camera.frames[::step])
    return cam, FrameOrientations(R=ori.R[::step], used=ori.used[::step])


def check_refinement(samples: ImuSamples, camera: Camera, camera_model,
                     imu_quat: np.ndarray, imu_frames: FrameOrientations,
                     refined_quat: np.ndarray, refined_frames: FrameOrientations,
                     params: GuardParams | None = None) -> GuardVerdict:
    """Compare the refined estimate with the IMU-only one without ground truth.

    Args:
        samples: the IMU samples (gravity consistency).
        camera: the frames; ``camera_model`` their camera model.
        imu_quat, refined_quat: (T, 4) wxyz body -> world per IMU sample.
        imu_frames, refined_frames: camera -> world rotation per frame of each (the refined
            one with the estimated time offset and camera rotation).
        params: :class:`GuardParams`.
    """
    p = params or GuardParams()
    if not np.all(np.isfinite(refined_quat)):
        return GuardVerdict(False, "kept IMU-only: the refined trajectory is not finite",
                            math.nan, math.nan, math.nan, math.nan)
    step = max(1, math.ceil(len(camera) / max(1, p.max_frames)))
    both = imu_frames.used & refined_frames.used
    ov, rv = [], []
    for ori in (imu_frames, refined_frames):
        o = FrameOrientations(R=ori.R, used=both)
        cam_s, ori_s = _subsample(camera, o, step)
        res = overlap_error(cam_s, ori_s, camera_model, width=p.width)
        ov.append(res.overlap_error)
        rv.append(res.revisit_error)
    g_imu = gravity_consistency(samples, imu_quat).mean_deg
    g_ref = gravity_consistency(samples, refined_quat).mean_deg
    o_imu, o_ref = ov
    r_imu, r_ref = rv
    figures = (f"overlap error {o_imu:.3f} -> {o_ref:.3f}, revisit error {r_imu:.3f} -> "
               f"{r_ref:.3f}, gravity {g_imu:.3f} -> {g_ref:.3f} deg")
    if math.isfinite(o_imu) and not math.isfinite(o_ref):
        return GuardVerdict(False, f"kept IMU-only: no overlap with the refinement ({figures})",
                            o_imu, o_ref, g_imu, g_ref)
    if math.isfinite(o_imu) and o_ref > o_imu * (1.0 + p.overlap_margin):
        return GuardVerdict(False, f"kept IMU-only: the panorama overlap error rose ({figures})",
                            o_imu, o_ref, g_imu, g_ref)
    if math.isfinite(r_imu) and math.isfinite(r_ref) and r_ref > r_imu * (1.0 + p.revisit_margin):
        return GuardVerdict(False, f"kept IMU-only: the revisit error rose ({figures})",
                            o_imu, o_ref, g_imu, g_ref)
    if math.isfinite(g_imu) and math.isfinite(g_ref) and g_ref > g_imu + p.gravity_margin_deg:
        return GuardVerdict(False, f"kept IMU-only: gravity consistency worse ({figures})",
                            o_imu, o_ref, g_imu, g_ref)
    return GuardVerdict(True, f"accepted: {figures}", o_imu, o_ref, g_imu, g_ref)
