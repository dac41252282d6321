"""``refine_with_camera``: the camera frames correct the IMU-only orientation (one call).

Stages (each reported to ``progress(stage, fraction)`` and timed in
``CameraRefinement.stage_seconds``):

1. ``features``: ORB per frame (:mod:`.features`, cached per camera);
2. ``pairs``: sequential pairs guided by the IMU estimate, matched (:mod:`.pairs`,
   :mod:`.relative`);
3. ``calibration``: time offset and camera-to-body rotation (:mod:`.calib`);
4. ``fusion``: rotation averaging over the frames (:mod:`.fusion`), then loop-closure pairs
   selected with the corrected orientations, matched, and a second averaging with them;
5. ``smoother``: the frame rotations as unary priors of the banded IMU smoother (one
   trajectory per IMU sample);
6. ``guard``: ground-truth-free acceptance (:mod:`.guard`).

Bad camera content never raises: the result has ``accepted=False`` and a reason
``"refinement skipped: <reason>"`` (the input trajectory is returned). Malformed arrays raise
:class:`core.errors.DataError` (one line).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core import quaternion as quat
from core.data import Camera, ImuSamples
from core.errors import DataError, EstimationError
from core.panorama.camera import PinholeCamera
from core.panorama.pipeline import FrameOrientations, frame_orientations

from .calib import CalibParams, estimate_calibration
from .features import FeatureParams, detect_features
from .fusion import FusionParams, correct_samples, fuse_frame_rotations, sample_priors
from .guard import GuardParams, check_refinement
from .pairs import PairParams, select_pairs
from .relative import MatchParams, PairRotation, frame_rays, match_pairs


@dataclass(frozen=True)
class RefineParams:
    """Settings of :func:`refine_with_camera` (units in the names; defaults for any rig).

    Attributes:
        max_time_offset_s: time-offset search half-range, seconds. Default 0.25.
        estimate_time_offset: estimate the offset (else 0). Default True.
        estimate_camera_rotation: estimate ``R_body_cam`` (else identity). Default True.
        loop_closures: add loop-closure pairs. Default True.
        min_frames: fewer usable frames than this -> skipped. Default 10.
        min_pairs: fewer matched sequential pairs than this -> skipped. Default 10.
        prior_sigma_deg: std of the per-frame orientation priors in the smoother, degrees.
            Default 0.05.
        use_smoother: run the IMU smoother with the frame priors (else interpolate the
            per-frame corrections between frames). Default True.
        guard: run the ground-truth-free acceptance checks. Default True.
        seed: RANSAC seed. Default 0.
        features, pairs, match, calib, fusion, guard_params: the stages' settings.
    """

    max_time_offset_s: float = 0.25
    estimate_time_offset: bool = True
    estimate_camera_rotation: bool = True
    loop_closures: bool = True
    min_frames: int = 10
    min_pairs: int = 10
    prior_sigma_deg: float = 0.05
    use_smoother: bool = True
    guard: bool = True
    seed: int = 0
    features: FeatureParams = field(default_factory=FeatureParams)
    pairs: PairParams = field(default_factory=PairParams)
    match: MatchParams = field(default_factory=MatchParams)
    calib: CalibParams = field(default_factory=CalibParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    guard_params: GuardParams = field(default_factory=GuardParams)


REPORT_KEYS = ("frames_used", "frames_skipped", "pairs", "loop_closures", "inliers_median",
               "residual_median_deg", "time_offset_ms", "camera_rotation_deg",
               "refine_seconds", "accepted", "reason")


@dataclass(frozen=True)
class CameraRefinement:
    """Result of :func:`refine_with_camera`.

    Attributes:
        quat: (T, 4) wxyz body -> world per IMU sample: refined if accepted, else the input.
        accepted: whether the refinement replaced the IMU-only estimate.
        reason: why accepted / why kept IMU-only / ``"refinement skipped: <reason>"``.
        time_offset_s: IMU clock minus camera clock, seconds (a frame stamped ``t`` was taken
            at IMU time ``t + time_offset_s``).
        R_body_cam: (3, 3) camera-frame rays -> body frame.
        camera_rotation_deg: angle of ``R_body_cam``, degrees.
        frames_used: frames with features inside the IMU's time range.
        frames_skipped: the other frames.
        pairs: accepted pair rotations (sequential + loop closures).
        loop_closures: accepted loop-closure pairs.
        inliers_median: median inlier count of the accepted pairs.
        residual_median_deg: median RMS angular residual of the accepted pairs, degrees.
        refine_seconds: wall time of the whole refinement, seconds.
        stage_seconds: wall time per stage, seconds (not part of :meth:`report`).
        guard: the acceptance figures (overlap errors, gravity consistency), if run.
    """

    quat: np.ndarray
    accepted: bool
    reason: str
    time_offset_s: float
    R_body_cam: np.ndarray
    camera_rotation_deg: float
    frames_used: int
    frames_skipped: int
    pairs: int
    loop_closures: int
    inliers_median: float
    residual_median_deg: float
    refine_seconds: float
    stage_seconds: dict[str, float] = field(default_factory=dict)
    guard: dict[str, float] = field(default_factory=dict)
    refined_quat: np.ndarray | None = field(default=None, repr=False)

    def report(self) -> dict:
        """The ``camera_refinement`` report block (JSON-ready; NaN stays NaN)."""
        return {
            "frames_used": int(self.frames_used),
            "frames_skipped": int(self.frames_skipped),
            "pairs": int(self.pairs),
            "loop_closures": int(self.loop_closures),
            "inliers_median": float(self.inliers_median),
            "residual_median_deg": float(self.residual_median_deg),
            "time_offset_ms": float(self.time_offset_s * 1e3),
            "camera_rotation_deg": float(self.camera_rotation_deg),
            "refine_seconds": float(self.refine_seconds),
            "accepted": bool(self.accepted),
            "reason": str(self.reason),
        }

    def frame_rotations(self, traj_ts: np.ndarray, cam_ts: np.ndarray) -> np.ndarray:
        """(K, 3, 3) camera -> world rotation of each frame (for the stitcher): the trajectory
        ``(traj_ts, self.quat)`` slerped at ``cam_ts + time_offset_s``, times ``R_body_cam``.
        NaN rows where a frame time falls outside the trajectory."""
        ori = frame_orientations(cam_ts, traj_ts, self.quat, self.time_offset_s)
        R = ori.R.copy()
        R[ori.used] = R[ori.used] @ self.R_body_cam
        return R


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(R)))))


def _check_inputs(samples: ImuSamples, imu_quat: np.ndarray, camera: Camera) -> np.ndarray:
    T = len(samples)
    q = np.asarray(imu_quat, dtype=np.float64)
    if q.shape != (T, 4):
        raise DataError(samples.source, f"IMU estimate has shape {q.shape}, expected ({T}, 4)")
    if not np.all(np.isfinite(q)):
        raise DataError(samples.source, "IMU estimate has non-finite quaternions")
    frames = camera.frames
    if not isinstance(frames, np.ndarray) or frames.ndim != 4 or frames.shape[3] != 3:
        raise DataError(camera.source, f"camera frames must be (K, H, W, 3), got "
                        f"{getattr(frames, 'shape', None)}")
    if frames.dtype != np.uint8:
        raise DataError(camera.source, f"camera frames must be uint8, got {frames.dtype}")
    ts = np.asarray(camera.ts, dtype=np.float64)
    if ts.ndim != 1 or ts.shape[0] != frames.shape[0]:
        raise DataError(camera.source, f"{frames.shape[0]} frames but time stamps of shape "
                        f"{ts.shape}")
    if not np.all(np.isfinite(ts)):
        raise DataError(camera.source, "non-finite frame time stamps")
    return quat.normalize(q)


def _median(x: list[float]) -> float:
    return float(np.median(x)) if x else math.nan


def refine_with_camera(samples: ImuSamples, q0: np.ndarray, imu_quat: np.ndarray,
                       camera: Camera, *, camera_model=None,
                       params: RefineParams | None = None,
                       progress: Callable[[str, float], None] | None = None
                       ) -> CameraRefinement:
    """Correct the IMU-only orientation with the camera frames.

    Args:
        samples: calibrated IMU samples (``ts`` s, gyro rad/s, acc g, body frame).
        q0: (4,) initial orientation wxyz body -> world (as given to the smoother).
        imu_quat: (T, 4) the IMU-only estimate, wxyz body -> world per sample.
        camera: frames (K, H, W, 3) uint8 and their time stamps (camera clock, seconds).
        camera_model: the frames' camera model (default :class:`PinholeCamera`, 320x240).
        params: :class:`RefineParams`.
        progress: ``progress(stage, fraction)`` with stage one of features, pairs,
            calibration, fusion, smoother, guard.

    Returns:
        :class:`CameraRefinement`. Never raises for bad camera content (skipped, with the
        reason); raises :class:`DataError` for malformed arrays.
    """
    t_start = time.perf_counter()
    p = params or RefineParams()
    cam = camera_model if camera_model is not None else PinholeCamera()
    q_imu = _check_inputs(samples, imu_quat, camera)
    imu_ts = np.asarray(samples.ts, dtype=np.float64)
    cam_ts = np.asarray(camera.ts, dtype=np.float64)
    K = cam_ts.shape[0]
    stages: dict[str, float] = {}

    def report(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, float(frac))

    def result(accepted: bool, reason: str, q: np.ndarray, offset: float = 0.0,
               R_bc: np.ndarray | None = None, used: int = 0,
               pairs: list[PairRotation] | None = None, n_loops: int = 0,
               guard: dict | None = None, refined: np.ndarray | None = None
               ) -> CameraRefinement:
        R_bc = np.eye(3) if R_bc is None else R_bc
        pairs = pairs or []
        return CameraRefinement(
            quat=q, accepted=accepted, reason=reason, time_offset_s=float(offset),
            R_body_cam=R_bc, camera_rotation_deg=_rotation_angle_deg(R_bc),
            frames_used=int(used), frames_skipped=int(K - used), pairs=len(pairs),
            loop_closures=int(n_loops),
            inliers_median=_median([x.inliers for x in pairs]),
            residual_median_deg=_median([x.residual_deg for x in pairs]),
            refine_seconds=time.perf_counter() - t_start, stage_seconds=dict(stages),
            guard=guard or {}, refined_quat=refined)

    def skipped(why: str, **kw) -> CameraRefinement:
        return result(False, f"refinement skipped: {why}", q_imu, **kw)

    # ---- cheap checks on the camera content
    if K < 3:
        return skipped(f"the camera has {K} frame{'s' if K != 1 else ''} (need at least 3)")
    if camera.frames.shape[1:3] != (cam.height, cam.width):
        return skipped(f"frames are {camera.frames.shape[2]}x{camera.frames.shape[1]}, the "
                       f"camera model is {cam.width}x{cam.height}")
    if np.any(np.diff(cam_ts) <= 0):
        return skipped("frame time stamps are not strictly increasing")
    lim = float(p.max_time_offset_s) if p.estimate_time_offset else 0.0
    near = (cam_ts + lim >= imu_ts[0]) & (cam_ts - lim <= imu_ts[-1])
    if int(near.sum()) < max(3, p.min_frames):
        return skipped(f"camera times [{cam_ts[0]:.3f}, {cam_ts[-1]:.3f}] s do not overlap the "
                       f"IMU [{imu_ts[0]:.3f}, {imu_ts[-1]:.3f}] s ({int(near.sum())} frames "
                       "inside)")

    # ---- features
    t0 = time.perf_counter()
    report("features", 0.0)
    fs = detect_features(camera.frames, cam_ts, p.features,
                         progress=lambda f: report("features", f))
    usable = fs.usable & near
    stages["features"] = time.perf_counter() - t0
    report("features", 1.0)
    if int(usable.sum()) < p.min_frames:
        kinds: dict[str, int] = {}
        for r in fs.reasons:
            if r:
                kinds[r] = kinds.get(r, 0) + 1
        detail = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
        return skipped(f"only {int(usable.sum())} of {K} frames have usable features"
                       + (f" ({detail})" if detail else ""), used=int(usable.sum()))

    # ---- sequential pairs with the IMU prior (nominal calibration)
    t0 = time.perf_counter()
    report("pairs", 0.0)
    R_imu_cam = np.full((K, 3, 3), np.nan)
    q_f = quat.slerp(imu_ts, q_imu, np.clip(cam_ts, imu_ts[0], imu_ts[-1]))
    R_imu_cam[:] = quat.to_matrix(q_f)
    rays = frame_rays(fs, cam)
    ps = select_pairs(R_imu_cam, cam_ts, usable, cam, p.pairs, loops=False)
    seq = match_pairs(fs, rays, ps.ij, R_imu_cam, cam_ts, cam, p.match, seed=p.seed,
                      progress=lambda f: report("pairs", f))
    stages["pairs"] = time.perf_counter() - t0
    report("pairs", 1.0)
    if len(seq) < p.min_pairs:
        return skipped(f"only {len(seq)} of {len(ps)} frame pairs matched (need "
                       f"{p.min_pairs})", used=int(usable.sum()), pairs=seq)

    # ---- calibration
    t0 = time.perf_counter()
    report("calibration", 0.0)
    offset, R_bc, calib_note = 0.0, np.eye(3), ""
    if p.estimate_time_offset or p.estimate_camera_rotation:
        cp = CalibParams(**{**p.calib.__dict__, "max_offset_s": max(lim, p.calib.fine_step_s),
                            "estimate_rotation": p.estimate_camera_rotation})
        if not p.estimate_time_offset:
            cp = CalibParams(**{**cp.__dict__, "coarse_step_s": cp.fine_step_s,
                                "max_offset_s": cp.fine_step_s})
        cr = estimate_calibration(seq, cam_ts, imu_ts, q_imu, cp)
        offset = cr.time_offset_s if p.estimate_time_offset else 0.0
        R_bc = cr.R_body_cam
        calib_note = cr.note
    stages["calibration"] = time.perf_counter() - t0
    report("calibration", 1.0)

    # ---- fusion: frame nodes inside the IMU range after the offset
    t0 = time.perf_counter()
    report("fusion", 0.0)
    node_ts_all = cam_ts + offset
    inside = (node_ts_all >= imu_ts[0]) & (node_ts_all <= imu_ts[-1])
    frames_in = np.flatnonzero(inside)
    if frames_in.size < 3:
        return skipped("fewer than 3 frames inside the IMU's time range after the time offset",
                       offset=offset, R_bc=R_bc, used=0, pairs=seq)
    node_of = np.full(K, -1, dtype=np.int64)
    node_of[frames_in] = np.arange(frames_in.size)
    node_ts = node_ts_all[frames_in]
    R_imu_n = quat.to_matrix(quat.slerp(imu_ts, q_imu, node_ts))
    fp = p.fusion
    fr = fuse_frame_rotations(R_imu_n, node_ts, R_imu_n, seq, node_of, R_bc, fp)
    report("fusion", 0.4)
    loops: list[PairRotation] = []
    if p.loop_closures:
        R_cam = np.full((K, 3, 3), np.nan)
        R_cam[frames_in] = fr.R @ R_bc
        ps2 = select_pairs(R_cam[frames_in], cam_ts[frames_in], usable[frames_in], cam,
                           p.pairs, loops=True)
        lp = frames_in[ps2.ij[ps2.loop]] if len(ps2) else np.zeros((0, 2), np.int64)
        if lp.shape[0]:
            R_loop = R_cam.copy()
            R_loop[~inside] = np.eye(3)
            loops = match_pairs(fs, rays, lp, R_loop, cam_ts, cam, p.match,
                                base_radius_px=math.inf, seed=p.seed + 1)
            report("fusion", 0.7)
            if loops:
                fr = fuse_frame_rotations(fr.R, node_ts, R_imu_n, seq + loops, node_of, R_bc,
                                          fp)
    all_pairs = seq + loops
    # pairs the robust loss rejected do not count as used
    kept = [x for x, w in zip(all_pairs, fr.pair_weight, strict=False) if w >= 0.5] \
        if fr.pair_weight.shape[0] == len(all_pairs) else all_pairs
    loop_ids = {id(x) for x in loops}
    n_loops = sum(1 for x in kept if id(x) in loop_ids)
    stages["fusion"] = time.perf_counter() - t0
    report("fusion", 1.0)

    # ---- back to every IMU sample
    t0 = time.perf_counter()
    report("smoother", 0.0)
    q_ref = correct_samples(imu_ts, q_imu, node_ts, R_imu_n, fr.R)
    smoother_note = ""
    if p.use_smoother:
        try:
            q_ref = _smooth_with_priors(samples, q0, q_ref, node_ts, fr.R, p)
        except ImportError:
            smoother_note = "smoother priors unavailable; corrections interpolated"
        except EstimationError as err:
            smoother_note = f"smoother failed ({err}); corrections interpolated"
    stages["smoother"] = time.perf_counter() - t0
    report("smoother", 1.0)
    used = int(np.count_nonzero(usable & inside))

    # ---- guard
    notes = "; ".join(n for n in (calib_note, smoother_note) if n)
    if not p.guard:
        return result(True, "accepted (no guard)" + (f"; {notes}" if notes else ""), q_ref,
                      offset, R_bc, used, kept, n_loops, refined=q_ref)
    t0 = time.perf_counter()
    report("guard", 0.0)
    imu_frames = frame_orientations(cam_ts, imu_ts, q_imu, 0.0)
    ref = frame_orientations(cam_ts, imu_ts, q_ref, offset)
    Rr = ref.R.copy()
    Rr[ref.used] = Rr[ref.used] @ R_bc
    verdict = check_refinement(samples, camera, cam, q_imu, imu_frames, q_ref,
                               FrameOrientations(R=Rr, used=ref.used), p.guard_params)
    stages["guard"] = time.perf_counter() - t0
    report("guard", 1.0)
    g = {"overlap_imu": verdict.overlap_imu, "overlap_refined": verdict.overlap_refined,
         "gravity_imu_deg": verdict.gravity_imu_deg,
         "gravity_refined_deg": verdict.gravity_refined_deg}
    reason = verdict.reason + (f"; {notes}" if notes else "")
    if verdict.accepted:
        return result(True, reason, q_ref, offset, R_bc, used, kept, n_loops, g, q_ref)
    return result(False, reason, q_imu, offset, R_bc, used, kept, n_loops, g, q_ref)


def _smooth_with_priors(samples: ImuSamples, q0: np.ndarray, q_init: np.ndarray,
                        node_ts: np.ndarray, R_nodes: np.ndarray, p: RefineParams) -> np.ndarray:
    """The banded IMU smoother with the frame rotations as unary priors (raises ImportError
    when this ``core.smoother`` has no ``OrientationPriors``)."""
    from core.smoother import OrientationPriors, Smoother

    idx, target = sample_priors(samples.ts, q_init, node_ts, R_nodes)
    priors = OrientationPriors(index=idx, quat=target,
                               sigma_rad=np.full(idx.shape[0], math.radians(p.prior_sigma_deg)))
    sm = Smoother(samples, q0, q_init=q_init, priors=priors)
    return np.asarray(sm.run().quat, dtype=np.float64)
