"""The ground-truth-free overlap score ranks orientation estimates as the truth does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import quaternion as Q
from core.data import Camera
from core.panorama import frame_orientations, overlap_error, render_camera_frames
from core.synthetic import load_world_image


@pytest.fixture(scope="module")
def recording():
    """A 400 degree yaw sweep (so the end revisits the start) at 9 frames/s, with exposure
    variation and noise, plus the true trajectory at 100 Hz."""
    world = load_world_image()
    ts = np.arange(0.0, 34.0, 0.01)
    yaw = np.radians(400.0) * ts / ts[-1]
    rpy = np.stack([np.radians(8) * np.sin(0.7 * ts), np.radians(20) * np.sin(0.45 * ts), yaw],
                   -1)
    q = Q.from_euler_zyx(rpy)
    cam_ts = np.arange(0.5, 33.5, 1.0 / 9)
    R = Q.to_matrix(Q.slerp(ts, q, cam_ts))
    frames = render_camera_frames(world, R, rng=11)  # exposure jitter + noise on
    return Camera("synthetic", cam_ts, frames), ts, q


@pytest.fixture(scope="module")
def truth_score(recording):
    cam, ts, q = recording
    return overlap_error(cam, frame_orientations(cam.ts, ts, q))


def _drift(ts: np.ndarray, q: np.ndarray, rate_deg_s) -> np.ndarray:
    """Plain-integration-like error: a constant body-rate bias integrated over time."""
    return Q.multiply(q, Q.from_rotvec(np.radians(rate_deg_s) * (ts - ts[0])[:, None]))


def test_overlap_error_ranks_truth_estimate_integration(recording, truth_score):
    cam, ts, q = recording
    scores = {"truth": truth_score}
    for name, traj in {
        "estimate": _drift(ts, q, [0.02, 0.02, 0.05]),  # ~1 deg at the end
        "integration": _drift(ts, q, [0.1, 0.15, 0.3]),  # ~10 deg at the end
    }.items():
        res = overlap_error(cam, frame_orientations(cam.ts, ts, traj))
        assert res.frames_compared > 0.9 * len(cam)
        scores[name] = res
    for attr in ("overlap_error", "revisit_error"):
        t, e, i = (getattr(scores[k], attr) for k in ("truth", "estimate", "integration"))
        assert t < e < i, (attr, t, e, i)
    # the revisit score separates drift far more strongly than consecutive overlaps do
    assert scores["integration"].revisit_error > 2 * scores["truth"].revisit_error


def test_overlap_error_sees_frame_to_frame_jitter(recording, truth_score):
    cam, ts, q = recording
    rng = np.random.default_rng(0)
    jitter = Q.multiply(q, Q.from_rotvec(rng.normal(0, math.radians(0.5), (len(ts), 3))))
    base = truth_score
    noisy = overlap_error(cam, frame_orientations(cam.ts, ts, jitter))
    assert noisy.overlap_error > 2 * base.overlap_error
    assert np.isfinite(noisy.per_frame).sum() == noisy.frames_compared


def test_overlap_error_is_exposure_normalised(recording, truth_score):
    cam, ts, q = recording
    ori = frame_orientations(cam.ts, ts, q)
    brighter = cam.frames.copy()
    for k in range(0, len(cam), 3):  # every third frame much brighter (auto exposure)
        brighter[k] = np.clip(brighter[k] * 1.25, 0, 255).astype(np.uint8)
    cam2 = Camera(cam.source, cam.ts, brighter)
    a = truth_score.overlap_error
    b = overlap_error(cam2, ori).overlap_error
    assert b < a + 1.5  # a 25 % gain change costs far less than 0.5 deg of misalignment


@pytest.mark.slow
def test_overlap_error_ranks_like_vicon_on_the_synthetic_rig():
    """On the embedded rig, truth / the default estimate (smoother) / plain integration are
    ordered by the overlap score exactly as by their geodesic error against VICON at the frame
    times. (The seed's equal-weight PGD is left out on purpose: its ~0.5 deg frame-to-frame
    jitter costs it more overlap consistency than integration's smooth drift, although its
    VICON error is lower; see docs/panorama.md.)"""
    from core.calibration import calibrate
    from core.estimators import estimate
    from core.synthetic import make_rig

    rig = make_rig(seed=0, camera_preset="ideal")  # frames at the stamps' body orientation
    cam = rig.camera
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    vq = Q.slerp(rig.vicon.ts, Q.from_matrix(rig.vicon.rots), cam.ts)
    ok = np.all(np.isfinite(vq), axis=1)
    trajs = {"truth": (rig.truth.ts, rig.truth.quat)}
    for method in ("smoother", "integrate"):
        res = estimate(samples, method)
        trajs[method] = (res.ts, res.quat)
    vicon_err, score = {}, {}
    for name, (ts, q) in trajs.items():
        qc = Q.slerp(ts, q, cam.ts)
        vicon_err[name] = float(np.degrees(Q.angle_between(qc[ok], vq[ok])).mean())
        score[name] = overlap_error(cam, frame_orientations(cam.ts, ts, q)).overlap_error
    by_vicon = sorted(vicon_err, key=vicon_err.get)
    assert by_vicon[0] == "truth"
    assert sorted(score, key=score.get) == by_vicon, (vicon_err, score)
