"""Robustness of the camera-aided estimate beyond the development rig (see
benchmarks/bench_vision_robustness.py).

A fast spin beyond the gyro range (``make_rig(saturation=True)``, the held gyro loses ~50 deg
of yaw): the frames across the spin do not match (35-50 deg per frame at 17-12 Hz), so the
chain of sequential pairs breaks; loop candidates chosen with the fused heading after the
spin (~50 deg off, far outside the 27-deg overlap window) would not match.
``core.vision.relocalize`` matches keyframes across the break without the orientation prior
and re-aligns the rotations after it, and the IMU factors over the saturated samples lose
their weight, so the loop closures set the heading (docs/vision.md, "Gyro saturation:
bridging a spin").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import quaternion as Q
from core.calibration import calibrate
from core.initial import initial_orientation
from core.panorama.camera import PinholeCamera
from core.synthetic import make_rig
from core.vision import RefineParams, camera_aided_estimate
from core.vision.features import detect_features
from core.vision.pairs import PairParams, select_pairs
from core.vision.relative import MatchParams, frame_rays, match_pairs


@pytest.fixture(scope="module")
def spin_rig():
    """8 s, ideal 12 Hz camera (no blur: the spin alone breaks the chain), a 600 deg/s spin
    at ~5.75 s beyond the 400 deg/s gyro range."""
    rig = make_rig(9, duration_s=8.0, world_image="forest_slope_1k.jpg", saturation=True,
                   camera_preset="ideal", camera_rate_hz=12.0)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    held = rig.gyro_saturated.any(axis=1)
    after = samples.ts > samples.ts[held].max() + 0.3
    return rig, samples, after


def _yaw_error_deg(q: np.ndarray, truth: np.ndarray) -> np.ndarray:
    e = np.degrees(Q.to_euler_zyx(q)[:, 2] - Q.to_euler_zyx(truth)[:, 2])
    return np.abs((e + 180.0) % 360.0 - 180.0)


def test_spin_loops_exist_in_the_frames(spin_rig):
    """The precondition of the xfail below: the spin rig loses tens of degrees of yaw in the
    IMU, and loop-closure pairs chosen with the TRUE camera rotations do match (so a pair
    selection that does not trust the post-spin heading could fix it)."""
    rig, samples, after = spin_rig
    assert rig.gyro_saturated.any()
    cam, model = rig.camera, PinholeCamera()
    fs = detect_features(cam.frames, cam.ts)
    R = rig.camera_rotations_at(cam.ts)
    ps = select_pairs(R, cam.ts, fs.usable, model, PairParams(), loops=True)
    loops = ps.ij[ps.loop]
    t_spin = samples.ts[rig.gyro_saturated.any(axis=1)].min()
    across = loops[(cam.ts[loops[:, 0]] < t_spin) & (cam.ts[loops[:, 1]] > t_spin)]
    matched = match_pairs(fs, frame_rays(fs, model), across, R, cam.ts, model, MatchParams(),
                          base_radius_px=math.inf, seed=1)
    assert len(matched) >= 5, f"{len(matched)} of {len(across)} loop pairs across the spin"


def test_camera_recovers_the_heading_lost_in_a_saturated_spin(spin_rig):
    """The final trajectory (after the smoother with the frame priors), not only the frame
    nodes: its heading after the spin within 2 deg of the truth (IMU-only: > 20 deg off)."""
    rig, samples, after = spin_rig
    truth = Q.slerp(rig.truth.ts, rig.truth.quat, samples.ts)
    cae = camera_aided_estimate(samples, rig.camera, q0=initial_orientation(samples),
                                params=RefineParams(guard=False))
    imu_err = float(np.median(_yaw_error_deg(cae.imu_only.quat, truth)[after]))
    assert imu_err > 20.0  # the problem is there (holds today)
    cam_err = float(np.median(_yaw_error_deg(cae.result.quat, truth)[after]))
    assert cam_err < 2.0, (f"yaw error after the spin: IMU-only {imu_err:.1f} deg, with the "
                           f"camera {cam_err:.1f} deg ({cae.refinement.loop_closures} loops)")


def test_long_camera_delay_in_another_world_is_recovered():
    """Outside the webcam preset's 20-60 ms: a 150 ms late camera, 3 deg misalignment, another
    world (the benchmark's delay_p150 case, shortened): the offset within 10 ms (the smoother's
    3.5 ms gyro delay included) and the camera rotation within 0.6 deg."""
    rig = make_rig(2, duration_s=10.0, world_image="empty_warehouse_01_1k.jpg",
                   camera_delay_s=0.150, camera_misalignment_deg=3.0, camera_exposure_s=0.0,
                   low_texture=False)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    cae = camera_aided_estimate(samples, rig.camera, q0=initial_orientation(samples),
                                params=RefineParams(guard=False, loop_closures=False))
    ref = cae.refinement
    assert abs(ref.time_offset_s - rig.camera_time_offset_s) < 0.010, ref.reason
    err = Q.to_rotvec(Q.from_matrix((ref.R_body_cam @ rig.R_body_cam.T)[None]))[0]
    assert math.degrees(float(np.linalg.norm(err))) < 0.6
