"""Tests of core.initial and the estimator registry (core.estimators) on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core import quaternion as Q
from core.calibration import calibrate
from core.data import ImuSamples
from core.errors import DataError, EstimationError
from core.estimators import ESTIMATORS, EstimatorSpec, estimate, from_function, register
from core.evaluation import evaluate_vicon
from core.initial import initial_orientation, tilt_from_acc

E3 = np.array([0.0, 0.0, 1.0])


def static_then_moving(rpy0_deg: tuple[float, float, float], n_static: int = 150,
                       n: int = 600, seed: int = 0) -> tuple[ImuSamples, np.ndarray]:
    """Samples that rest at ``rpy0`` for ``n_static`` samples, then rotate (noise-free acc)."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.006, 0.014, n))
    q0 = Q.from_euler_zyx(np.radians(np.array(rpy0_deg)))
    w = np.zeros((n, 3))
    w[n_static:] = np.array([0.8, -0.5, 1.2]) * np.sin(np.linspace(0.3, 6, n - n_static))[:, None]
    q = np.empty((n, 4))
    q[0] = q0
    for i in range(n - 1):
        q[i + 1] = Q.multiply(q[i], Q.from_rotvec((t[i + 1] - t[i]) * w[i]))
    acc = Q.rotate(Q.conjugate(q), E3) + rng.normal(0, 0.002, (n, 3))
    acc[n_static:] += 0.3 * rng.normal(size=(n - n_static, 3))  # motion: not gravity alone
    gyro = w + rng.normal(0, 1e-3, (n, 3))
    return ImuSamples("synthetic-static", t, gyro, acc, np.zeros((n, 3), bool), n_static), q


# ------------------------------------------------------------------------------- initial


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (12.0, -20.0, 0.0), (-35.0, 10.0, 0.0),
                                 (170.0, 5.0, 0.0)])
def test_initial_orientation_recovers_tilt_yaw_zero(rpy):
    samples, _ = static_then_moving(rpy)
    q0 = initial_orientation(samples)
    got = np.degrees(Q.to_euler_zyx(q0))
    assert got[0] == pytest.approx(rpy[0], abs=0.1)
    assert got[1] == pytest.approx(rpy[1], abs=0.1)
    assert got[2] == pytest.approx(0.0, abs=1e-9)
    mean_dir = samples.acc[: samples.static_end].mean(axis=0)
    mean_dir /= np.linalg.norm(mean_dir)
    assert np.allclose(Q.rotate(Q.conjugate(q0), E3), mean_dir, atol=1e-9)


def test_initial_orientation_ignores_yaw_of_the_rig():
    a, _ = static_then_moving((10.0, 5.0, 0.0))
    b, _ = static_then_moving((10.0, 5.0, 75.0))
    assert np.allclose(initial_orientation(a), initial_orientation(b), atol=1e-3)


def test_initial_orientation_uses_only_the_static_start():
    samples, _ = static_then_moving((8.0, -4.0, 0.0))
    right = np.degrees(Q.to_euler_zyx(initial_orientation(samples)))
    wrong = np.degrees(Q.to_euler_zyx(initial_orientation(samples, static_end=len(samples))))
    assert abs(right[0] - 8.0) < 0.1
    assert abs(wrong[0] - 8.0) > abs(right[0] - 8.0)


def test_initial_orientation_detects_static_start_when_unknown():
    s, _ = static_then_moving((15.0, 7.0, 0.0), n_static=200)
    unknown = ImuSamples(s.source, s.ts, s.gyro, s.acc, None, 0)  # like BROAD
    got = np.degrees(Q.to_euler_zyx(initial_orientation(unknown)))
    assert got[0] == pytest.approx(15.0, abs=0.2) and got[1] == pytest.approx(7.0, abs=0.2)


def test_initial_orientation_rejects_zero_acceleration():
    s, _ = static_then_moving((0.0, 0.0, 0.0))
    zero = ImuSamples("free-fall", s.ts, s.gyro, np.zeros_like(s.acc), None, s.static_end)
    with pytest.raises(DataError, match="free-fall"):
        initial_orientation(zero)
    with pytest.raises(DataError):
        tilt_from_acc(np.array([np.nan, 0.0, 1.0]))


# ------------------------------------------------------------------------------ registry


def test_registry_has_the_required_methods():
    assert {"integrate", "pgd"} <= set(ESTIMATORS)
    assert ESTIMATORS["pgd"].iterative and not ESTIMATORS["integrate"].iterative
    for spec in ESTIMATORS.values():
        assert spec.description


def test_unknown_method_is_a_data_error():
    s, _ = static_then_moving((0.0, 0.0, 0.0))
    with pytest.raises(DataError, match="unknown estimator"):
        estimate(s, "no-such-method")


def test_custom_method_and_non_finite_result():
    s, q_true = static_then_moving((3.0, 2.0, 0.0))
    register(from_function("_test_truth", "returns the truth", lambda smp, q0: q_true))
    register(from_function("_test_nan", "returns NaN", lambda smp, q0: np.full((len(smp), 4),
                                                                                np.nan)))
    try:
        r = estimate(s, "_test_truth")
        assert r.method == "_test_truth" and r.iterations == 0
        assert np.allclose(r.quat, q_true) and np.array_equal(r.ts, s.ts)
        assert r.seconds >= r.optimize_seconds >= 0.0
        with pytest.raises(EstimationError):
            estimate(s, "_test_nan")
    finally:
        ESTIMATORS.pop("_test_truth", None)
        ESTIMATORS.pop("_test_nan", None)


def test_estimate_passes_the_default_q0():
    seen = {}

    def capture(samples, q0, options):
        seen["q0"] = q0
        return estimate(samples, "integrate", q0=q0)

    s, _ = static_then_moving((20.0, -10.0, 0.0))
    register(EstimatorSpec("_test_capture", "captures q0", capture))
    try:
        estimate(s, "_test_capture")
    finally:
        ESTIMATORS.pop("_test_capture", None)
    assert np.allclose(seen["q0"], initial_orientation(s))


def test_integrate_follows_noise_free_gyro():
    s, q_true = static_then_moving((5.0, -3.0, 0.0))
    # exact rates (no noise) reproduce the truth from the true q0
    rel = Q.multiply(Q.conjugate(q_true[:-1]), q_true[1:])
    exact = np.vstack([Q.to_rotvec(rel) / np.diff(s.ts)[:, None], np.zeros((1, 3))])
    clean = ImuSamples(s.source, s.ts, exact, s.acc)
    r = estimate(clean, "integrate", q0=q_true[0])
    assert r.quat.shape == (len(s), 4)
    assert np.max(np.degrees(Q.angle_between(r.quat, q_true))) < 1e-4  # arccos precision


# ------------------------------------------------------------------- pgd on the synthetic rig


@pytest.fixture(scope="module")
def rig_samples():
    from core.synthetic import make_rig

    rig = make_rig(seed=3, with_camera=False, duration_s=20.0)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    return rig, samples


def with_gyro_bias(samples: ImuSamples, bias_rad_s: np.ndarray) -> ImuSamples:
    return ImuSamples(samples.source, samples.ts, samples.gyro + bias_rad_s, samples.acc,
                      samples.gyro_saturated, samples.static_end)


def test_pgd_anchors_tilt_where_integration_drifts(rig_samples):
    """An uncorrected gyro bias of ~1 deg/s makes integration's tilt drift; the gravity term
    keeps PGD's tilt where it is without the bias."""
    rig, samples = rig_samples
    biased = with_gyro_bias(samples, np.array([0.02, -0.02, 0.0]))
    calls = []
    r = estimate(biased, "pgd", progress=lambda done, total, cost: calls.append((done, total)))
    integ = estimate(biased, "integrate")
    m_pgd = evaluate_vicon(r.ts, r.quat, rig.vicon)
    m_int = evaluate_vicon(integ.ts, integ.quat, rig.vicon)
    assert m_int.mae_deg["roll"] > 2.0 and m_int.mae_deg["pitch"] > 2.0  # the bias matters
    assert m_pgd.mae_deg["roll"] < 1.5 and m_pgd.mae_deg["pitch"] < 1.5
    assert m_pgd.mae_deg["roll"] < 0.5 * m_int.mae_deg["roll"]
    assert m_pgd.mae_deg["pitch"] < 0.5 * m_int.mae_deg["pitch"]
    unbiased = evaluate_vicon(r.ts, estimate(samples, "pgd").quat, rig.vicon)
    for ax in ("roll", "pitch"):
        assert abs(m_pgd.mae_deg[ax] - unbiased.mae_deg[ax]) < 0.3
    # bookkeeping of the result
    assert r.iterations > 0 and r.cost_history.shape == (r.iterations + 1,)
    assert r.cost_history[-1] < r.cost_history[0]
    assert r.final_cost == pytest.approx(r.cost_history[-1])
    assert set(r.term_history) == {"motion", "gravity"}
    assert np.allclose(sum(r.term_history.values()), r.cost_history, rtol=1e-6)
    assert calls and calls[-1] == (r.iterations, r.iterations)
    assert r.seconds >= r.optimize_seconds > 0 and r.compile_seconds > 0


def test_pgd_respects_iters_and_tol_zero(rig_samples):
    _, samples = rig_samples
    r = estimate(samples, "pgd", iters=7, tol=0.0)
    assert r.iterations == 7 and r.cost_history.shape == (8,)
    assert math.isfinite(r.final_cost)
    loose = estimate(samples, "pgd", iters=500, tol=0.5)  # stops at the first small decrease
    assert 0 < loose.iterations < 500 and loose.info["converged"]


def test_pgd_bad_settings_are_data_errors(rig_samples):
    _, samples = rig_samples
    with pytest.raises(DataError):
        estimate(samples, "pgd", learning_rate=-1.0)
    with pytest.raises(DataError, match="unknown PGD option"):
        estimate(samples, "pgd", no_such_weight=3.0)
