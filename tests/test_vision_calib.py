"""core.vision.calib: camera-IMU time offset and camera-to-body rotation on a webcam rig."""

from __future__ import annotations

import numpy as np
from vision_fixtures import vision_rig

from core import quaternion as quat
from core.panorama.camera import PinholeCamera
from core.vision.calib import estimate_calibration
from core.vision.features import detect_features
from core.vision.pairs import select_pairs
from core.vision.relative import frame_rays, match_pairs


def _pairs(rig):
    cam = PinholeCamera()
    fs = detect_features(rig.camera.frames, rig.camera.ts)
    R = quat.to_matrix(quat.slerp(rig.samples.ts, rig.imu_quat, rig.camera.ts))
    ps = select_pairs(R, rig.camera.ts, fs.usable, cam, loops=False)
    return match_pairs(fs, frame_rays(fs, cam), ps.ij, R, rig.camera.ts, cam)


def test_time_offset_and_camera_rotation_are_recovered() -> None:
    rig = vision_rig(0, delay_s=0.06, misalignment_deg=2.0)
    res = estimate_calibration(_pairs(rig), rig.camera.ts, rig.samples.ts, rig.imu_quat)
    assert abs(res.time_offset_s - rig.time_offset_s) < 0.005, res
    err = np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(
        res.R_body_cam @ rig.R_body_cam.T))))
    assert err < 0.2, err
    assert abs(res.camera_rotation_deg - 2.0) < 0.2
    assert res.note == "" and res.offset_std_s < 0.002


def test_negative_delay_and_too_few_pairs() -> None:
    rig = vision_rig(1, delay_s=-0.12, misalignment_deg=1.0, world="forest_slope_1k.jpg")
    pairs = _pairs(rig)
    res = estimate_calibration(pairs, rig.camera.ts, rig.samples.ts, rig.imu_quat)
    assert abs(res.time_offset_s - 0.12) < 0.005, res
    few = estimate_calibration(pairs[:5], rig.camera.ts, rig.samples.ts, rig.imu_quat)
    assert few.time_offset_s == 0.0 and "too few" in few.note
