"""core.vision.guard: a corrupted refinement is rejected, a good one accepted."""

from __future__ import annotations

import numpy as np
from vision_fixtures import vision_rig

from core import quaternion as quat
from core.panorama.camera import PinholeCamera
from core.panorama.pipeline import frame_orientations
from core.vision.guard import check_refinement


def _frames(rig, q, offset=0.0, R_bc=None):
    ori = frame_orientations(rig.camera.ts, rig.samples.ts, q, offset)
    if R_bc is not None:
        ori.R[ori.used] = ori.R[ori.used] @ R_bc
    return ori


def test_guard_rejects_a_corrupted_refinement_and_accepts_the_truth() -> None:
    rig = vision_rig(0, yaw_bias_dps=0.6)
    cam = PinholeCamera()
    truth = quat.slerp(rig.truth_ts, rig.truth_quat, rig.samples.ts)
    imu_frames = _frames(rig, rig.imu_quat)
    good = check_refinement(rig.samples, rig.camera, cam, rig.imu_quat, imu_frames, truth,
                            _frames(rig, truth, rig.time_offset_s, rig.R_body_cam))
    assert good.accepted, good.reason
    assert good.overlap_refined < good.overlap_imu
    # corrupted: a yaw wobble of a few degrees (photometrically inconsistent)
    t = rig.samples.ts - rig.samples.ts[0]
    wob = quat.from_rotvec(np.stack([0 * t, 0 * t, np.radians(4.0) * np.sin(3.0 * t)], -1))
    bad = quat.multiply(wob, rig.imu_quat)
    v = check_refinement(rig.samples, rig.camera, cam, rig.imu_quat, imu_frames, bad,
                         _frames(rig, bad))
    assert not v.accepted and "overlap error rose" in v.reason
    # corrupted tilt: 3 deg of roll everywhere (gravity consistency)
    tilt = quat.multiply(rig.imu_quat, quat.from_rotvec(np.radians([3.0, 0.0, 0.0])))
    v = check_refinement(rig.samples, rig.camera, cam, rig.imu_quat, imu_frames, tilt,
                         imu_frames)
    assert not v.accepted and "gravity" in v.reason
