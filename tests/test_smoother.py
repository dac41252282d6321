"""Tests of core.smoother: the Gauss-Newton smoother (synthetic data; shared-data targets slow)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import smoother_reference as reference
from motion_fixtures import make_motion, tilt_error_deg

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import DataError
from core.initial import initial_orientation
from core.integration import integrate
from core.smoother import BLOCK, KD, OrientationPriors, Smoother, SmootherParams, smooth
from core.smoother_band import _normal_equations
from core.smoother_model import SmootherState, _build_problem, _cost, _residuals, _retract


def _small_problem(T: int = 6, seed: int = 0, priors: bool = False):
    rng = np.random.default_rng(seed)
    ts = np.cumsum(rng.uniform(0.008, 0.012, T))
    samples = ImuSamples("x", ts, rng.normal(0, 1, (T, 3)), rng.normal(0, 1, (T, 3)))
    p = SmootherParams(huber_k=1e9, gyro_delay=0.0)
    q0 = quat.normalize(rng.normal(size=4))
    q = quat.normalize(rng.normal(size=(T, 4)))
    st = SmootherState(q, rng.normal(size=(T, 3)), rng.normal(0, 0.1, (T, 3)))
    pr = None
    if priors:
        # repeated index 2, per-axis and scalar sigmas, residuals inside and beyond Huber's k
        index = np.array([0, 2, 2, T - 1])
        near = quat.multiply(q[index], quat.from_rotvec(rng.normal(0, 0.05, (4, 3))))
        sigma = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5], [0.01, 0.02, 0.01], [0.2, 0.2, 0.1]])
        pr = OrientationPriors(index=index, quat=near, sigma_rad=sigma, huber_k=2.0)
    return _build_problem(samples, q0, p, pr), st, p


@pytest.mark.parametrize("priors,chunk", [(False, 4096), (True, 4096), (True, 2), (False, 4)])
def test_assembly_matches_previous_implementation(priors: bool, chunk: int,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """H and g assembled in the band equal the old per-term block assembly (all of H: so no
    entry lies outside the band of width KD in the solver order), also across chunks."""
    import core.smoother_band

    monkeypatch.setattr(core.smoother_band, "_CHUNK", chunk)
    pb, st, p = _small_problem(T=7, priors=priors)
    p = dataclasses.replace(p, huber_k=1.0)  # some velocity residuals beyond Huber's k
    ne = _normal_equations(pb, st, p)
    D, O, g = reference.normal_equations(pb, st, p)
    H = reference.dense(D, O)
    assert ne.band.shape == (KD + 1, 7 * BLOCK)
    np.testing.assert_allclose(ne.dense(), H, rtol=0, atol=1e-13 * np.abs(H).max())
    np.testing.assert_allclose(ne.grad, g, rtol=0, atol=1e-13 * np.abs(g).max())
    assert _cost(pb, st, p) == pytest.approx(reference.cost(pb, st, p), rel=1e-13)


def test_banded_solve_matches_dense_solve() -> None:
    pb, st, p = _small_problem(T=9, priors=True)
    ne = _normal_equations(pb, st, p)
    H = ne.dense()
    rhs = np.random.default_rng(3).normal(size=(9, BLOCK))
    x = ne.solve(rhs)
    np.testing.assert_allclose(H @ x.reshape(-1), rhs.reshape(-1), rtol=0,
                               atol=1e-8 * np.abs(rhs).max())
    x_ref = reference.solve_block_tridiagonal(*reference.normal_equations(pb, st, p)[:2], rhs)
    np.testing.assert_allclose(x, x_ref, rtol=1e-6, atol=1e-9 * np.abs(x_ref).max())


@pytest.mark.parametrize("priors", [False, True])
def test_gradient_matches_finite_differences(priors: bool) -> None:
    pb, st, p = _small_problem(priors=priors)
    if priors:  # both Huber branches are exercised
        z = np.sqrt(np.sum(pb.prior_info * _residuals(pb, st)["prior"] ** 2, -1))
        assert (z < pb.prior_k).any() and (z > pb.prior_k).any(), z
    g = _normal_equations(pb, st, p).grad
    T = st.quat.shape[0]
    num = np.zeros((T, BLOCK))
    h = 1e-6
    for t in range(T):
        for k in range(BLOCK):
            dx = np.zeros((T, BLOCK))
            dx[t, k] = h
            num[t, k] = (_cost(pb, _retract(st, dx, 1.0), p)
                         - _cost(pb, _retract(st, -dx, 1.0), p)) / (2 * h)
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-6 * np.abs(g).max())


@pytest.mark.parametrize("priors", [False, True])
def test_gauss_newton_matrix_matches_hessian_at_zero_residual(priors: bool) -> None:
    """With noise-free data at the truth the residuals vanish and J^T W J is the Hessian."""
    m = make_motion(duration=0.05, rate_hz=100.0, seed=3, gyro_noise=0.0, acc_noise=0.0,
                    static_seconds=0.0, amplitude=1.0)
    s = m.samples
    p = SmootherParams(gyro_timing="start", gyro_delay=0.0, velocity_std=1e6)
    pr = None
    if priors:
        index = np.array([1, 3, 3])
        pr = OrientationPriors(index, m.truth[index], np.array([0.01, 0.02, 0.05]))
    pb = _build_problem(s, m.truth[0], p, pr)
    T = len(s)
    # true velocity: integrate the exact world acceleration used by the residual
    v = np.zeros((T, 3))
    a_w = quat.rotate(m.truth[:-1], s.acc[:-1])
    v[1:] = np.cumsum(np.diff(s.ts)[:, None] * 9.80665 * (a_w - [0, 0, 1]), axis=0)
    st = SmootherState(m.truth.copy(), v, np.zeros((T, 3)))
    H = _normal_equations(pb, st, p).dense()
    h = 1e-5
    num = np.zeros_like(H)
    for j in range(T * BLOCK):
        dx = np.zeros(T * BLOCK)
        dx[j] = h
        gp = _normal_equations(pb, _retract(st, dx.reshape(T, BLOCK), 1.0), p).grad
        gm = _normal_equations(pb, _retract(st, -dx.reshape(T, BLOCK), 1.0), p).grad
        num[:, j] = (gp - gm).reshape(-1) / (2 * h)
    np.testing.assert_allclose(H, num, rtol=1e-4, atol=1e-4 * np.abs(H).max())


@pytest.mark.parametrize("with_priors,use_jit", [(False, False), (True, False), (False, True),
                                                 (True, True)])
def test_same_result_as_previous_solver_on_synthetic_rig(with_priors: bool,
                                                         use_jit: bool) -> None:
    """The banded rewrite reproduces the old solve (issue 12: < 1e-6 rad)."""
    from core.calibration import calibrate
    from core.synthetic import make_rig

    rig = make_rig(seed=3, duration_s=20.0, with_camera=False)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    q0 = initial_orientation(samples)
    pr = None
    if with_priors:
        index = np.arange(0, len(samples), 400)
        pr = OrientationPriors(index, integrate(samples, q0)[index], np.full(index.size, 0.05))
    new = Smoother(samples, q0, priors=pr, use_jit=use_jit).run()
    old = reference.reference_smooth(samples, q0, priors=pr)
    assert new.iterations >= 2
    assert np.max(quat.angle_between(new.quat, old)) < 1e-6


def _yaw_error_deg(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|heading difference| (rotation about world z of est vs truth), degrees."""
    d = quat.multiply(est, quat.conjugate(truth))  # world-frame difference
    return np.degrees(np.abs(np.angle(np.exp(1j * 2 * np.arctan2(d[:, 3], d[:, 0])))))


def _drifting_motion():
    """Noisy motion whose heading drifts under integration (uncompensated z bias)."""
    return make_motion(duration=20.0, rate_hz=100.0, seed=2, gyro_noise=0.01, acc_noise=0.01,
                       gyro_bias=(0.0, 0.0, 0.03), amplitude=1.5)


def test_priors_pull_heading_onto_targets() -> None:
    m = _drifting_motion()
    s, T = m.samples, len(m.samples)
    q0 = initial_orientation(s)
    free = smooth(s, q0, gyro_delay=0.0).quat
    index = np.linspace(0, T - 1, 5).astype(int)
    pr = OrientationPriors(index, m.truth[index], np.full(5, 0.01))
    res = Smoother(s, q0, SmootherParams(gyro_delay=0.0), priors=pr).run()
    e_free, e_pr = _yaw_error_deg(free, m.truth), _yaw_error_deg(res.quat, m.truth)
    assert e_free[index].max() > 5.0, e_free[index]  # the heading has drifted without priors
    assert e_pr[index].max() < 1.0, e_pr[index]  # the targets hold it
    assert e_pr.mean() < 0.2 * e_free.mean(), (e_pr.mean(), e_free.mean())
    assert np.mean(tilt_error_deg(res.quat, m.truth)) < 0.5


def test_outlier_prior_is_down_weighted_by_huber() -> None:
    """A 60-degree wrong heading among good priors: the quadratic loss follows it (and bends
    its neighbours); the Huber loss caps its pull, so the error there stays a fraction."""
    m = _drifting_motion()
    s, T = m.samples, len(m.samples)
    q0 = initial_orientation(s)
    n, bad = 21, 10
    index = np.linspace(0, T - 1, n).astype(int)
    target = m.truth[index].copy()
    target[bad] = quat.multiply(quat.from_rotvec(np.array([0.0, 0.0, np.radians(60.0)])),
                                target[bad])
    p = SmootherParams(gyro_delay=0.0)
    at_bad, at_good = {}, {}
    for k in (3.0, 1e9):  # Huber vs (effectively) quadratic
        pr = OrientationPriors(index, target, np.full(n, 0.02), huber_k=k)
        e = _yaw_error_deg(Smoother(s, q0, p, priors=pr).run().quat, m.truth)
        at_bad[k], at_good[k] = e[index[bad]], np.delete(e[index], bad).max()
    assert at_bad[1e9] > 20.0, at_bad  # the quadratic prior follows the outlier
    assert at_bad[3.0] < 0.25 * at_bad[1e9], at_bad
    assert at_good[3.0] < 2.0 and at_good[3.0] < 0.5 * at_good[1e9], at_good


def test_priors_validation() -> None:
    m = make_motion(duration=2.0, rate_hz=100.0, seed=1)
    s, T = m.samples, len(m.samples)
    q0 = initial_orientation(s)
    ok = dict(index=np.array([0, 5]), quat=m.truth[[0, 5]], sigma_rad=np.array([0.1, 0.1]))
    for change in ({"index": np.array([0, T])}, {"index": np.array([0.0, 5.0])},
                   {"quat": m.truth[[0]]}, {"sigma_rad": np.array([0.1, 0.0])},
                   {"sigma_rad": np.ones((2, 2))}, {"huber_k": -1.0}):
        with pytest.raises(DataError):
            Smoother(s, q0, priors=OrientationPriors(**{**ok, **change}))
    # no priors at all: the heading gauge stays, so the system is still positive definite
    empty = OrientationPriors(np.zeros(0, int), np.zeros((0, 4)), np.zeros(0))
    res = Smoother(s, q0, priors=empty).run()
    np.testing.assert_allclose(res.quat, Smoother(s, q0).run().quat, atol=1e-12)


def _pgd_tilt(samples: ImuSamples, truth: np.ndarray) -> float:
    pytest.importorskip("core.optimizer", reason="core.optimizer (PGD) not available yet")
    from core.estimators import estimate

    res = estimate(samples, "pgd", q0=initial_orientation(samples))
    return float(np.mean(tilt_error_deg(res.quat, truth)))


def test_beats_integration_and_pgd_on_noisy_biased_motion() -> None:
    m = make_motion(duration=30.0, rate_hz=100.0, seed=5, gyro_noise=0.02, acc_noise=0.02,
                    gyro_bias=(0.01, -0.008, 0.006), jitter=0.4, amplitude=2.0)
    q0 = initial_orientation(m.samples)
    res = smooth(m.samples, q0)
    e_s = float(np.mean(tilt_error_deg(res.quat, m.truth)))
    e_i = float(np.mean(tilt_error_deg(integrate(m.samples, q0), m.truth)))
    assert e_s < 0.8, e_s
    assert e_s < 0.25 * e_i, (e_s, e_i)
    assert res.iterations <= 10
    assert res.cost_history[-1] < res.cost_history[0]
    e_p = _pgd_tilt(m.samples, m.truth)
    assert e_s < e_p, (e_s, e_p)


def test_bias_state_recovers_constant_gyro_bias() -> None:
    bias = np.array([0.02, -0.015, 0.01])
    m = make_motion(duration=40.0, rate_hz=100.0, seed=7, gyro_noise=0.005, acc_noise=0.01,
                    gyro_bias=tuple(bias), amplitude=2.0)
    # noise model of this synthetic IMU (the defaults are inflated for real rigs)
    res = smooth(m.samples, initial_orientation(m.samples), gyro_delay=0.0, gyro_noise=0.001,
                 gyro_bias_std=0.1)
    est = res.state.gyro_bias[m.samples.static_end:].mean(axis=0)
    np.testing.assert_allclose(est, bias, atol=2e-3)
    # and the bias does not leak into the tilt
    assert np.mean(tilt_error_deg(res.quat, m.truth)) < 0.3


def test_velocity_states_survive_linear_acceleration() -> None:
    """Translation: per-sample gravity is off by degrees; the velocity states are not."""
    m = make_motion(duration=40.0, rate_hz=100.0, seed=11, gyro_noise=0.01, acc_noise=0.01,
                    translation=0.6, amplitude=1.5)
    s = m.samples
    naive = quat.rotate(m.truth, s.acc)  # world-frame specific force, should be e3
    cos = np.clip(naive[:, 2] / np.linalg.norm(naive, axis=1), -1.0, 1.0)
    per_sample_tilt = np.degrees(np.arccos(cos))[s.static_end:]
    assert np.sqrt(np.mean(per_sample_tilt**2)) > 5.0  # strong linear accelerations
    res = smooth(s, initial_orientation(s), gyro_delay=0.0)
    e = tilt_error_deg(res.quat, m.truth)
    assert np.sqrt(np.mean(e**2)) < 0.6, np.sqrt(np.mean(e**2))
    assert np.abs(res.state.velocity).max() < 5.0


def test_saturated_samples_are_down_weighted() -> None:
    """Stuck gyro samples flagged as saturated must not drag the tilt."""
    m = make_motion(duration=30.0, rate_hz=100.0, seed=4, gyro_noise=0.005, amplitude=2.5)
    s = m.samples
    gyro = s.gyro.copy()
    sat = np.zeros((len(s), 3), bool)
    for start in (800, 1600, 2400):
        gyro[start:start + 60] = gyro[start]  # stuck reading for 0.6 s
        sat[start:start + 60] = True
    bad = dataclasses.replace(s, gyro=gyro, gyro_saturated=np.zeros_like(sat))
    flagged = dataclasses.replace(s, gyro=gyro, gyro_saturated=sat)
    q0 = initial_orientation(s)
    e_bad = np.mean(tilt_error_deg(smooth(bad, q0).quat, m.truth))
    e_flag = np.mean(tilt_error_deg(smooth(flagged, q0).quat, m.truth))
    assert e_flag < 0.5 * e_bad, (e_flag, e_bad)


def test_step_api_and_validation() -> None:
    m = make_motion(duration=5.0, rate_hz=100.0, seed=1)
    sm = Smoother(m.samples, initial_orientation(m.samples))
    c0 = sm.cost_history[-1]
    c1 = sm.step()
    assert c1 <= c0 and sm.iterations == 1
    assert sm.trajectory.shape == (len(m.samples), 4)
    with pytest.raises(DataError):
        SmootherParams(gyro_noise=-1.0).validate()
    with pytest.raises(DataError):
        SmootherParams(gyro_timing="later").validate()
    one = dataclasses.replace(m.samples, ts=m.samples.ts[:1], gyro=m.samples.gyro[:1],
                              acc=m.samples.acc[:1], gyro_saturated=None)
    with pytest.raises(DataError):
        Smoother(one, quat.identity())


def test_one_setting_carries_across_rates() -> None:
    """The same defaults work at 100 Hz and 286 Hz (weights are noise densities)."""
    for rate in (100.0, 285.714):
        m = make_motion(duration=12.0, rate_hz=rate, seed=9, gyro_noise=0.01 * np.sqrt(rate / 100),
                        acc_noise=0.01, amplitude=1.5)
        res = smooth(m.samples, initial_orientation(m.samples), gyro_delay=0.0)
        assert np.mean(tilt_error_deg(res.quat, m.truth)) < 0.3, rate


# ------------------------------------------------------------------------------ shared data
# The targets of issue 5, evaluated exactly as `imu-panorama compare` does (per-estimate clock
# alignment on the course sets, BROAD's official inclination RMSE). All 11 BROAD trials are run
# by benchmarks/bench_compare.py; here a subset of three (fast rotation, fast translation,
# tapping) keeps the test time moderate.

BROAD_SUBSET = ("06_undisturbed_fast_rotation_A", "15_undisturbed_fast_translation_A",
                "24_disturbed_tapping_A")


def _comparators() -> list[str]:
    from core.baselines import BASELINES

    return [n for n, b in BASELINES.items() if b.available()]


@pytest.mark.slow
@pytest.mark.shared_data
def test_targets_on_ece276a(ece276a_dir) -> None:
    from app.cli.compare import _clock_offset, _load_sets, vicon_metrics
    from core.baselines import run_baseline

    sets = _load_sets(ece276a_dir, None, [str(i) for i in range(1, 7)])
    assert len(sets) == 6
    scores: dict[str, list[tuple[float, float]]] = {}
    for ls in sets:
        q0 = initial_orientation(ls.samples)
        estimates = {"smoother": smooth(ls.samples, q0).quat}
        for name in _comparators():
            estimates[name] = run_baseline(name, ls.samples, q0)
        for name, q in estimates.items():
            off = _clock_offset(ls.samples.ts, q, ls.vicon, "auto")
            m = vicon_metrics(ls.samples.ts, q, ls.vicon, off)
            scores.setdefault(name, []).append((m["roll_mae"], m["pitch_mae"]))
    mean = {k: np.mean(v, axis=0) for k, v in scores.items()}
    roll, pitch = mean["smoother"]
    assert roll <= 0.5 and pitch <= 0.5, mean["smoother"]
    for name, (r, p) in mean.items():
        if name != "smoother":
            assert roll < r and pitch < p, (name, r, p, roll, pitch)


@pytest.mark.slow
@pytest.mark.shared_data
def test_targets_on_broad_subset(broad_dir) -> None:
    from core.baselines import run_baseline
    from core.evaluation import broad_errors
    from core.io import load_broad

    ours, theirs = [], []
    for name in BROAD_SUBSET:
        path = broad_dir / f"{name}.mat"
        if not path.exists():
            pytest.skip(f"{path} not in the shared BROAD subset")
        trial = load_broad(path)
        q0 = initial_orientation(trial.samples)
        q = smooth(trial.samples, q0).quat
        ours.append(broad_errors(q, trial.ref_quat, trial.movement)["inclination_rmse_deg"])
        if "vqf_offline" in _comparators():
            qv = run_baseline("vqf_offline", trial.samples, q0)
            theirs.append(broad_errors(qv, trial.ref_quat,
                                       trial.movement)["inclination_rmse_deg"])
    assert np.mean(ours) < 0.6, ours
    if theirs:
        assert np.mean(ours) < np.mean(theirs), (ours, theirs)


@pytest.mark.parametrize("priors", [False, True])
def test_compiled_assembly_matches_numpy_assembly(priors: bool) -> None:
    """The numba pass (core.smoother_jit) builds the same band, gradient and cost as the numpy
    path, and its fused banded Cholesky solve matches the dense solve."""
    jit = pytest.importorskip("core.smoother_jit")
    if not jit.AVAILABLE:
        pytest.skip("numba is not installed")
    pb, st, p = _small_problem(T=7, priors=priors)
    p = dataclasses.replace(p, huber_k=1.0)
    ne = _normal_equations(pb, st, p)
    T = st.quat.shape[0]
    band, g = np.empty((T * BLOCK, KD + 1)), np.empty((T, BLOCK))
    gauge = np.outer(pb.yaw_axis0, pb.yaw_axis0) / p.yaw_prior_std**2 if pb.use_gauge \
        else np.zeros((3, 3))
    args = (pb.tau, pb.gyro, pb.acc, pb.w_motion, pb.w_vel, pb.w_vprior, pb.w_bg_walk,
            p.huber_k, 1.0 / p.gyro_bias_std**2)
    c_asm, info = jit.assemble(st.quat, st.velocity, st.gyro_bias, *args, gauge, band, g,
                               np.empty(T * BLOCK), False)
    c = jit.cost(st.quat, st.velocity, st.gyro_bias, *args)
    assert info == 0 and c_asm == c  # the assembly's cost is the cost pass's, to the bit
    if priors:
        idx, Hp, gp, cp = jit.prior_terms(pb, st.quat)
        jit.add_priors(band, g, idx, Hp, gp)
        c += cp
    sc = np.abs(ne.band).max()
    np.testing.assert_allclose(band.T, ne.band, rtol=0, atol=1e-14 * sc)
    np.testing.assert_allclose(jit.to_state_order(g), ne.grad, rtol=0,
                               atol=1e-14 * np.abs(ne.grad).max())
    assert c == pytest.approx(_cost(pb, st, p), rel=1e-13)
    x = -g.reshape(-1).copy()
    assert jit.cholesky_solve(band, x) == 0
    # backward error (H of this random state is very ill-conditioned: compare residuals)
    H, xs = ne.dense(), jit.to_state_order(x.reshape(T, BLOCK)).reshape(-1)
    resid = H @ xs + ne.grad.reshape(-1)
    assert np.abs(resid).max() < 1e-12 * np.abs(H).max() * np.abs(xs).max()
    if not priors:  # the factorisation fused into the assembly: the same step to the bit
        band2, y = np.empty_like(band), np.empty(T * BLOCK)
        _, info = jit.assemble(st.quat, st.velocity, st.gyro_bias, *args, gauge, band2,
                               np.empty((T, BLOCK)), y, True)
        jit.back_substitute(band2, y)
        assert info == 0
        np.testing.assert_array_equal(y, x)
        np.testing.assert_array_equal(band2, band)


@pytest.mark.parametrize("priors", [False, True])
def test_numpy_fallback_gives_the_same_trajectory(priors: bool) -> None:
    """The numba pass (with the factorisation fused into the assembly, or, with priors, the
    separate solve) and the numpy path (the fallback without numba) agree."""
    m = make_motion(duration=5.0, rate_hz=100.0, seed=4, gyro_noise=0.01,
                    gyro_bias=(0.01, 0.0, 0.0))
    q0 = initial_orientation(m.samples)
    pr = None
    if priors:
        index = np.array([50, 250, 450])
        pr = OrientationPriors(index, m.truth[index], np.array([0.01, 0.02, 0.05]))
    fast = Smoother(m.samples, q0, use_jit=True, priors=pr)
    if not fast.use_jit:
        pytest.skip("numba is not installed")
    slow = Smoother(m.samples, q0, use_jit=False, priors=pr)
    a, b = fast.run(), slow.run()
    assert a.iterations == b.iterations >= 2
    assert np.max(quat.angle_between(a.quat, b.quat)) < 1e-6
    assert a.cost_history[-1] == pytest.approx(b.cost_history[-1], rel=1e-9)
