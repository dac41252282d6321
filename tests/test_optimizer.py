"""Tests of the step-wise PGD optimizer (core.optimizer) on data the test makes itself, plus a
check on the shared course sets when present."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from core import quaternion as quat
from core.data import ImuSamples
from core.integration import integrate
from core.optimizer import CostRecord, PGDConfig, PGDOptimizer


def noisy_rig(n: int = 1500, seed: int = 0) -> tuple[ImuSamples, np.ndarray]:
    """A smooth known rotation measured by a biased, noisy IMU (jittering 6-14 ms steps).

    gyro = body rate carrying q_t to q_{t+1} + bias (0.03, -0.02, 0.025) rad/s + white noise;
    acc = R_t^T e_z + 0.02 g noise. Plain integration drifts in roll/pitch; the gravity term
    pulls it back.
    """
    rng = np.random.default_rng(seed)
    ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.006, 0.014, n - 1))])
    rpy = np.stack([0.5 * np.sin(0.8 * ts), 0.35 * np.sin(0.5 * ts + 1.0),
                    0.6 * ts + 0.3 * np.sin(ts)], axis=1)
    q = quat.from_euler_zyx(rpy)
    gyro = np.zeros((n, 3))
    gyro[:-1] = quat.to_rotvec(quat.multiply(quat.conjugate(q[:-1]), q[1:])) / np.diff(ts)[:, None]
    gyro[-1] = gyro[-2]
    gyro += np.array([0.03, -0.02, 0.025]) + 0.01 * rng.normal(size=(n, 3))
    acc = quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, 1.0])) + 0.02 * rng.normal(size=(n, 3))
    return ImuSamples("noisy-rig", ts, gyro, acc), q


def roll_pitch_mae_deg(est: np.ndarray, truth: np.ndarray) -> float:
    d = quat.to_euler_zyx(est)[:, :2] - quat.to_euler_zyx(truth)[:, :2]
    d = (d + np.pi) % (2 * np.pi) - np.pi
    return float(np.degrees(np.mean(np.abs(d))))


@pytest.fixture(scope="module")
def rig() -> tuple[ImuSamples, np.ndarray]:
    return noisy_rig()


def test_pgd_lowers_cost_and_tilt_error(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.02, iterations=150))
    opt.run()
    hist = opt.cost_history
    assert [r.iteration for r in hist] == list(range(151))
    assert hist[-1].total < 0.5 * hist[0].total
    assert set(hist[0].terms) == {"motion", "gravity"}
    assert hist[0].terms["motion"] < 1e-6  # integration satisfies the motion model
    assert hist[-1].terms["motion"] > 0 and hist[-1].terms["gravity"] < hist[0].terms["gravity"]
    for r in hist:
        assert r.total == pytest.approx(sum(r.terms.values()), rel=1e-9)
    est = opt.trajectory
    base = integrate(samples, truth[0])
    err_pgd, err_int = roll_pitch_mae_deg(est, truth), roll_pitch_mae_deg(base, truth)
    assert err_pgd < 0.5 * err_int
    assert err_pgd < 2.0
    np.testing.assert_allclose(est[0], truth[0] / np.linalg.norm(truth[0]), atol=1e-7)  # q_0 fixed
    assert opt.compile_seconds > 0 and opt.optimize_seconds > 0
    assert opt.trace_count == 1
    # the recorded final cost is the cost of the returned trajectory (float64 re-evaluation)
    assert opt.cost.evaluate(est, samples)["total"] == pytest.approx(hist[-1].total, rel=1e-3)


def test_compiled_chunk_is_shared_between_optimizers(rig) -> None:
    samples, truth = rig
    a = PGDOptimizer(samples, truth[0], PGDConfig(motion_weight=1.0))
    a.compile()
    b = PGDOptimizer(samples, truth[0], PGDConfig(motion_weight=3.0))  # weights are traced
    b.run(3)
    assert a.trace_count == b.trace_count == 1
    assert b.cost_history[0].terms["gravity"] == pytest.approx(a.cost_history[0].terms["gravity"])
    c = PGDOptimizer(samples, truth[0], PGDConfig(motion_weight=0.0))
    c.run(3)  # motion weight 0: PGD just fits gravity, the motion term's value is 0 x ...
    assert c.cost_history[-1].terms["motion"] == 0.0
    assert b.cost_history[-1].terms["motion"] > 0.0


def test_analytic_and_autodiff_paths_agree(rig) -> None:
    samples, truth = rig
    out = {}
    for grad in ("analytic", "autodiff"):
        opt = PGDOptimizer(samples, truth[0], PGDConfig(iterations=20, gradient=grad))
        opt.run()
        out[grad] = (opt.trajectory, opt.cost_history[-1].total)
    assert np.abs(out["analytic"][0] - out["autodiff"][0]).max() < 1e-4
    assert out["analytic"][1] == pytest.approx(out["autodiff"][1], rel=1e-4)


def test_set_learning_rate_mid_run_without_recompiling(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.01, chunk=10))
    opt.run(10)
    assert opt.trace_count == 1
    opt.set_learning_rate(0.025)
    assert opt.learning_rate == 0.025
    opt.run(7)  # not a multiple of the chunk
    assert opt.trace_count == 1  # traced once, compiled once
    hist = opt.cost_history
    assert opt.iteration == 17 and hist[-1].iteration == 17
    assert [r.learning_rate for r in hist[1:11]] == [0.01] * 10
    assert [r.learning_rate for r in hist[11:]] == [0.025] * 7
    # the new step size is really used: one more step at 0.025 differs from one at 0.01
    a = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.01))
    b = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.01))
    a.run(1)
    b.set_learning_rate(0.025)
    b.run(1)
    assert np.abs(a.trajectory - b.trajectory).max() > 1e-5
    with pytest.raises(ValueError):
        opt.set_learning_rate(-1.0)


def test_divergence_is_detected_and_best_estimate_kept(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.02))
    opt.run(8)
    good = opt.trajectory
    good_cost = opt.cost_history[-1].total
    opt.set_learning_rate(50.0)
    opt.run(40)
    assert opt.diverged
    assert "diverged" in opt.status and "learning rate" in opt.status
    est = opt.trajectory
    assert np.all(np.isfinite(est))
    assert np.abs(np.linalg.norm(est, axis=1) - 1).max() < 1e-6
    hist = opt.cost_history
    assert [r.iteration for r in hist] == list(range(len(hist)))
    assert np.isfinite(hist[-1].total) and hist[-1].total <= good_cost * (1 + 1e-6)
    assert hist[-1].total == min(r.total for r in hist)
    # the kept estimate is the one whose cost is recorded last
    assert opt.cost.evaluate(est, samples)["total"] == pytest.approx(hist[-1].total, rel=1e-3)
    assert np.abs(est - good).max() < 0.2  # not something wild
    # continuing at a sane step size works again
    opt.set_learning_rate(0.02)
    opt.run(5)
    assert not opt.diverged and opt.cost_history[-1].total <= hist[-1].total * (1 + 1e-6)


def test_nan_cost_counts_as_divergence(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=1e30))
    opt.run(20)
    assert opt.diverged
    assert np.all(np.isfinite(opt.trajectory))
    assert opt.iteration == 0 or opt.cost_history[-1].total <= opt.cost_history[0].total


def test_unit_norm_after_many_iterations(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.03))
    opt.run(3000)
    q = opt.trajectory  # returned as stored (not renormalised on the way out)
    assert opt.iteration == 3000
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-6


def test_tol_stops_early(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.02, tol=1e-3,
                                                    iterations=1000, chunk=10))
    opt.run()
    assert opt.converged and "converged" in opt.status
    assert opt.iteration < 1000
    totals = [r.total for r in opt.cost_history]
    rel = (np.array(totals[:-1]) - totals[1:]) / np.array(totals[:-1])
    assert np.any((rel >= 0) & (rel < 1e-3))
    # tol = 0 runs everything
    full = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.02, iterations=60))
    full.run()
    assert full.iteration == 60 and not full.converged


def test_stop_from_another_thread_and_consistent_reads(rig) -> None:
    samples, truth = rig
    opt = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.01))
    opt.compile()
    worker = threading.Thread(target=opt.run, args=(10**7,))
    worker.start()
    seen: list[int] = []
    deadline = time.monotonic() + 20
    while len(seen) < 20 and time.monotonic() < deadline:
        q, records = opt.snapshot()
        its = [r.iteration for r in records]
        assert its == list(range(len(its)))  # monotone, no gaps, no duplicates
        assert np.all(np.isfinite(q)) and np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-6
        assert isinstance(records[-1], CostRecord)
        seen.append(its[-1])
        time.sleep(0.01)
    opt.stop()
    worker.join(timeout=20)
    assert not worker.is_alive()
    assert 0 < opt.iteration < 10**7
    assert "stopped" in opt.status
    assert seen == sorted(seen)
    q, records = opt.snapshot()
    assert opt.cost.evaluate(q, samples)["total"] == pytest.approx(records[-1].total, rel=1e-3)


def test_progress_callback_and_init(rig) -> None:
    samples, truth = rig
    calls: list[tuple[int, float]] = []
    init = integrate(samples, truth[0])
    init[5:] = truth[5:]  # a better start than integration
    opt = PGDOptimizer(samples, truth[0], PGDConfig(iterations=25, chunk=10), init=init,
                       progress=lambda i, c: calls.append((i, c)))
    assert opt.cost_history == ()  # nothing before compiling
    opt.run()
    assert [i for i, _ in calls] == [10, 20, 25]
    assert calls[-1][1] == opt.cost_history[-1].total
    plain = PGDOptimizer(samples, truth[0], PGDConfig(iterations=0))
    plain.run()
    assert opt.cost_history[0].total < plain.cost_history[0].total  # init was used
    np.testing.assert_allclose(plain.trajectory, integrate(samples, truth[0]), atol=1e-6)


def test_config_validation() -> None:
    for bad in ({"learning_rate": 0.0}, {"learning_rate": float("nan")}, {"chunk": 0},
                {"tol": -1.0}, {"gradient": "numeric"}, {"divergence_factor": 1.0},
                {"iterations": -1}):
        with pytest.raises(ValueError):
            PGDConfig(**bad)


@pytest.mark.slow
@pytest.mark.shared_data
def test_real_set_seed_figures(ece276a_dir) -> None:
    """Seed figures on set 1: converges at alpha 0.02; diverges at 0.1; tilt error small."""
    from core.calibration import calibrate, default_calibration
    from core.evaluation import evaluate_vicon
    from core.initial import initial_orientation
    from core.io import load_imu, load_vicon

    samples, _ = calibrate(load_imu(ece276a_dir / "imu" / "imuRaw1.p"), default_calibration())
    vicon = load_vicon(ece276a_dir / "vicon" / "viconRot1.p")
    q0 = initial_orientation(samples)
    opt = PGDOptimizer(samples, q0, PGDConfig(learning_rate=0.02, iterations=150, tol=1e-4))
    opt.run()
    assert opt.converged and opt.iteration <= 150
    m = evaluate_vicon(samples.ts, opt.trajectory, vicon)
    base = evaluate_vicon(samples.ts, integrate(samples, q0), vicon)
    assert m.mae_deg["roll"] < 2.0 and m.mae_deg["pitch"] < 2.0
    assert m.mae_deg["roll"] < base.mae_deg["roll"] and m.mae_deg["pitch"] < base.mae_deg["pitch"]
    fast = PGDOptimizer(samples, q0, PGDConfig(learning_rate=0.1, iterations=100))
    fast.run()
    assert fast.diverged


@pytest.mark.parametrize("n", [1, 2, 3, 64, 65, 1001])
def test_integration_matches_sequential_loop(n: int) -> None:
    """The blocked prefix product equals q_{t+1} = q_t o exp([0, tau_t w_t / 2]) step by step."""
    rng = np.random.default_rng(n)
    ts = np.concatenate([[5.0], 5.0 + np.cumsum(rng.uniform(0.006, 0.014, n - 1))])
    gyro = rng.normal(scale=2.0, size=(n, 3))
    q0 = quat.normalize(rng.normal(size=4))
    ref = np.empty((n, 4))
    ref[0] = q0
    for t in range(n - 1):
        ref[t + 1] = quat.multiply(ref[t], quat.from_rotvec((ts[t + 1] - ts[t]) * gyro[t]))
    got = integrate(ImuSamples("seq", ts, gyro, np.zeros((n, 3))), q0)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    # the last gyro sample starts no interval: changing it changes nothing
    gyro2 = gyro.copy()
    gyro2[-1] += 10.0
    np.testing.assert_array_equal(integrate(ImuSamples("seq", ts, gyro2, np.zeros((n, 3))), q0),
                                  got)


def test_time_blocked_iterations_equal_unblocked(rig) -> None:
    """Long recordings are processed in time blocks (cache locality); same result."""
    samples, truth = rig
    whole = PGDOptimizer(samples, truth[0], PGDConfig(iterations=15))
    blocked = PGDOptimizer(samples, truth[0], PGDConfig(iterations=15, block=64))  # 24 blocks
    assert blocked._nb > 1 and whole._nb == 1
    whole.run()
    blocked.run()
    assert blocked.trajectory.shape == (len(samples), 4)
    np.testing.assert_allclose(blocked.trajectory, whole.trajectory, atol=2e-6)
    for a, b in zip(whole.cost_history, blocked.cost_history, strict=True):
        assert a.iteration == b.iteration
        assert b.total == pytest.approx(a.total, rel=1e-4)
        assert b.terms["motion"] == pytest.approx(a.terms["motion"], rel=1e-3, abs=1e-6)


# ------------------------------------------------------------------------- bounded history


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs Linux /proc")
def test_cost_history_stays_flat_over_a_million_records() -> None:
    from core.cost_history import CostHistory

    terms = {"motion": 1.0, "gravity": 2.0}
    hist = CostHistory(limit=256)
    rss = {}
    for i in range(1_000_000):
        hist.append(CostRecord(i, 3.0, terms, 0.02))  # a new record object each time
        if i + 1 in (10_000, 1_000_000):
            rss[i + 1] = _rss_bytes()
    # kept whole, 990,000 more records would take > 60 MB (list slots + record objects)
    assert rss[1_000_000] - rss[10_000] < 8 * 1024 * 1024
    recs = hist.records()
    its = [r.iteration for r in recs]
    assert len(recs) <= 256 and its[0] == 0 and its[-1] == 999_999
    assert its[:128] == list(range(128))  # the head verbatim
    assert all(b > a for a, b in zip(its, its[1:], strict=False))
    tail = its[128:-1]
    gaps = {b - a for a, b in zip(tail, tail[1:], strict=False)}
    assert gaps == {hist.stride} and tail[-1] > 900_000  # even spacing over the whole run
    assert hist.latest is recs[-1] and len(hist) == len(recs)


def test_cost_history_truncate_and_order() -> None:
    from core.cost_history import CostHistory

    hist = CostHistory(limit=8)
    for i in range(100):
        hist.append(CostRecord(i, float(100 - i), {}, 0.02))
    with pytest.raises(ValueError, match="increase"):
        hist.append(CostRecord(99, 0.0, {}, 0.02))
    hist.truncate(50)
    its = [r.iteration for r in hist.records()]
    assert its[0] == 0 and max(its) <= 50 and hist.latest.iteration == its[-1]
    hist.append(CostRecord(51, 1.0, {}, 0.02))
    assert hist.records()[-1].iteration == 51
    with pytest.raises(ValueError):
        CostHistory(limit=3)


def test_optimizer_history_with_a_small_limit(rig) -> None:
    samples, truth = rig
    cfg = PGDConfig(learning_rate=0.02, history_limit=16, chunk=7)
    opt = PGDOptimizer(samples, truth[0], cfg)
    opt.run(120)
    hist = opt.cost_history
    its = [r.iteration for r in hist]
    assert len(hist) <= 16 and its[0] == 0 and its[-1] == 120 == opt.iteration
    assert its[:8] == list(range(8))
    assert all(b > a for a, b in zip(its, its[1:], strict=False))
    # the same records as an unbounded run, for the iterations kept
    full = PGDOptimizer(samples, truth[0], PGDConfig(learning_rate=0.02, chunk=7,
                                                     history_limit=1024))
    full.run(120)
    by_it = {r.iteration: r for r in full.cost_history}
    for r in hist:
        assert r == by_it[r.iteration]
    # divergence with a decimated history: the last record is still the kept estimate's
    opt.set_learning_rate(50.0)
    opt.run(60)
    assert opt.diverged
    hist = opt.cost_history
    its = [r.iteration for r in hist]
    assert len(hist) <= 16 and all(b > a for a, b in zip(its, its[1:], strict=False))
    assert hist[-1].iteration == opt.iteration
    est = opt.trajectory
    assert opt.cost.evaluate(est, samples)["total"] == pytest.approx(hist[-1].total, rel=1e-3)
