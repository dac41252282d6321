"""Tests of core.synthetic (the embedded rig) and the ``synth`` CLI."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from app.cli.main import main
from core import quaternion as quat
from core.calibration import calibrate, default_calibration
from core.errors import DataError, OutputExistsError
from core.io import find_course_sets, load_camera, load_imu, load_vicon
from core.synthetic import list_world_images, load_world_image, make_rig, write_rig


@pytest.fixture(scope="module")
def rig():
    return make_rig(0, with_camera=False)


def _integrate(ts, gyro, q0):
    q = np.empty((ts.shape[0], 4))
    q[0] = q0
    steps = quat.from_rotvec(gyro[:-1] * np.diff(ts)[:, None])
    for k in range(ts.shape[0] - 1):
        q[k + 1] = quat.multiply(q[k], steps[k])
    return q


def test_deterministic_per_seed(rig):
    again = make_rig(0, with_camera=False)
    np.testing.assert_array_equal(again.raw_imu.counts, rig.raw_imu.counts)
    np.testing.assert_array_equal(again.raw_imu.ts, rig.raw_imu.ts)
    np.testing.assert_array_equal(again.vicon.rots, rig.vicon.rots)
    other = make_rig(1, with_camera=False)
    assert not np.array_equal(other.raw_imu.counts[:500], rig.raw_imu.counts[:500])


def test_imu_format(rig):
    ts, c = rig.raw_imu.ts, rig.raw_imu.counts
    assert 1.3e9 <= ts[0] < 1.31e9
    dt = np.diff(ts)
    assert dt.min() >= 0.006 - 1e-6 and dt.max() <= 0.014 + 1e-6
    assert abs(ts[-1] - ts[0] - 40.0) < 0.02
    assert c.shape == (ts.shape[0], 6)
    np.testing.assert_array_equal(c, np.round(c))  # quantised
    cal = rig.calibration
    for ch in range(6):
        bias = (cal.acc_bias + cal.gyro_bias)[
            (cal.acc_channels + cal.gyro_channels).index(ch)
        ]
        lo, hi = (-1023, 0) if bias < 0 else (0, 1023)
        assert lo <= c[:, ch].min() and c[:, ch].max() <= hi


def test_trajectory_shape(rig):
    t = rig.raw_imu.ts - rig.raw_imu.ts[0]
    rpy = np.degrees(quat.to_euler_zyx(rig.truth.quat))
    still = t < rig.static_s
    assert np.abs(rpy[still]).max() < 1e-6  # level, yaw 0, at rest
    assert np.abs(rig.truth_gyro[still]).max() < 1e-9
    np.testing.assert_allclose(rig.truth_acc[still], [[0, 0, 1]] * int(still.sum()), atol=1e-9)
    assert rig.motion.yaw(np.array([40.0]))[0] > 2 * math.pi  # a full panorama sweep
    assert 15 < np.abs(rpy[:, 0]).max() < 50 and 15 < np.abs(rpy[:, 1]).max() < 50
    rate_limit = math.radians(400) / max(abs(s) for s in rig.calibration.gyro_scale)
    assert np.abs(rig.truth_gyro).max() < math.radians(400) and rate_limit > 0
    assert not rig.gyro_saturated.any()
    # smooth: angular acceleration bounded (hand motion, no jumps)
    acc = np.diff(rig.truth_gyro, axis=0) / np.diff(rig.truth.ts)[:, None]
    assert np.abs(acc).max() < 20.0


def test_body_rates_match_orientation_kinematics(rig):
    t = np.linspace(2.5, 39.0, 500)
    h = 1e-4
    q0, q1 = rig.motion.quat(t - h / 2), rig.motion.quat(t + h / 2)
    w = quat.to_rotvec(quat.multiply(quat.conjugate(q0), q1)) / h
    np.testing.assert_allclose(w, rig.motion.omega_body(t), atol=1e-6)


def test_calibrating_recovers_truth(rig):
    samples, rep = calibrate(rig.raw_imu, rig.calibration)
    assert abs(rep.static_samples - rig.static_samples) <= 6
    # the random-walk part of the bias is what a static-start calibration cannot know
    drift = rig.gyro_bias_drift - rig.gyro_bias_drift[: rep.static_samples].mean(axis=0)
    err_g = samples.gyro - rig.truth_gyro - drift
    noise = 0.55 * np.abs(np.asarray(rig.calibration.gyro_scale))
    assert np.all(np.abs(err_g.mean(axis=0)) < 0.2 * noise)
    assert np.all(err_g.std(axis=0) < 1.5 * noise)
    err_a = samples.acc - rig.truth_acc
    assert np.all(np.abs(err_a.mean(axis=0)) < 0.002) and np.all(err_a.std(axis=0) < 0.006)


def test_gyro_bias_walk_makes_integration_drift():
    steady = make_rig(0, with_camera=False, gyro_bias_walk=0.0)
    walking = make_rig(0, with_camera=False)
    assert not steady.gyro_bias_drift.any()
    # same trajectory and noise draws; only the bias differs
    np.testing.assert_array_equal(steady.truth.quat, walking.truth.quat)
    errs = []
    for r in (steady, walking):
        samples, _ = calibrate(r.raw_imu, r.calibration)
        q = _integrate(samples.ts, samples.gyro, r.truth.quat[0])
        errs.append(np.degrees(quat.angle_between(q, r.truth.quat)).mean())
    assert errs[1] > 2.0 * errs[0]


def test_plain_integration_tracks_truth(rig):
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    k1 = int(np.searchsorted(rig.truth.ts, rig.truth.ts[0] + rig.static_s + 6.0))
    q = _integrate(samples.ts[:k1], samples.gyro[:k1], rig.truth.quat[0])
    err = np.degrees(quat.angle_between(q, rig.truth.quat[:k1]))
    moved = np.degrees(quat.angle_between(rig.truth.quat[k1 - 1], rig.truth.quat[0]))
    assert moved > 30
    assert err.max() < 1.5, err.max()


def test_vicon_dropouts_and_timing(rig):
    assert rig.vicon.n_dropped > 0
    assert np.isnan(rig.vicon_raw_rots).any() and np.isfinite(rig.vicon.rots).all()
    dt = np.diff(rig.vicon.ts)
    assert abs(np.median(dt) - 0.01) < 1e-6
    assert abs(rig.vicon.ts[0] - rig.raw_imu.ts[0]) < 0.5
    # VICON rotations are the truth (plus 0.05 deg noise)
    q = quat.slerp(rig.truth.ts, rig.truth.quat, rig.vicon.ts)
    ok = np.isfinite(q).all(axis=1)
    err = np.degrees(quat.angle_between(q[ok], quat.from_matrix(rig.vicon.rots[ok])))
    assert np.median(err) < 0.3


def test_saturation_option():
    sat = make_rig(3, with_camera=False, saturation=True)
    assert np.abs(sat.truth_gyro).max() > math.radians(400)
    held = sat.gyro_saturated.all(axis=1)
    assert held.sum() >= 20  # "hold": all three outputs frozen, as in the shared sets
    g = sat.calibration.gyro_counts(sat.raw_imu.counts)[held]
    assert np.ptp(g, axis=0).max() <= 1
    clip = make_rig(3, with_camera=False, saturation=True, saturation_mode="clip")
    gc = clip.calibration.gyro_counts(clip.raw_imu.counts)
    k = int(np.argmax(np.abs(clip.truth_gyro).max(axis=0)))
    plateau = max(np.sum(gc[:, k] == gc[:, k].max()), np.sum(gc[:, k] == gc[:, k].min()))
    assert plateau >= 8  # a plateau at the rail
    with pytest.raises(DataError):
        make_rig(3, with_camera=False, saturation=True, saturation_mode="bogus")


def test_write_and_load_back(tmp_path, rig):
    paths = write_rig(rig, tmp_path)
    assert set(paths) == {"imu", "vicon"}
    raw = load_imu(paths["imu"])
    np.testing.assert_array_equal(raw.counts, rig.raw_imu.counts)
    np.testing.assert_array_equal(raw.ts, rig.raw_imu.ts)
    vic = load_vicon(paths["vicon"])
    assert vic.n_dropped == rig.vicon.n_dropped > 0  # NaN frames written, dropped at load
    np.testing.assert_allclose(vic.rots, rig.vicon.rots)
    with open(paths["vicon"], "rb") as fh:
        assert pickle.load(fh)["rots"].shape[:2] == (3, 3)
    with pytest.raises(OutputExistsError):
        write_rig(rig, tmp_path)
    write_rig(rig, tmp_path, force=True)
    sets = find_course_sets(tmp_path)
    assert [s.name for s in sets] == ["1"] and sets[0].vicon is not None


def test_camera_frames(tmp_path):
    cam_rig = make_rig(2, duration_s=7.0, static_s=2.0, camera_rate_hz=4.0, camera_start_s=3.0)
    cam = cam_rig.camera
    assert cam is not None and cam.frames.dtype == np.uint8
    assert cam.frames.shape[1:] == (240, 320, 3)
    assert cam.ts[0] - cam_rig.raw_imu.ts[0] > 2.9 and len(cam) >= 12
    assert cam.frames[0].std() > 5  # a real image, not a constant
    assert not np.array_equal(cam.frames[0], cam.frames[-1])
    paths = write_rig(cam_rig, tmp_path, name="7")
    back = load_camera(paths["cam"])
    np.testing.assert_array_equal(back.frames, cam.frames)
    np.testing.assert_allclose(back.ts, cam.ts)


def test_world_image():
    names = list_world_images()
    assert "st_fagans_interior_1k.jpg" in names
    img = load_world_image()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[1] == 2 * img.shape[0]
    with pytest.raises(DataError):
        load_world_image("no_such_world.jpg")


def test_bad_parameters():
    with pytest.raises(DataError):
        make_rig(0, duration_s=2.0, static_s=3.0, with_camera=False)
    assert default_calibration() == make_rig(0, duration_s=5, with_camera=False).calibration


def test_synth_cli(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["synth", "--out", str(out), "--no-camera", "--duration", "8", "--seed", "3"]) == 0
    assert "imuRaw1.p" in capsys.readouterr().out
    raw = load_imu(out / "imu" / "imuRaw1.p")
    assert abs(raw.ts[-1] - raw.ts[0] - 8.0) < 0.02
    assert main(["synth", "--out", str(out), "--no-camera", "--duration", "8"]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["synth", "--out", str(out), "--no-camera", "--duration", "8", "--force",
                 "--quiet"]) == 0


# --------------------------------------------------------------------------------------------
# The webcam effects


def _short_cam_rig(seed=2, **kw):
    return make_rig(seed, duration_s=8.0, static_s=2.0, camera_rate_hz=3.0, camera_start_s=2.5,
                    **kw)


def _mad(a, b):
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).mean())


def _fastest_frame(rig):
    w = np.linalg.norm(rig.motion.omega_body(rig.camera.ts - rig.raw_imu.ts[0]), axis=1)
    return int(np.argmax(w)), float(np.degrees(w.max()))


def test_camera_delay_stamps_frames_late():
    from core.panorama import render_view

    delay = 0.05
    rig = _short_cam_rig(camera_preset="ideal", camera_delay_s=delay)
    assert rig.camera_time_offset_s == -delay
    np.testing.assert_array_equal(rig.R_body_cam, np.eye(3))
    ideal = _short_cam_rig(camera_preset="ideal")
    np.testing.assert_array_equal(rig.camera.ts, ideal.camera.ts)  # same stamps, later views
    np.testing.assert_array_equal(rig.raw_imu.counts, ideal.raw_imu.counts)
    k, speed = _fastest_frame(rig)
    assert speed > 20.0  # deg/s: 50 ms are > 1 deg, several pixels
    world = load_world_image(rig.world_image)
    t = rig.camera.ts[k] - rig.raw_imu.ts[0]

    def view_at(tt):
        return render_view(world, quat.to_matrix(rig.motion.quat(np.array([tt])))[0])

    err = {dt: _mad(rig.camera.frames[k], view_at(t + dt)) for dt in (-2 * delay, -delay, 0.0)}
    assert err[-delay] < 0.6 * min(err[0.0], err[-2 * delay]), err
    # the rig's own truth helper gives the same rotation (stamp + time offset)
    R = rig.camera_rotations_at(rig.camera.ts[k : k + 1])[0]
    assert _mad(rig.camera.frames[k], render_view(world, R)) < 1.05 * err[-delay]


def test_camera_misalignment_rotates_the_view():
    from core.panorama import render_view

    rig = _short_cam_rig(camera_preset="ideal", camera_misalignment_deg=2.0)
    Rbc = rig.R_body_cam
    np.testing.assert_allclose(Rbc @ Rbc.T, np.eye(3), atol=1e-12)
    assert abs(np.degrees(np.arccos((np.trace(Rbc) - 1) / 2)) - 2.0) < 1e-9
    assert rig.camera_time_offset_s == 0.0
    other = _short_cam_rig(seed=3, camera_preset="ideal", camera_misalignment_deg=2.0)
    assert not np.allclose(other.R_body_cam, Rbc)  # a random axis per seed
    world = load_world_image(rig.world_image)
    k = len(rig.camera) // 2
    R_wb = quat.to_matrix(rig.orientation_at(rig.camera.ts[k : k + 1]))[0]
    err_with = _mad(rig.camera.frames[k], render_view(world, R_wb @ Rbc))
    err_without = _mad(rig.camera.frames[k], render_view(world, R_wb))
    assert err_with < 0.6 * err_without, (err_with, err_without)
    np.testing.assert_allclose(rig.camera_rotations_at(rig.camera.ts[k : k + 1])[0], R_wb @ Rbc,
                               atol=1e-6)


def _sharpness(frame):
    import cv2

    return float(cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())


def test_motion_blur_during_rotation_only():
    kw = dict(duration_s=8.0, static_s=3.0, camera_rate_hz=3.0, camera_start_s=1.0,
              camera_preset="ideal")
    sharp = make_rig(2, **kw)
    blurred = make_rig(2, camera_exposure_s=0.04, **kw)
    assert blurred.camera_effects.exposure_s == 0.04
    t = sharp.camera.ts - sharp.raw_imu.ts[0]
    static = t < 3.0 - 0.03
    assert static.sum() >= 4
    np.testing.assert_array_equal(blurred.camera.frames[static], sharp.camera.frames[static])
    k, speed = _fastest_frame(sharp)
    assert speed > 40.0  # deg/s: 40 ms sweep more than 1.6 deg, ~8 px
    assert _sharpness(blurred.camera.frames[k]) < 0.8 * _sharpness(sharp.camera.frames[k])
    moving = ~static
    ratio = [_sharpness(b) / _sharpness(s)
             for b, s in zip(blurred.camera.frames[moving], sharp.camera.frames[moving],
                             strict=True)]
    assert np.median(ratio) < 0.95 and max(ratio) < 1.05


def test_low_texture_stretches_have_few_corners():
    import cv2

    rig = make_rig(0, duration_s=14.0, static_s=2.0, camera_rate_hz=3.0, camera_start_s=2.5,
                   camera_preset="ideal", low_texture=True)
    windows = rig.camera_effects.low_texture
    assert sorted(w[2] for w in windows) == ["dark", "defocus"]
    assert make_rig(0, duration_s=14.0, with_camera=False,
                    camera_preset="ideal").camera_effects.low_texture == ()
    t = rig.camera.ts - rig.raw_imu.ts[0]
    orb = cv2.ORB_create(nfeatures=1000)  # FAST corners (threshold 20) ranked by Harris
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in rig.camera.frames]
    corners = np.array([len(orb.detect(g, None)) for g in gray])
    inside = np.zeros(t.shape, bool)
    for a, b, kind, _ in windows:
        deep = (t > a + 0.3) & (t < b - 0.3)  # past the ramps
        assert deep.sum() >= 2, (kind, a, b)
        normal = np.median(corners[(t < a - 1) | (t > b + 1)])
        assert corners[deep].max() < 0.15 * normal, (kind, corners[deep], normal)
        inside |= (t > a) & (t < b)
    assert np.median(corners[~inside]) > 100
    lv = rig.camera_effects.levels(t)
    assert lv["gain"].min() < 0.65 and lv["defocus_px"].max() > 5.0
    assert lv["noise_scale"].max() > 1.5
    for key, neutral in (("gain", 1), ("defocus_px", 0), ("noise_scale", 1)):
        assert np.all(lv[key][~inside] == neutral), key


def test_camera_presets(rig):
    from core.synthetic import CAMERA_PRESETS

    assert CAMERA_PRESETS == ("webcam", "ideal")
    e = rig.camera_effects  # the default is the webcam
    assert e.preset == "webcam"
    assert 0.020 <= e.delay_s <= 0.060 and rig.camera_time_offset_s == -e.delay_s
    assert 1.0 <= e.misalignment_deg <= 2.0 and 0.020 <= e.exposure_s <= 0.040
    assert len(e.low_texture) == 2
    ang = np.degrees(np.arccos(np.clip((np.trace(rig.R_body_cam) - 1) / 2, -1, 1)))
    assert abs(ang - e.misalignment_deg) < 1e-9
    ideal = make_rig(0, with_camera=False, camera_preset="ideal")
    ie = ideal.camera_effects
    assert (ie.delay_s, ie.misalignment_deg, ie.exposure_s, ie.low_texture) == (0, 0, 0, ())
    np.testing.assert_array_equal(ideal.R_body_cam, np.eye(3))
    # the preset touches the camera only
    np.testing.assert_array_equal(ideal.raw_imu.counts, rig.raw_imu.counts)
    np.testing.assert_array_equal(ideal.vicon.rots, rig.vicon.rots)
    # one override keeps the other draws; seeds differ
    one = make_rig(0, with_camera=False, camera_delay_s=0.1)
    assert one.camera_effects.delay_s == 0.1 and one.camera_time_offset_s == -0.1
    np.testing.assert_array_equal(one.R_body_cam, rig.R_body_cam)
    assert one.camera_effects.low_texture == e.low_texture
    assert make_rig(1, with_camera=False).camera_effects.delay_s != e.delay_s
    for bad in (dict(camera_preset="phone"), dict(camera_delay_s=2.0),
                dict(camera_misalignment_deg=-1.0), dict(camera_exposure_s=float("nan"))):
        with pytest.raises(DataError):
            make_rig(0, duration_s=5.0, with_camera=False, **bad)


def test_world_image_per_seed():
    from core.synthetic import DEFAULT_WORLD, world_for_seed

    names = list_world_images()
    assert len(names) >= 4
    assert world_for_seed(0) == DEFAULT_WORLD == make_rig(0, with_camera=False).world_image
    worlds = {world_for_seed(s) for s in range(len(names))}
    assert len(worlds) >= 4 and worlds <= set(names)
    assert make_rig(5, with_camera=False, world_image="lebombo_1k.jpg").world_image == \
        "lebombo_1k.jpg"


def test_webcam_rig_round_trip_and_camera_truth(tmp_path):
    from core.synthetic import read_camera_truth

    r = make_rig(6, duration_s=6.0, static_s=2.0, camera_rate_hz=4.0, camera_start_s=2.5)
    paths = write_rig(r, tmp_path)
    assert set(paths) == {"imu", "vicon", "cam", "cam_truth"}
    back = load_camera(paths["cam"])
    np.testing.assert_array_equal(back.frames, r.camera.frames)
    effects, d = read_camera_truth(paths["cam_truth"])
    assert effects == r.camera_effects
    np.testing.assert_allclose(effects.R_body_cam, r.R_body_cam, atol=1e-12)
    assert d["time_offset_s"] == r.camera_time_offset_s and d["world_image"] == r.world_image
    assert [s.name for s in find_course_sets(tmp_path)] == ["1"]  # the JSON is ignored
    # the camera trajectory (camera clock, camera -> world) is what the frames were made with
    ct = r.camera_trajectory()
    q = quat.slerp(ct.ts, ct.quat, back.ts)
    np.testing.assert_allclose(quat.to_matrix(q), r.camera_rotations_at(back.ts), atol=2e-4)
    (tmp_path / "bad.json").write_text("[1]")
    with pytest.raises(DataError):
        read_camera_truth(tmp_path / "bad.json")
    with pytest.raises(DataError):
        read_camera_truth(tmp_path / "missing.json")


def test_synth_cli_camera_options(tmp_path, capsys):
    from core.synthetic import read_camera_truth

    out = tmp_path / "web"
    assert main(["synth", "--out", str(out), "--duration", "4", "--static", "2", "--seed", "1",
                 "--camera-delay", "0.03", "--camera-misalignment", "1.5", "--no-low-texture",
                 "--world", "forest_slope_1k.jpg"]) == 0
    assert "time offset -30.0 ms" in capsys.readouterr().out
    effects, d = read_camera_truth(out / "cam" / "cam1.truth.json")
    assert effects.delay_s == 0.03 and effects.misalignment_deg == 1.5
    assert effects.low_texture == () and 0.02 <= effects.exposure_s <= 0.04
    assert d["world_image"] == "forest_slope_1k.jpg"
    assert main(["synth", "--out", str(tmp_path / "x"), "--duration", "4", "--static", "2",
                 "--camera-preset", "ideal", "--quiet", "--force"]) == 0
    assert read_camera_truth(tmp_path / "x" / "cam" / "cam1.truth.json")[0].preset == "ideal"
    assert main(["synth", "--out", str(tmp_path / "y"), "--no-camera", "--duration", "4",
                 "--static", "2", "--camera-delay", "3"]) == 2
    assert "camera_delay_s" in capsys.readouterr().err
