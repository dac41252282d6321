"""Tests of core.calibration (and the ``calibrate`` CLI) on synthetic data and the shared sets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.cli.main import main
from core import quaternion as quat
from core.calibration import (
    ACC_NOMINAL_SCALE,
    GYRO_NOMINAL_SCALE,
    Calibration,
    calibrate,
    default_calibration,
    detect_saturation,
    detect_static_period,
    estimate_clock_offset_from_counts,
    fit_calibration,
    fit_calibration_detailed,
    nominal_calibration,
)
from core.data import RawImu
from core.errors import DataError, OutputExistsError
from core.synthetic import make_rig, write_rig

#: A deliberately scrambled calibration: permuted channels, mixed signs, off-datasheet scales.
SCRAMBLED = Calibration(
    acc_channels=(2, 0, 1),
    acc_scale=(-0.0098, 0.0101, -0.0095),
    acc_bias=(505.0, -498.0, 512.0),
    gyro_channels=(5, 3, 4),
    gyro_scale=(0.0160, -0.0172, 0.0155),
    gyro_bias=(371.0, 380.0, 366.0),
)


@pytest.fixture(scope="module")
def scrambled_rigs():
    return [
        make_rig(seed, with_camera=False, calibration=SCRAMBLED, tilt_deg=40, gyro_bias_walk=0.0,
                 vicon_clock_offset_s=0.03 * seed - 0.02, vicon_ts_jitter_s=0.008)
        for seed in (1, 2)
    ]


# ---------------------------------------------------------------------------- model and json


def test_json_round_trip(tmp_path):
    path = tmp_path / "c.json"
    SCRAMBLED.to_json(path)
    back = Calibration.from_json(path)
    assert back == SCRAMBLED
    with pytest.raises(OutputExistsError):
        SCRAMBLED.to_json(path)
    SCRAMBLED.replace(description="again").to_json(path, force=True)
    assert Calibration.from_json(path).description == "again"


@pytest.mark.parametrize(
    "text",
    ["{not json", "[1, 2]", json.dumps({"acc_channels": [0, 1, 2]}), ""],
)
def test_bad_json_is_data_error(tmp_path, text):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        Calibration.from_json(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_invalid_fields_are_data_errors(tmp_path):
    d = SCRAMBLED.to_dict()
    d["gyro_channels"] = [0, 3, 4]  # channel 0 used twice
    path = tmp_path / "dup.json"
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match="exactly once"):
        Calibration.from_json(path)
    d = SCRAMBLED.to_dict()
    d["acc_scale"] = [1.0, "x", 2.0]
    path.write_text(json.dumps(d))
    with pytest.raises(DataError, match="acc_scale"):
        Calibration.from_json(path)
    with pytest.raises(DataError):
        Calibration.from_json(tmp_path / "missing.json")


def test_inverse_model_round_trip():
    rng = np.random.default_rng(3)
    w, a = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    counts = SCRAMBLED.counts_from_si(w, a)
    np.testing.assert_allclose(SCRAMBLED.gyro_from_counts(counts), w, atol=1e-12)
    np.testing.assert_allclose(SCRAMBLED.acc_from_counts(counts), a, atol=1e-12)


def test_default_calibration_is_the_shipped_asset():
    c = default_calibration()
    assert sorted(c.acc_channels + c.gyro_channels) == list(range(6))
    # fitted sensitivities are within 15 % of the datasheet (the sensors' real sensitivities
    # differ from the datasheet by 3-10 % per axis)
    assert all(0.85 < abs(s) / ACC_NOMINAL_SCALE < 1.15 for s in c.acc_scale)
    assert all(0.85 < abs(s) / GYRO_NOMINAL_SCALE < 1.15 for s in c.gyro_scale)


# ---------------------------------------------------------------------------- static period


@pytest.mark.parametrize("static_s", [1.5, 3.0, 5.0])
def test_detect_static_period_finds_the_given_length(static_s):
    rig = make_rig(4, duration_s=static_s + 8, static_s=static_s, with_camera=False)
    g = rig.calibration.gyro_counts(rig.raw_imu.counts)
    n = detect_static_period(rig.raw_imu.ts, g)
    assert abs(n - rig.static_samples) <= 6, (n, rig.static_samples)


def test_static_period_survives_a_glitch_and_is_zero_when_moving():
    rig = make_rig(5, duration_s=12, static_s=4.0, with_camera=False)
    g = rig.calibration.gyro_counts(rig.raw_imu.counts).copy()
    g[150, 1] += 25  # one spike inside the static period
    n = detect_static_period(rig.raw_imu.ts, g)
    assert abs(n - rig.static_samples) <= 6
    # drop the static start: the recording now starts moving
    start = rig.static_samples + 100
    assert detect_static_period(rig.raw_imu.ts[start:], g[start:]) == 0


def test_static_period_edge_cases():
    rng = np.random.default_rng(0)
    ts = np.cumsum(rng.uniform(0.006, 0.014, 800))
    still = np.round(370 + rng.normal(0, 0.55, (800, 3)))
    assert detect_static_period(ts, still) == 800  # never moves
    assert detect_static_period(ts[:20], still[:20]) == 0  # too short to call it static
    ramp = still + np.linspace(0, 200, 800)[:, None]  # moving from the first sample
    assert detect_static_period(ts, ramp) == 0


# ---------------------------------------------------------------------------- calibrate()


def test_calibrate_recovers_truth_and_reports():
    rig = make_rig(6, with_camera=False)
    samples, rep = calibrate(rig.raw_imu, rig.calibration)
    assert abs(rep.static_samples - rig.static_samples) <= 6
    assert rep.gyro_bias_source == "static period"
    np.testing.assert_allclose(rep.gyro_bias_counts, rig.gyro_bias_counts, atol=0.25)
    gyro_noise = 0.55 * np.abs(np.asarray(rig.calibration.gyro_scale))
    assert np.all((samples.gyro - rig.truth_gyro).std(axis=0) < 1.5 * gyro_noise)
    assert np.all(np.abs(samples.acc - rig.truth_acc).mean(axis=0) < 0.006)
    # the seed's check: after calibration the static start reads ~[0,0,1] g and ~0 rad/s
    assert max(rep.after.acc_mae_g) < 0.01 and max(rep.after.gyro_mae_rad_s) < 0.02
    assert max(rep.before.acc_mae_g) > 0.5  # naive order / signs / datasheet zero levels
    assert not rep.saturation_runs and not samples.gyro_saturated.any()
    assert "unobservable" in rep.yaw_note and "unobservable" in rep.summary()


def test_calibrate_options():
    rig = make_rig(7, with_camera=False)
    _, rep = calibrate(rig.raw_imu, rig.calibration, acc_bias="static")
    # the rig starts exactly level, so the level assumption recovers the true bias
    np.testing.assert_allclose(rep.acc_bias_counts, rig.calibration.acc_bias, atol=0.3)
    s, rep = calibrate(rig.raw_imu, rig.calibration, static=0)
    assert rep.gyro_bias_source == "calibration default" and rep.before is None
    with pytest.raises(DataError):
        calibrate(rig.raw_imu, rig.calibration, acc_bias="nope")
    bad = RawImu("bad", rig.raw_imu.ts, rig.raw_imu.counts[:, :5])
    with pytest.raises(DataError):
        calibrate(bad, rig.calibration)


# ---------------------------------------------------------------------------- saturation


@pytest.mark.parametrize("mode", ["hold", "clip"])
def test_saturation_detected_where_injected(mode):
    rig = make_rig(8, with_camera=False, saturation=True, saturation_mode=mode)
    truth = rig.gyro_saturated.any(axis=1)
    assert truth.sum() > 5
    samples, rep = calibrate(rig.raw_imu, rig.calibration)
    found = samples.gyro_saturated.any(axis=1)
    assert found[truth].mean() > 0.9  # recall
    assert found.sum() <= truth.sum() + 10  # few false alarms
    t_sat = rig.raw_imu.ts[truth] - rig.raw_imu.ts[0]
    assert any(r.t_start <= t_sat.max() and r.t_stop >= t_sat.min() for r in rep.saturation_runs)
    # an unsaturated rig reports none (covered in test_calibrate_recovers_truth_and_reports)


def test_held_reading_flags_all_axes():
    rig = make_rig(9, with_camera=False)
    g = rig.calibration.gyro_counts(rig.raw_imu.counts).copy()
    a, b = 1500, 1600
    g[a:b] = np.round(rig.gyro_bias_counts + np.array([9.0, 8.0, 12.0]))  # frozen output
    mask, observed = detect_saturation(g, rig.calibration, rest_level=rig.gyro_bias_counts)
    assert mask[a:b].all()
    assert mask[:a].sum() + mask[b:].sum() < 5
    assert observed


# ---------------------------------------------------------------------------- fitting


def test_fit_recovers_permutation_signs_scales_biases(scrambled_rigs):
    fit = fit_calibration_detailed([(r.raw_imu, r.vicon) for r in scrambled_rigs])
    c = fit.calibration
    assert c.acc_channels == SCRAMBLED.acc_channels
    assert c.gyro_channels == SCRAMBLED.gyro_channels
    np.testing.assert_array_equal(np.sign(c.acc_scale), np.sign(SCRAMBLED.acc_scale))
    np.testing.assert_array_equal(np.sign(c.gyro_scale), np.sign(SCRAMBLED.gyro_scale))
    np.testing.assert_allclose(c.acc_scale, SCRAMBLED.acc_scale, rtol=0.01)
    np.testing.assert_allclose(c.gyro_scale, SCRAMBLED.gyro_scale, rtol=0.01)
    np.testing.assert_allclose(c.acc_bias, SCRAMBLED.acc_bias, atol=0.5)
    true_gb = np.mean([r.gyro_bias_counts for r in scrambled_rigs], axis=0)
    np.testing.assert_allclose(c.gyro_bias, true_gb, atol=0.3)
    for s, r in zip(fit.sets, scrambled_rigs, strict=True):
        assert abs(s.clock_offset_s - r.vicon_clock_offset_s) < 0.01
    assert "ch" in fit.summary()


def test_fit_from_one_set():
    rig = make_rig(11, with_camera=False, calibration=SCRAMBLED, gyro_bias_walk=0.0)
    c = fit_calibration([(rig.raw_imu, rig.vicon)])
    assert c.gyro_channels == SCRAMBLED.gyro_channels and c.acc_channels == SCRAMBLED.acc_channels
    np.testing.assert_allclose(c.gyro_scale, SCRAMBLED.gyro_scale, rtol=0.01)
    with pytest.raises(DataError):
        fit_calibration([])


def test_fit_without_static_start_uses_base_bias(scrambled_rigs):
    rig = scrambled_rigs[0]
    k = rig.static_samples + 50
    moving = RawImu("moving", rig.raw_imu.ts[k:], rig.raw_imu.counts[k:])
    base = SCRAMBLED.replace(gyro_bias=tuple(rig.gyro_bias_counts))
    c = fit_calibration([(moving, rig.vicon)], base=base)
    assert c.gyro_channels == SCRAMBLED.gyro_channels
    np.testing.assert_allclose(c.gyro_scale, SCRAMBLED.gyro_scale, rtol=0.01)
    np.testing.assert_allclose(c.gyro_bias, rig.gyro_bias_counts, atol=1e-9)


def test_clock_offset():
    rig = make_rig(12, with_camera=False, vicon_clock_offset_s=0.12)
    off = estimate_clock_offset_from_counts(rig.raw_imu, rig.vicon, rig.calibration)
    assert abs(off - 0.12) < 0.01


def test_calibrate_cli(tmp_path, scrambled_rigs, capsys):
    args = []
    for i, rig in enumerate(scrambled_rigs):
        paths = write_rig(rig, tmp_path / "data", name=str(i + 1))
        args += ["--imu", str(paths["imu"]), "--vicon", str(paths["vicon"])]
    out = tmp_path / "calib.json"
    assert main(["calibrate", *args, "--out", str(out), "--quiet"]) == 0
    c = Calibration.from_json(out)
    assert c.gyro_channels == SCRAMBLED.gyro_channels
    # never overwrites without --force; --data finds the sets
    assert main(["calibrate", *args, "--out", str(out), "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["calibrate", "--data", str(tmp_path / "data"), "--out", str(out), "--force"]) == 0
    assert "per set" in capsys.readouterr().out
    assert main(["calibrate", "--imu", args[1], "--out", str(tmp_path / "x.json")]) == 2


# ---------------------------------------------------------------------------- shared data


def _load_pairs(d, sets=range(1, 7)):
    from core.io import load_imu, load_vicon

    return [
        (load_imu(d / "imu" / f"imuRaw{i}.p"), load_vicon(d / "vicon" / f"viconRot{i}.p"))
        for i in sets
    ]


@pytest.mark.shared_data
def test_shared_fit_matches_shipped(ece276a_dir):
    shipped = default_calibration()
    c = fit_calibration(_load_pairs(ece276a_dir))
    assert c.acc_channels == shipped.acc_channels
    assert c.gyro_channels == shipped.gyro_channels
    np.testing.assert_array_equal(np.sign(c.acc_scale), np.sign(shipped.acc_scale))
    np.testing.assert_array_equal(np.sign(c.gyro_scale), np.sign(shipped.gyro_scale))
    np.testing.assert_allclose(c.gyro_scale, shipped.gyro_scale, rtol=0.01)
    np.testing.assert_allclose(c.acc_scale, shipped.acc_scale, rtol=0.01)
    np.testing.assert_allclose(c.acc_bias, shipped.acc_bias, atol=0.5)


def _integrate(ts, gyro, q0):
    q = np.empty((ts.shape[0], 4))
    q[0] = q0
    dt = np.diff(ts)
    steps = quat.from_rotvec(gyro[:-1] * dt[:, None])
    for k in range(ts.shape[0] - 1):
        q[k + 1] = quat.multiply(q[k], steps[k])
    return quat.normalize(q)


def _motion_error_deg(raw, vicon, calib, seconds=4.0):
    samples, rep = calibrate(raw, calib)
    off = estimate_clock_offset_from_counts(raw, vicon, calib)
    k0 = max(rep.static_samples - 20, 0)
    k1 = int(np.searchsorted(raw.ts, raw.ts[k0] + seconds))
    ts = raw.ts[k0:k1]
    qv = quat.slerp(vicon.ts, quat.from_matrix(vicon.rots), ts + off)
    q = _integrate(ts, samples.gyro[k0:k1], qv[0])
    ok = np.isfinite(qv).all(axis=1)
    return math.degrees(float(np.max(quat.angle_between(q[ok], qv[ok])))), math.degrees(
        float(np.max(quat.angle_between(qv[ok], qv[0])))
    )


@pytest.mark.shared_data
@pytest.mark.parametrize("set_no", [3, 6])
def test_shared_gyro_integration_follows_vicon(ece276a_dir, set_no):
    (raw, vicon), = _load_pairs(ece276a_dir, [set_no])
    calib = default_calibration()
    err, moved = _motion_error_deg(raw, vicon, calib)
    assert moved > 20, "the window must contain real motion"
    assert err < 5.0, err
    # the same check fails when any gyro axis sign is flipped
    for k in range(3):
        s = list(calib.gyro_scale)
        s[k] = -s[k]
        flipped, _ = _motion_error_deg(raw, vicon, calib.replace(gyro_scale=tuple(s)))
        assert flipped > 2 * err + 5.0, (k, flipped, err)


@pytest.mark.shared_data
def test_shared_static_and_saturation(ece276a_dir):
    reports = [calibrate(raw)[1] for raw, _ in _load_pairs(ece276a_dir)]
    for r in reports:
        assert r.static_seconds > 3.0
        assert max(r.after.gyro_mae_rad_s) < 0.02 and max(r.after.acc_mae_g) < 0.03
    saturated = [bool(r.saturation_runs) for r in reports]
    assert saturated == [True, True, False, True, True, False]
    assert nominal_calibration().acc_channels == (0, 1, 2)
