"""Tests of core.evaluation on trajectories with known errors (synthetic, made here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import quaternion as Q
from core.data import ImuSamples, Vicon
from core.errors import DataError
from core.evaluation import (
    broad_error_angles,
    broad_errors,
    broad_group_means,
    estimate_clock_offset,
    evaluate_vicon,
    gravity_consistency,
    load_broad_groups,
    match_vicon,
    smoothness,
    wrap_deg,
)

E3 = np.array([0.0, 0.0, 1.0])


def truth_rpy(t: np.ndarray, yaw0: float = 0.0, yaw_rate: float = 0.0) -> np.ndarray:
    """(N, 3) roll, pitch, yaw radians: 1 s level rest, then smooth motion."""
    s = np.clip(t - 1.0, 0.0, None)
    env = 1.0 - np.exp(-s)
    roll = 0.4 * env * np.sin(1.3 * s)
    pitch = 0.3 * env * np.sin(0.7 * s + 0.5) * np.sin(0.2 * s)
    yaw = yaw0 + 0.8 * env * np.sin(0.5 * s) + yaw_rate * s
    return np.stack([roll, pitch, yaw], axis=-1)


def truth_quat(t: np.ndarray, **kw: float) -> np.ndarray:
    return Q.from_euler_zyx(truth_rpy(t, **kw))


def make_vicon(t: np.ndarray, q: np.ndarray, source: str = "vicon-synthetic") -> Vicon:
    return Vicon(source=source, ts=t, rots=Q.to_matrix(q), n_dropped=0)


@pytest.fixture
def times() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    t_imu = 1000.0 + np.cumsum(rng.uniform(0.006, 0.014, size=2000))  # jittering ~100 Hz
    t_vic = np.arange(t_imu[0] + 0.003, t_imu[-1], 0.01)
    return t_imu, t_vic


def test_exact_estimate_at_other_times_has_tiny_error(times):
    t_imu, t_vic = times
    vic = make_vicon(t_vic, truth_quat(t_vic - 1000.0))
    m = evaluate_vicon(t_imu, truth_quat(t_imu - 1000.0), vic)
    assert m.n_matched == t_vic.shape[0]
    for a in ("roll", "pitch", "yaw"):
        assert m.mae_deg[a] < 0.05
        assert m.rmse_deg[a] < 0.05
    assert m.geodesic_mean_deg < 0.05
    assert abs(m.yaw_offset_deg) < 0.01
    assert t_imu[0] <= m.t_start <= m.t_end <= t_imu[-1]


def test_unnormalised_estimate_quaternions_score_like_unit_ones(times):
    """Scale does not matter (even 1e299, whose square overflows); zero and non-finite rows
    are skipped like missing VICON frames."""
    t_imu, t_vic = times
    q = Q.multiply(truth_quat(t_imu - 1000.0), qx(math.radians(2.0)))
    vic = make_vicon(t_vic, truth_quat(t_vic - 1000.0))
    unit = evaluate_vicon(t_imu, q, vic)
    scaled = q * np.where(np.arange(len(q)) % 2 == 0, 1e299, 3.0)[:, None]
    big = evaluate_vicon(t_imu, scaled, vic)
    for a in ("roll", "pitch", "yaw"):
        assert big.mae_deg[a] == pytest.approx(unit.mae_deg[a], abs=1e-9)
    holes = scaled.copy()
    holes[100:110] = 0.0
    holes[200] = np.inf
    m = evaluate_vicon(t_imu, holes, vic)
    assert m.n_skipped > 0 and math.isfinite(m.mae_deg["roll"])
    assert m.mae_deg["roll"] == pytest.approx(2.0, abs=0.05)


def test_constant_roll_offset_gives_roll_mae(times):
    t_imu, t_vic = times
    q = Q.multiply(truth_quat(t_imu - 1000.0), qx(math.radians(2.0)))  # body-frame roll
    m = evaluate_vicon(t_imu, q, make_vicon(t_vic, truth_quat(t_vic - 1000.0)))
    assert m.mae_deg["roll"] == pytest.approx(2.0, abs=0.02)
    assert m.rmse_deg["roll"] == pytest.approx(2.0, abs=0.02)
    assert m.mae_deg["pitch"] < 0.05 and m.mae_deg["yaw"] < 0.05
    assert m.geodesic_mean_deg == pytest.approx(2.0, abs=0.02)
    assert abs(m.yaw_offset_deg) < 0.01  # a body-roll offset is not mistaken for heading


def test_yaw_offset_is_removed_by_alignment_only(times):
    t_imu, t_vic = times
    qz = Q.from_euler_zyx(np.array([0.0, 0.0, math.radians(30.0)]))
    q = Q.multiply(qz, truth_quat(t_imu - 1000.0))
    vic = make_vicon(t_vic, truth_quat(t_vic - 1000.0))
    m = evaluate_vicon(t_imu, q, vic)
    assert m.yaw_offset_deg == pytest.approx(-30.0, abs=0.01)
    assert max(m.mae_deg.values()) < 0.05
    raw = evaluate_vicon(t_imu, q, vic, align_yaw=False)
    assert raw.mae_deg["yaw"] == pytest.approx(30.0, abs=0.1)
    assert raw.yaw_offset_deg == 0.0


def test_alignment_uses_only_the_first_window(times):
    """A yaw drift after the window stays in the yaw error (it is not fitted away)."""
    t_imu, t_vic = times
    drift = 0.02 * np.clip(t_imu - 1000.0 - 1.0, 0, None)  # rad, starts after the rest
    q_est = Q.multiply(Q.from_rotvec(drift[:, None] * E3), truth_quat(t_imu - 1000.0))
    m = evaluate_vicon(t_imu, q_est, make_vicon(t_vic, truth_quat(t_vic - 1000.0)))
    expected = np.degrees(np.mean(0.02 * np.clip(t_vic - 1000.0 - 1.0, 0, None)))
    assert abs(m.yaw_offset_deg) < 0.01
    assert m.mae_deg["yaw"] == pytest.approx(expected, rel=0.05)


def test_wrapped_differences_near_180(times):
    t_imu, t_vic = times
    # yaw crosses +-180 repeatedly; estimate has +3 deg of yaw, no alignment.
    vic = make_vicon(t_vic, truth_quat(t_vic - 1000.0, yaw0=math.pi))
    off = Q.from_euler_zyx(np.array([0.0, 0.0, math.radians(3.0)]))
    q = Q.multiply(off, truth_quat(t_imu - 1000.0, yaw0=math.pi))
    m = evaluate_vicon(t_imu, q, vic, align_yaw=False)
    assert m.mae_deg["yaw"] == pytest.approx(3.0, abs=0.05)
    assert m.rmse_deg["yaw"] == pytest.approx(3.0, abs=0.05)


def test_wrap_deg_range():
    x = np.array([-540.0, -180.0, -179.9, 0.0, 179.9, 180.0, 359.0, 720.5])
    w = wrap_deg(x)
    assert np.all(w >= -180.0) and np.all(w < 180.0)
    assert np.allclose(np.cos(np.radians(w)), np.cos(np.radians(x)))


def test_nan_vicon_frames_are_skipped(times):
    t_imu, t_vic = times
    q_vic = truth_quat(t_vic - 1000.0)
    rots = Q.to_matrix(q_vic)
    bad = np.arange(5, t_vic.shape[0], 37)
    rots[bad] = np.nan
    vic = Vicon("vicon-nan", t_vic, rots)
    m = evaluate_vicon(t_imu, truth_quat(t_imu - 1000.0), vic)
    assert m.n_matched == t_vic.shape[0] - bad.shape[0]
    assert m.n_skipped == bad.shape[0]
    assert np.isfinite(m.geodesic_mean_deg) and m.geodesic_mean_deg < 0.05


def test_only_the_overlap_is_scored(times):
    t_imu, t_vic = times
    t_long = np.arange(t_imu[0] - 5.0, t_imu[-1] + 5.0, 0.01)
    vic = make_vicon(t_long, truth_quat(t_long - 1000.0))
    m = evaluate_vicon(t_imu, truth_quat(t_imu - 1000.0), vic)
    inside = (t_long >= t_imu[0]) & (t_long <= t_imu[-1])
    assert m.n_matched == int(inside.sum())
    assert m.n_skipped == int((~inside).sum())
    assert m.t_start >= t_imu[0] and m.t_end <= t_imu[-1]


def test_non_overlapping_times_raise_data_error(times):
    t_imu, _ = times
    t_vic = np.arange(t_imu[-1] + 1.0, t_imu[-1] + 5.0, 0.01)
    with pytest.raises(DataError, match="vicon-late"):
        evaluate_vicon(t_imu, truth_quat(t_imu), make_vicon(t_vic, truth_quat(t_vic), "vicon-late"))


def test_bad_shapes_raise_data_error(times):
    t_imu, t_vic = times
    vic = make_vicon(t_vic, truth_quat(t_vic))
    with pytest.raises(DataError):
        match_vicon(t_imu, truth_quat(t_imu)[:-1], vic)


def test_clock_offset_is_estimated_and_can_be_applied(times):
    t_imu, _ = times
    true_offset = 0.07  # VICON clock runs 70 ms ahead
    t_true = np.arange(t_imu[0], t_imu[-1], 0.01)
    vic = make_vicon(t_true + true_offset, truth_quat(t_true - 1000.0))
    q = truth_quat(t_imu - 1000.0)
    off = estimate_clock_offset(t_imu, q, vic)
    assert off == pytest.approx(true_offset, abs=0.005)
    before = evaluate_vicon(t_imu, q, vic)
    after = evaluate_vicon(t_imu, q, vic, clock_offset=off)
    assert after.geodesic_mean_deg < 0.2 * before.geodesic_mean_deg
    assert after.clock_offset == off


# ---------------------------------------------------------------------------- BROAD metrics


def random_quats(n: int, seed: int) -> np.ndarray:
    return Q.normalize(np.random.default_rng(seed).normal(size=(n, 4)))


def qz(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def qx(b: float) -> np.ndarray:
    return np.array([math.cos(b / 2), math.sin(b / 2), 0.0, 0.0])


def test_pure_heading_error_has_zero_inclination():
    ref = random_quats(50, 1)
    est = Q.multiply(qz(math.radians(25.0)), ref)  # earth-frame rotation about vertical
    total, heading, incl = broad_error_angles(est, ref)
    assert np.allclose(np.degrees(heading), 25.0)
    assert np.allclose(np.degrees(total), 25.0)
    assert np.allclose(incl, 0.0, atol=1e-7)


def test_pure_tilt_error_has_zero_heading():
    ref = random_quats(50, 2)
    for axis in (np.array([1.0, 0, 0]), np.array([0.6, -0.8, 0.0])):
        est = Q.multiply(Q.from_rotvec(math.radians(4.0) * axis), ref)
        total, heading, incl = broad_error_angles(est, ref)
        assert np.allclose(heading, 0.0, atol=1e-7)
        assert np.allclose(np.degrees(incl), 4.0)
        assert np.allclose(np.degrees(total), 4.0)


def test_heading_after_tilt_decomposes_exactly():
    ref = random_quats(10, 3)
    a, b = math.radians(40.0), math.radians(7.0)
    est = Q.multiply(Q.multiply(qz(a), qx(b)), ref)
    total, heading, incl = broad_error_angles(est, ref)
    assert np.allclose(heading, a) and np.allclose(incl, b)
    assert np.all(total >= heading - 1e-12) and np.all(total >= incl - 1e-12)


def test_broad_rmse_movement_mask_and_nan_refs():
    n = 100
    ref = random_quats(n, 4)
    angles = np.radians(np.linspace(1.0, 10.0, n))
    est = np.stack([Q.multiply(Q.from_rotvec(angles[i] * np.array([0, 1.0, 0])), ref[i])
                    for i in range(n)])
    movement = np.zeros(n, bool)
    movement[20:80] = True
    ref_nan = ref.copy()
    ref_nan[30:35] = np.nan
    scored = movement.copy()
    scored[30:35] = False
    r = broad_errors(est, ref_nan, movement)
    expected = math.degrees(math.sqrt(np.mean(angles[scored] ** 2)))
    assert r["n_scored"] == int(scored.sum())
    assert r["inclination_rmse_deg"] == pytest.approx(expected, rel=1e-9)
    assert r["total_rmse_deg"] == pytest.approx(expected, rel=1e-9)
    assert r["heading_rmse_deg"] < 1e-5
    # sign flips of either quaternion do not change anything
    r2 = broad_errors(-est, ref_nan, movement)
    assert r2["inclination_rmse_deg"] == pytest.approx(r["inclination_rmse_deg"])


def test_broad_errors_reject_empty_and_mismatched():
    ref = random_quats(5, 5)
    with pytest.raises(DataError):
        broad_errors(ref, np.full_like(ref, np.nan), np.ones(5, bool))
    with pytest.raises(DataError):
        broad_errors(ref[:4], ref, None)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=8, max_size=8))
def test_broad_components_bounded_by_total(v):
    est = Q.normalize(np.array([v[:4]]) + np.array([[1e-3, 0, 0, 0]]))
    ref = Q.normalize(np.array([v[4:]]) + np.array([[0, 1e-3, 0, 0]]))
    total, heading, incl = broad_error_angles(est, ref)
    assert heading[0] <= total[0] + 1e-9
    assert incl[0] <= total[0] + 1e-9
    assert 0.0 <= total[0] <= math.pi + 1e-12


def test_group_means():
    trials = {
        "groups": [{"name": "all_trials"}, {"name": "rotation"}, {"name": "tapping"}],
        "trials": {
            "01_a": {"groups": ["all_trials", "rotation"]},
            "02_b": {"groups": ["all_trials", "rotation"]},
            "24_c": {"groups": ["all_trials", "tapping"]},
            "99_missing": {"groups": ["all_trials", "tapping"]},
        },
    }
    groups = load_broad_groups(trials)
    per = {"01_a": {"inclination_rmse_deg": 1.0, "n_scored": 3},
           "02_b": {"inclination_rmse_deg": 3.0, "n_scored": 3},
           "24_c": {"inclination_rmse_deg": 8.0, "n_scored": 3}}
    gm = broad_group_means(per, groups)
    assert gm["rotation"]["inclination_rmse_deg"] == pytest.approx(2.0)
    assert gm["all_trials"]["inclination_rmse_deg"] == pytest.approx(4.0)
    assert gm["all_trials"]["n_trials"] == 3
    assert gm["tapping"]["n_trials"] == 1
    with pytest.raises(DataError):
        load_broad_groups({"nope": 1})


# ---------------------------------------------------------------- ground-truth-free checks


def synthetic_samples(t: np.ndarray, q: np.ndarray) -> ImuSamples:
    """Noise-free gyro (rad/s) and accelerometer (g) of the trajectory ``q``."""
    rel = Q.multiply(Q.conjugate(q[:-1]), q[1:])
    omega = Q.to_rotvec(rel) / np.diff(t)[:, None]
    gyro = np.vstack([omega, omega[-1:]])
    acc = Q.rotate(Q.conjugate(q), E3)
    return ImuSamples("imu-synthetic", t, gyro, acc, np.zeros_like(gyro, bool), 100)


def test_gravity_consistency_zero_for_truth_and_sees_tilt(times):
    t_imu, _ = times
    q = truth_quat(t_imu - 1000.0)
    s = synthetic_samples(t_imu, q)
    g = gravity_consistency(s, q)
    assert g.n_used == len(s) and g.fraction == 1.0
    assert g.p95_deg < 1e-4
    tilted = Q.multiply(qx(math.radians(3.0)), q)  # world-frame tilt of 3 deg
    gt = gravity_consistency(s, tilted)
    assert gt.mean_deg == pytest.approx(3.0, abs=1e-6)
    assert gt.median_deg == pytest.approx(3.0, abs=1e-6)
    yawed = Q.multiply(qz(0.7), q)  # heading is invisible to gravity
    assert gravity_consistency(s, yawed).p95_deg < 1e-4


def test_gravity_consistency_skips_high_motion(times):
    t_imu, _ = times
    q = truth_quat(t_imu - 1000.0)
    s = synthetic_samples(t_imu, q)
    acc = s.acc.copy()
    acc[::2] *= 1.5  # linear acceleration on every other sample
    s2 = ImuSamples(s.source, s.ts, s.gyro, acc, s.gyro_saturated, s.static_end)
    g = gravity_consistency(s2, q)
    assert g.n_used == len(s) - len(s.ts[::2])
    assert g.p95_deg < 1e-4
    none = gravity_consistency(s2, q, acc_tol_g=0.0, max_gyro=-1.0)
    assert none.n_used == 0 and math.isnan(none.mean_deg)
    with pytest.raises(DataError):
        gravity_consistency(s, q[:-1])


def test_smoothness_detects_a_jump(times):
    t_imu, _ = times
    q = truth_quat(t_imu - 1000.0)
    s = synthetic_samples(t_imu, q)
    smooth = smoothness(t_imu, q, gyro=s.gyro)
    assert smooth.n_accel_outliers == 0
    assert smooth.max_jump_deg < 2.0
    assert smooth.gyro_residual_rms_dps < 1e-6
    jumped = q.copy()
    jumped[1000:] = Q.multiply(qx(math.radians(10.0)), q[1000:])
    j = smoothness(t_imu, jumped, gyro=s.gyro)
    assert j.max_jump_deg == pytest.approx(10.0, abs=1.5)
    assert j.n_accel_outliers >= 1
    assert j.gyro_residual_rms_dps > smooth.gyro_residual_rms_dps


@settings(max_examples=25, deadline=None)
@given(st.floats(-179.0, 179.0), st.floats(-40.0, 40.0), st.floats(-40.0, 40.0))
def test_any_heading_offset_is_removed_for_any_start_tilt(psi_deg, roll0_deg, pitch0_deg):
    t = 100.0 + np.arange(0.0, 4.0, 0.01)
    rpy = truth_rpy(t - 100.0) + np.radians([roll0_deg, pitch0_deg, 0.0])
    q_true = Q.from_euler_zyx(rpy)
    q_est = Q.multiply(qz(math.radians(psi_deg)), q_true)
    m = evaluate_vicon(t, q_est, make_vicon(t, q_true))
    assert wrap_deg(np.array(m.yaw_offset_deg + psi_deg)) == pytest.approx(0.0, abs=1e-6)
    assert m.geodesic_mean_deg < 1e-4


@pytest.mark.shared_data
def test_real_broad_groups(broad_dir):
    groups = load_broad_groups(broad_dir / "trials.json")
    assert len(groups["all_trials"]) == 39
    assert set(groups["undisturbed"]).isdisjoint(groups["disturbed"])
    present = {p.stem for p in broad_dir.glob("*.mat")}
    per = {name: {"inclination_rmse_deg": float(i)} for i, name in enumerate(sorted(present))}
    gm = broad_group_means(per, groups)
    assert gm["all_trials"]["n_trials"] == len(present)
    assert gm["all_trials"]["inclination_rmse_deg"] == pytest.approx((len(present) - 1) / 2)


def test_clock_offset_ignores_saturated_gyro_samples() -> None:
    """A saturated spin (the gyro holds a value while VICON sees the spin) pulls the rate
    correlation far off; leaving the untrusted samples out keeps it near the true offset."""
    from core.calibration import calibrate
    from core.rates import estimate_clock_offset, trusted_gyro_samples
    from core.synthetic import make_rig

    rig = make_rig(seed=3, saturation=True, with_camera=False)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    ok = trusted_gyro_samples(samples.gyro_saturated, len(samples))
    assert 0 < np.count_nonzero(~ok) < len(samples) // 10
    plain = estimate_clock_offset(samples.ts, samples.gyro, rig.vicon)
    masked = estimate_clock_offset(samples.ts, samples.gyro, rig.vicon, valid=ok)
    truth = rig.vicon_clock_offset_s
    assert abs(masked - truth) < 0.04
    assert abs(masked - truth) < abs(plain - truth) / 3
