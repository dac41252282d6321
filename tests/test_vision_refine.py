"""core.vision.refine: refine_with_camera on a drifting webcam rig, and every bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from vision_fixtures import vision_rig, yaw_mae_deg

from core import quaternion as quat
from core.data import Camera
from core.errors import DataError
from core.panorama.camera import PinholeCamera
from core.vision import REPORT_KEYS, RefineParams, refine_with_camera


def test_refinement_cuts_the_yaw_drift_and_keeps_roll_pitch() -> None:
    rig = vision_rig(0, yaw_bias_dps=0.6)
    stages = []
    res = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, rig.camera,
                             progress=lambda s, f: stages.append(s))
    yaw0, tilt0 = yaw_mae_deg(rig.imu_quat, rig.truth_quat)
    yaw1, tilt1 = yaw_mae_deg(res.quat, rig.truth_quat)
    assert res.accepted, res.reason
    assert yaw0 > 1.0 and yaw1 < 0.2 * yaw0 and yaw1 < 0.3, (yaw0, yaw1)
    assert tilt1 <= tilt0 + 0.05, (tilt0, tilt1)
    assert abs(res.time_offset_s - rig.time_offset_s) < 0.005
    rep = res.report()
    assert tuple(rep) == REPORT_KEYS
    assert rep["frames_used"] == len(rig.camera) and rep["pairs"] > len(rig.camera)
    assert rep["accepted"] is True and rep["reason"].startswith("accepted")
    assert {"features", "pairs", "calibration", "fusion", "smoother", "guard"} <= set(stages)
    # frame rotations: camera -> world at the shifted frame times, with R_body_cam
    Rf = res.frame_rotations(rig.samples.ts, rig.camera.ts)
    R_true = quat.to_matrix(quat.slerp(rig.truth_ts, rig.truth_quat,
                                       rig.camera.ts + rig.time_offset_s)) @ rig.R_body_cam
    ok = np.isfinite(Rf).all(axis=(1, 2))
    err = np.degrees(np.linalg.norm(quat.to_rotvec(quat.from_matrix(
        np.swapaxes(Rf[ok], 1, 2) @ R_true[ok])), axis=1))
    assert np.median(err) < 0.3


def _skip_reason(rig, camera, **kw) -> str:
    res = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, camera, **kw)
    assert not res.accepted
    np.testing.assert_array_equal(res.quat, quat.normalize(rig.imu_quat))  # IMU-only kept
    assert math.isfinite(res.refine_seconds)
    assert res.reason.startswith("refinement skipped: ")
    return res.reason


def test_bad_camera_content_is_skipped_with_a_reason() -> None:
    rig = vision_rig(0)
    cam = rig.camera
    far = Camera(cam.source, cam.ts + 1000.0, cam.frames)
    assert "do not overlap" in _skip_reason(rig, far)
    two = Camera(cam.source, cam.ts[:2], cam.frames[:2])
    assert "2 frames" in _skip_reason(rig, two)
    assert "camera model is 640x480" in _skip_reason(rig, cam,
                                                     camera_model=PinholeCamera(640, 480))
    black = Camera(cam.source, cam.ts, np.zeros_like(cam.frames))
    assert "usable features" in _skip_reason(rig, black)
    flat = Camera(cam.source, cam.ts, np.full_like(cam.frames, 77))
    assert "constant" in _skip_reason(rig, flat)


def test_malformed_arrays_raise_one_line_data_errors() -> None:
    rig = vision_rig(0)
    cam = rig.camera
    bad = [
        (rig.imu_quat[:-1], cam),
        (rig.imu_quat, Camera(cam.source, cam.ts[:-1], cam.frames)),
        (rig.imu_quat, Camera(cam.source, cam.ts, cam.frames[..., 0])),
        (rig.imu_quat, Camera(cam.source, cam.ts, cam.frames.astype(np.float32))),
    ]
    for q, c in bad:
        with pytest.raises(DataError) as ei:
            refine_with_camera(rig.samples, rig.q0, q, c)
        assert "\n" not in str(ei.value)


def test_without_time_offset_or_rotation_estimation() -> None:
    rig = vision_rig(0, delay_s=0.0, misalignment_deg=0.0, yaw_bias_dps=0.6)
    p = RefineParams(estimate_time_offset=False, estimate_camera_rotation=False,
                     loop_closures=False)
    res = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, rig.camera, params=p)
    assert res.accepted and res.time_offset_s == 0.0
    np.testing.assert_array_equal(res.R_body_cam, np.eye(3))
    assert yaw_mae_deg(res.quat, rig.truth_quat)[0] < 0.3


def test_a_gyro_saturating_spin_is_bridged_by_matching_across_the_break() -> None:
    # a 600 deg/s spin beyond the gyro's range: the IMU-only heading is off by ~10 degrees
    # after it, and no consecutive frames overlap during it (the chain breaks)
    rig = vision_rig(0, saturation=True, duration_s=10.0)
    res = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, rig.camera)
    yaw0, _ = yaw_mae_deg(rig.imu_quat, rig.truth_quat)
    yaw1, tilt1 = yaw_mae_deg(res.quat, rig.truth_quat)
    assert res.accepted and "re-aligned" in res.reason, res.reason
    assert yaw0 > 5.0 and yaw1 < 0.5, (yaw0, yaw1)
    assert tilt1 < 0.3
    no_reloc = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, rig.camera,
                                  params=RefineParams(relocalize=False, guard=False))
    assert yaw_mae_deg(no_reloc.quat, rig.truth_quat)[0] > 2 * yaw1  # the re-alignment counts


def test_camera_200ms_early_is_found_and_the_static_start_keeps_its_tilt() -> None:
    # frames stamped 200 ms early (time_offset +0.2 s); before the first frame only the
    # heading of the correction is applied, so the static start keeps the IMU-only tilt
    rig = vision_rig(1, delay_s=-0.2, yaw_bias_dps=1.0, world="empty_warehouse_01_1k.jpg")
    res = refine_with_camera(rig.samples, rig.q0, rig.imu_quat, rig.camera)
    assert res.accepted, res.reason
    assert abs(res.time_offset_s - 0.2) < 0.005
    yaw0, tilt0 = yaw_mae_deg(rig.imu_quat, rig.truth_quat)
    yaw1, tilt1 = yaw_mae_deg(res.quat, rig.truth_quat)
    assert yaw1 < 0.3 * yaw0 and tilt1 <= tilt0 + 0.02, (yaw0, yaw1, tilt0, tilt1)
    start = rig.samples.ts < rig.camera.ts[0] + res.time_offset_s
    tilt = quat.angle_between(  # the correction before the first frame is about world z only
        quat.multiply(res.quat[start], quat.conjugate(rig.imu_quat[start])),
        np.array([1.0, 0.0, 0.0, 0.0]))
    ang = quat.to_rotvec(quat.multiply(res.quat[start], quat.conjugate(rig.imu_quat[start])))
    assert np.all(np.abs(ang[:, :2]) < 1e-9) and np.isfinite(tilt).all()
