"""``refine_with_camera``: the camera frames correct the IMU-only orientation (one call).

Stages (each reported to ``progress(stage, fraction)`` and timed in
``CameraRefinement.stage_seconds``):

1. ``features``: ORB per frame (:mod:`.features`, cached per camera);
2. ``pairs``: sequential pairs guided by the IMU estimate, matched (:mod:`.pairs`,
   :mod:`.relative`);
3. ``calibration``: time offset and camera-to-body rotation (:mod:`.calib`);
4. ``fusion``: rotation averaging over the frames (:mod:`.fusion`), then loop-closure pairs
   selected with the corrected orientations, matched, and a second averaging with them;
5. ``smoother``: back to one trajectory per IMU sample: the per-frame corrections slerped
   between frames (default) or the frame rotations as unary priors of the banded IMU
   smoother (``use_smoother``);
6. ``guard``: ground-truth-free acceptance (:mod:`.guard`).

Bad camera content never raises: the result has ``accepted=False`` and a reason
``"refinement skipped: <reason>"`` (the input trajectory is returned). Malformed arrays raise
:class:`core.errors.DataError` (one line).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from core import quaternion as quat
from core.data import Camera, ImuSamples
from core.errors import DataError, EstimationError
from core.panorama.camera import PinholeCamera
from core.panorama.pipeline import FrameOrientations, frame_orientations
from core.smoother import OrientationPriors, Smoother, SmootherParams

from .calib import CalibParams, estimate_calibration
from .features import FeatureParams, detect_features
from .fusion import FusionParams, correct_samples, fuse_frame_rotations, sample_priors
from .guard import GuardParams, check_refinement
from .pairs import PairParams, select_pairs
from .relative import MatchParams, PairRotation, frame_rays, match_pairs
from .relocalize import align_components, chain_components, cross_component_pairs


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
        heading_window_s: the refined heading is aligned (one rotation about world z) to the
            IMU-only heading over the first this many seconds (or the static start if
            longer): the recording's heading gauge stays. Default 1.0.
        smoother_bias_walk: gyro-bias random walk of the smoother run with the frame
            priors, rad/s/sqrt(s). Default 2e-3 (the IMU-only default, 1e-4, keeps the bias
            nearly constant: with priors only after the static start it then bent the
            start's heading by 0.13 deg on the webcam rig).
        use_smoother: run the IMU smoother with the frame rotations as priors; else (default
            False) the per-frame world-frame corrections are slerped between frame times and
            applied to the IMU-only trajectory. Measured on four 40 s webcam rigs, yaw MAE vs
            VICON smoother / interpolation: 0.21 / 0.15, 0.20 / 0.08, 0.68 / 0.66 and (gyro
            saturated) 0.10 / 0.14 deg, with the same roll/pitch and gravity consistency.
        relocalize: match across breaks of the frame chain without the orientation prior
            and re-align the initial rotations (:mod:`.relocalize`). Default True.
        fusion_camera_rotation: re-estimate ``R_body_cam`` in a last averaging with all
            pairs (a global unknown of the frame graph). Default True (webcam rig 0: its
            error 0.35 -> 0.04 deg, panorama 29.8 -> 33.3 dB against 33.8 with the truth).
        saturated_weight: factor on the information of IMU factors whose gap contains a
            saturated gyro sample. Default 1e-4.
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
    heading_window_s: float = 1.0
    smoother_bias_walk: float = 2e-3
    use_smoother: bool = False
    relocalize: bool = True
    fusion_camera_rotation: bool = True
    saturated_weight: float = 1e-4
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
            at IMU time ``t + time_offset_s``); estimated even when not accepted (then
            :meth:`frame_rotations` does not apply it).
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
        When the refinement was not accepted, ``quat`` is the IMU-only input and the frames
        are placed as without the camera (no time offset, nominal camera): the estimates
        are reported but not applied. NaN rows where a frame time falls outside the
        trajectory."""
        offset = self.time_offset_s if self.accepted else 0.0
        R_bc = self.R_body_cam if self.accepted else np.eye(3)
        ori = frame_orientations(cam_ts, traj_ts, self.quat, offset)
        R = ori.R.copy()
        R[ori.used] = R[ori.used] @ R_bc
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
    run = _Run(samples, q0, imu_quat, camera, camera_model, params or RefineParams(),
               progress)
    why = run.precheck()
    if why:
        return run.skipped(why)
    for stage in (run.features, run.sequential_pairs, run.calibration, run.fusion):
        why = run.timed(stage)
        if why:
            return run.skipped(why)
    run.timed(run.smoother)
    return run.finish()


class _Run:
    """State of one refinement, stage by stage (each stage returns '' or a skip reason)."""

    def __init__(self, samples: ImuSamples, q0: np.ndarray, imu_quat: np.ndarray,
                 camera: Camera, camera_model, p: RefineParams,
                 progress: Callable[[str, float], None] | None) -> None:
        self.t_start = time.perf_counter()
        self.samples, self.q0, self.camera, self.p = samples, q0, camera, p
        self.cam = camera_model if camera_model is not None else PinholeCamera()
        self.q_imu = _check_inputs(samples, imu_quat, camera)
        self.imu_ts = np.asarray(samples.ts, dtype=np.float64)
        self.cam_ts = np.asarray(camera.ts, dtype=np.float64)
        self.K = self.cam_ts.shape[0]
        self.progress = progress
        self.stages: dict[str, float] = {}
        self.offset, self.R_bc, self.notes = 0.0, np.eye(3), []
        self.used = 0
        self.seq: list[PairRotation] = []
        self.kept: list[PairRotation] = []
        self.n_loops = 0
        self.q_ref: np.ndarray | None = None

    # ---- bookkeeping
    def report(self, stage: str, frac: float) -> None:
        if self.progress is not None:
            self.progress(stage, float(frac))

    def timed(self, stage: Callable[[], str]) -> str:
        name = stage.__name__.replace("sequential_", "")
        t0 = time.perf_counter()
        self.report(name, 0.0)
        why = stage()
        self.stages[name] = time.perf_counter() - t0
        self.report(name, 1.0)
        return why

    def result(self, accepted: bool, reason: str, q: np.ndarray,
               guard: dict | None = None) -> CameraRefinement:
        pairs = self.kept or self.seq
        return CameraRefinement(
            quat=q, accepted=accepted, reason=reason, time_offset_s=float(self.offset),
            R_body_cam=self.R_bc, camera_rotation_deg=_rotation_angle_deg(self.R_bc),
            frames_used=int(self.used), frames_skipped=int(self.K - self.used),
            pairs=len(pairs), loop_closures=int(self.n_loops),
            inliers_median=_median([x.inliers for x in pairs]),
            residual_median_deg=_median([x.residual_deg for x in pairs]),
            refine_seconds=time.perf_counter() - self.t_start, stage_seconds=dict(self.stages),
            guard=guard or {}, refined_quat=self.q_ref)

    def skipped(self, why: str) -> CameraRefinement:
        return self.result(False, f"refinement skipped: {why}", self.q_imu)

    # ---- stages
    def precheck(self) -> str:
        """Cheap checks on the camera content."""
        K, cam, ts, its = self.K, self.cam, self.cam_ts, self.imu_ts
        if K < 3:
            return f"the camera has {K} frame{'s' if K != 1 else ''} (need at least 3)"
        if self.camera.frames.shape[1:3] != (cam.height, cam.width):
            return (f"frames are {self.camera.frames.shape[2]}x{self.camera.frames.shape[1]}, "
                    f"the camera model is {cam.width}x{cam.height}")
        if np.any(np.diff(ts) <= 0):
            return "frame time stamps are not strictly increasing"
        lim = float(self.p.max_time_offset_s) if self.p.estimate_time_offset else 0.0
        self.near = (ts + lim >= its[0]) & (ts - lim <= its[-1])
        n = int(self.near.sum())
        if n < max(3, self.p.min_frames):
            return (f"camera times [{ts[0]:.3f}, {ts[-1]:.3f}] s do not overlap the IMU "
                    f"[{its[0]:.3f}, {its[-1]:.3f}] s ({n} frames inside)")
        return ""

    def features(self) -> str:
        p = self.p
        self.fs = detect_features(self.camera.frames, self.cam_ts, p.features,
                                  progress=lambda f: self.report("features", f))
        self.usable = self.fs.usable & self.near
        self.used = int(self.usable.sum())
        if self.used >= p.min_frames:
            return ""
        kinds: dict[str, int] = {}
        for r in self.fs.reasons:
            if r:
                kinds[r] = kinds.get(r, 0) + 1
        detail = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
        return (f"only {self.used} of {self.K} frames have usable features"
                + (f" ({detail})" if detail else ""))

    def sequential_pairs(self) -> str:
        """Sequential pairs with the IMU prior (nominal calibration, no time offset)."""
        p, cam, ts = self.p, self.cam, self.cam_ts
        its = self.imu_ts
        R = quat.to_matrix(quat.slerp(its, self.q_imu, np.clip(ts, its[0], its[-1])))
        self.rays = frame_rays(self.fs, cam)
        ps = select_pairs(R, ts, self.usable, cam, p.pairs, loops=False)
        self.seq = match_pairs(self.fs, self.rays, ps.ij, R, ts, cam, p.match, seed=p.seed,
                               progress=lambda f: self.report("pairs", f))
        if len(self.seq) < p.min_pairs:
            return f"only {len(self.seq)} of {len(ps)} frame pairs matched (need {p.min_pairs})"
        return ""

    def calibration(self) -> str:
        p = self.p
        if not (p.estimate_time_offset or p.estimate_camera_rotation):
            return ""
        lim = float(p.max_time_offset_s) if p.estimate_time_offset else 0.0
        cp = replace(p.calib, max_offset_s=max(lim, p.calib.fine_step_s),
                     estimate_rotation=p.estimate_camera_rotation)
        if not p.estimate_time_offset:
            cp = replace(cp, coarse_step_s=cp.fine_step_s, max_offset_s=cp.fine_step_s)
        cr = estimate_calibration(self.seq, self.cam_ts, self.imu_ts, self.q_imu, cp)
        self.offset = cr.time_offset_s if p.estimate_time_offset else 0.0
        self.R_bc = cr.R_body_cam
        if cr.note:
            self.notes.append(cr.note)
        return ""

    def fusion(self) -> str:
        """Rotation averaging over the frames inside the IMU range, then loop closures."""
        p, K = self.p, self.K
        its = self.imu_ts
        node_ts_all = self.cam_ts + self.offset
        inside = (node_ts_all >= its[0]) & (node_ts_all <= its[-1])
        frames_in = np.flatnonzero(inside)
        if frames_in.size < 3:
            return "fewer than 3 frames inside the IMU's time range after the time offset"
        node_of = np.full(K, -1, dtype=np.int64)
        node_of[frames_in] = np.arange(frames_in.size)
        self.node_ts = node_ts_all[frames_in]
        self.R_imu_n = quat.to_matrix(quat.slerp(its, self.q_imu, self.node_ts))
        imu_scale = _saturated_gap_scale(self.samples, self.node_ts, p.saturated_weight)
        R0, cross = self.relocalize(node_of)
        fr = fuse_frame_rotations(R0, self.node_ts, self.R_imu_n, self.seq + cross, node_of,
                                  self.R_bc, p.fusion, imu_scale)
        self.report("fusion", 0.4)
        loops: list[PairRotation] = []
        if p.loop_closures:
            R_cam = np.tile(np.eye(3), (K, 1, 1))
            R_cam[frames_in] = fr.R @ self.R_bc
            ps2 = select_pairs(R_cam[frames_in], self.cam_ts[frames_in],
                               self.usable[frames_in], self.cam, p.pairs, loops=True)
            lp = frames_in[ps2.ij[ps2.loop]] if len(ps2) else np.zeros((0, 2), np.int64)
            if lp.shape[0]:
                loops = match_pairs(self.fs, self.rays, lp, R_cam, self.cam_ts, self.cam,
                                    p.match, base_radius_px=math.inf, seed=p.seed + 1)
            self.report("fusion", 0.7)
            if loops:
                fr = fuse_frame_rotations(fr.R, self.node_ts, self.R_imu_n,
                                          self.seq + cross + loops, node_of, self.R_bc,
                                          p.fusion, imu_scale)
        if p.fusion_camera_rotation and p.estimate_camera_rotation:
            fr = fuse_frame_rotations(fr.R, self.node_ts, self.R_imu_n,
                                      self.seq + cross + loops, node_of, self.R_bc, p.fusion,
                                      imu_scale, refine_camera_rotation=True)
            if fr.R_body_cam is not None and _rotation_angle_deg(fr.R_body_cam) <= \
                    p.calib.max_rotation_deg:
                self.R_bc = fr.R_body_cam
        self.fr = fr
        loops = cross + loops
        all_pairs = [x for x in self.seq + loops if node_of[x.i] >= 0 and node_of[x.j] >= 0]
        # pairs the robust loss turned down do not count as used
        w = fr.pair_weight if fr.pair_weight.shape[0] == len(all_pairs) else \
            np.ones(len(all_pairs))
        self.kept = [x for x, wi in zip(all_pairs, w, strict=True) if wi >= 0.5]
        loop_ids = {id(x) for x in loops}
        self.n_loops = sum(1 for x in self.kept if id(x) in loop_ids)
        self.used = int(np.count_nonzero(self.usable & inside))
        return ""

    def relocalize(self, node_of: np.ndarray) -> tuple[np.ndarray, list[PairRotation]]:
        """Cross-component pairs across breaks of the frame chain and the initial rotations
        aligned with them (:mod:`.relocalize`)."""
        if not self.p.relocalize:
            return self.R_imu_n, []
        usable = self.usable & (node_of >= 0)
        comps = chain_components(self.K, usable, self.seq)
        if len(comps) < 2:
            return self.R_imu_n, []
        cross = cross_component_pairs(comps, self.fs, self.rays, self.cam, self.p.match,
                                      seed=self.p.seed + 2)
        R0, n = align_components(self.R_imu_n, node_of, comps, cross, self.R_bc)
        if n:
            self.notes.append(f"{n} break{'s' if n > 1 else ''} of the frame chain "
                              "re-aligned by matching across them")
        return R0, cross

    def smoother(self) -> str:
        """Back to every IMU sample: the smoother with the frame priors."""
        q_ref = correct_samples(self.imu_ts, self.q_imu, self.node_ts, self.R_imu_n,
                                self.fr.R)
        if self.p.use_smoother:
            try:
                q_ref = _smooth_with_priors(self.samples, self.q0, q_ref, self.node_ts,
                                            self.fr.R, self.p)
            except (EstimationError, DataError) as err:
                self.notes.append(f"smoother failed ({err}); corrections interpolated")
        self.q_ref = _keep_start_heading(self.samples, q_ref, self.q_imu,
                                         self.p.heading_window_s)
        return ""

    def finish(self) -> CameraRefinement:
        """The guard decides (or not, with ``guard=False``)."""
        notes = "; ".join(self.notes)
        tail = f"; {notes}" if notes else ""
        q_ref = self.q_ref
        if not self.p.guard:
            return self.result(True, "accepted (no guard)" + tail, q_ref)
        t0 = time.perf_counter()
        self.report("guard", 0.0)
        imu_frames = frame_orientations(self.cam_ts, self.imu_ts, self.q_imu, 0.0)
        ref = frame_orientations(self.cam_ts, self.imu_ts, q_ref, self.offset)
        Rr = ref.R.copy()
        Rr[ref.used] = Rr[ref.used] @ self.R_bc
        v = check_refinement(self.samples, self.camera, self.cam, self.q_imu, imu_frames, q_ref,
                             FrameOrientations(R=Rr, used=ref.used), self.p.guard_params)
        self.stages["guard"] = time.perf_counter() - t0
        self.report("guard", 1.0)
        g = {"overlap_imu": v.overlap_imu, "overlap_refined": v.overlap_refined,
             "gravity_imu_deg": v.gravity_imu_deg, "gravity_refined_deg": v.gravity_refined_deg}
        return self.result(v.accepted, v.reason + tail, q_ref if v.accepted else self.q_imu, g)


def _saturated_gap_scale(samples: ImuSamples, node_ts: np.ndarray,
                         weight: float) -> np.ndarray:
    """(K-1,) ``weight`` for node gaps containing a saturated gyro sample, else 1."""
    scale = np.ones(max(node_ts.shape[0] - 1, 0))
    sat = samples.gyro_saturated
    if sat is None or scale.size == 0:
        return scale
    bad = np.asarray(sat, dtype=bool).reshape(len(samples), -1).any(axis=1)
    if not bad.any():
        return scale
    c = np.concatenate([[0], np.cumsum(bad)])
    ts = np.asarray(samples.ts, dtype=np.float64)
    lo = np.searchsorted(ts, node_ts[:-1], side="left")
    hi = np.searchsorted(ts, node_ts[1:], side="right")
    scale[(c[np.minimum(hi, ts.shape[0])] - c[lo]) > 0] = weight
    return scale


def _keep_start_heading(samples: ImuSamples, q_ref: np.ndarray, q_imu: np.ndarray,
                        window_s: float) -> np.ndarray:
    """Rotate ``q_ref`` about world z so that its heading over the first ``window_s`` seconds
    (at least the static start) is the IMU-only one: the heading gauge of the recording (yaw
    0 at the start, ``core.initial``) stays where the user had it; the camera only removes
    the drift after it. Tilt and every relative rotation are unchanged."""
    from core.evaluation import rotate_yaw, yaw_alignment

    ts = np.asarray(samples.ts, dtype=np.float64)
    n = max(int(np.searchsorted(ts, ts[0] + window_s)), int(samples.static_end), 1)
    psi = yaw_alignment(q_ref[:n], q_imu[:n])
    return quat.normalize(rotate_yaw(q_ref, psi))


def _smooth_with_priors(samples: ImuSamples, q0: np.ndarray, q_init: np.ndarray,
                        node_ts: np.ndarray, R_nodes: np.ndarray, p: RefineParams) -> np.ndarray:
    """The banded IMU smoother with the frame rotations as unary priors."""
    idx, target = sample_priors(samples.ts, q_init, node_ts, R_nodes)
    priors = OrientationPriors(index=idx, quat=target,
                               sigma_rad=np.full(idx.shape[0], math.radians(p.prior_sigma_deg)))
    # the camera observes the gyro bias; let it wander (a constant bias fitted to the whole
    # recording would bend the heading of the static start, where there are no frames)
    sp = SmootherParams(gyro_bias_walk=p.smoother_bias_walk)
    sm = Smoother(samples, q0, params=sp, q_init=q_init, priors=priors)
    return np.asarray(sm.run().quat, dtype=np.float64)
