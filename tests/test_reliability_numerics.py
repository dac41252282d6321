"""Numerical safety of projected gradient descent (issue 6), complementing the optimizer's and
quaternion module's own tests (``tests/test_quaternion.py`` covers log/exp values and
gradients at the identity and 180 degrees on single quaternions):

- a learning rate that diverges (cost blow-up, and overflow to NaN) stops the run, says so in
  ``status`` and keeps the best finite estimate, whose cost is the last record; the run can
  go on at a good rate afterwards; the same through ``core.estimators.estimate``;
- the iterates stay unit norm to 1e-6 after many iterations and learning-rate changes;
- the whole cost's gradient (both the analytic and the autodiff path) is finite where the
  relative rotations are the identity (a rig at rest) or exactly 180 degrees.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

pytest.importorskip("core.optimizer")

from core import quaternion as Q  # noqa: E402
from core.calibration import calibrate  # noqa: E402
from core.cost import SeedCost, pack, prepare_inputs  # noqa: E402
from core.data import ImuSamples  # noqa: E402
from core.initial import initial_orientation  # noqa: E402
from core.optimizer import PGDConfig, PGDOptimizer  # noqa: E402
from core.synthetic import make_rig  # noqa: E402


@pytest.fixture(scope="module")
def rig_samples() -> tuple[ImuSamples, np.ndarray]:
    rig = make_rig(seed=5, duration_s=10.0, with_camera=False)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    return samples, initial_orientation(samples)


def _norm_error(q: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.norm(q, axis=1) - 1.0)))


def _consistent(opt: PGDOptimizer) -> tuple[np.ndarray, list]:
    """The snapshot's trajectory, after checking records are 0..k in order and finite."""
    traj, hist = opt.snapshot()
    its = [r.iteration for r in hist]
    assert its == list(range(len(hist))), "cost history not one record per iteration"
    assert all(np.isfinite(r.total) for r in hist)
    assert np.all(np.isfinite(traj))
    return traj, list(hist)


@pytest.mark.parametrize("bad_lr", [30.0, 1e30])  # blow-up / overflow to NaN
def test_divergent_learning_rate_stops_and_keeps_the_best_estimate(rig_samples, bad_lr):
    samples, q0 = rig_samples
    opt = PGDOptimizer(samples, q0, PGDConfig(learning_rate=0.02, chunk=10))
    opt.run(20)
    assert not opt.diverged
    good_traj, good_hist = _consistent(opt)
    opt.set_learning_rate(bad_lr)
    opt.run(200)
    assert opt.diverged and "diverged" in opt.status and "learning rate" in opt.status
    traj, hist = _consistent(opt)
    assert hist[-1].iteration < 220, "the run did not stop at the divergence"
    assert _norm_error(traj) < 1e-6
    # the kept estimate is the best one seen, and its cost is the last record
    assert hist[-1].total == pytest.approx(min(r.total for r in hist))
    assert hist[-1].total <= good_hist[-1].total + 1e-6 * abs(good_hist[-1].total)
    cost64 = SeedCost().evaluate(traj, samples)["total"]
    assert cost64 == pytest.approx(hist[-1].total, rel=2e-3)
    # and the run can continue at a good rate, from that estimate
    opt.set_learning_rate(0.02)
    opt.run(20)
    assert not opt.diverged
    _, after = _consistent(opt)
    assert after[-1].total <= hist[-1].total
    assert after[-1].iteration == hist[-1].iteration + 20


def test_estimate_with_a_divergent_learning_rate_reports_and_returns_finite(rig_samples):
    from core.estimators import estimate

    samples, q0 = rig_samples
    res = estimate(samples, "pgd", q0=q0, iters=100, learning_rate=1e3)
    assert res.info.get("diverged") is True
    assert np.all(np.isfinite(res.quat)) and _norm_error(res.quat) < 1e-6
    assert res.iterations < 100
    assert np.all(np.isfinite(res.cost_history))
    assert res.final_cost == pytest.approx(float(np.min(res.cost_history)))


def test_unit_norm_after_many_iterations_and_rate_changes(rig_samples):
    samples, q0 = rig_samples
    opt = PGDOptimizer(samples, q0, PGDConfig(learning_rate=0.02, chunk=50))
    worst = 0.0
    for lr in (0.02, 0.05, 1e-5, 0.1, 0.03, 0.2, 0.01, 0.02):  # 0.2 may diverge: restored
        opt.set_learning_rate(lr)
        opt.run(250)
        traj, _ = _consistent(opt)
        worst = max(worst, _norm_error(traj))
    opt.set_learning_rate(0.02)
    while opt.iteration < 1500:
        opt.run(250)
        worst = max(worst, _norm_error(_consistent(opt)[0]))
    assert opt.iteration >= 1500
    assert worst < 1e-6, f"max | |q| - 1 | = {worst:.2e}"


def _static_inputs(n: int, traj: np.ndarray, acc: np.ndarray | None = None):
    ts = np.arange(n) * 0.01
    acc = np.tile([0.0, 0.0, 1.0], (n, 1)) if acc is None else acc
    samples = ImuSamples("static", ts, np.zeros((n, 3)), acc)
    return samples, prepare_inputs(samples, traj[0])


def _half_turns(n: int) -> np.ndarray:
    """q_t alternating identity and 180 degrees about a general axis (relative rotation of
    exactly pi between neighbours: w = 0 in every motion residual's log)."""
    half = np.array([0.0, 0.0, 0.6, 0.8])
    return np.array([[1.0, 0.0, 0.0, 0.0] if t % 2 == 0 else half for t in range(n)])


CASES = ("identity", "full-turn sign", "half-turn", "upside down")


def _case(case: str, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    if case == "identity":  # rig at rest: every relative rotation is exactly the identity
        return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), None
    if case == "full-turn sign":  # q and -q: the same rotation, log at w = -1
        return np.array([[1.0, 0, 0, 0] if t % 2 == 0 else [-1.0, 0, 0, 0]
                         for t in range(n)]), None
    if case == "half-turn":
        return _half_turns(n), None
    # accelerometer exactly opposite to the predicted gravity
    return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.tile([0.0, 0.0, -1.0], (n, 1))


@pytest.mark.parametrize("gradient", ["analytic", "autodiff"])
def test_cost_gradient_is_finite_at_identity_and_half_turn(gradient):
    n = 12
    fn = jax.jit(lambda Qv, inp: SeedCost().value_and_grad(Qv, inp, gradient=gradient))
    for case in CASES:  # same shapes: one compilation
        traj, acc = _case(case, n)
        _, inputs = _static_inputs(n, traj, acc)
        vals, grad = fn(pack(np.asarray(traj, dtype=np.float32)), inputs)
        vals = np.asarray(vals)
        g = np.stack([np.asarray(x) for x in grad])
        assert np.all(np.isfinite(vals)) and np.all(np.isfinite(g)), (case, vals, g)
        if case == "identity":
            assert np.allclose(vals, 0.0, atol=1e-6) and np.allclose(g, 0.0, atol=1e-5)
        if case == "half-turn":
            # each motion residual is a rotation of pi: cost (N-1) pi^2
            assert vals[0] == pytest.approx((n - 1) * np.pi**2, rel=1e-4)


def test_pgd_from_half_turns_stays_finite_and_unit():
    """PGD started from the degenerate half-turn trajectory stays finite and unit norm and
    does not increase the cost."""
    n = 40
    traj = _half_turns(n)
    samples, _ = _static_inputs(n, traj)
    opt = PGDOptimizer(samples, traj[0], PGDConfig(learning_rate=0.01, chunk=10),
                       init=traj)
    opt.run(50)
    out, hist = _consistent(opt)
    assert _norm_error(out) < 1e-6
    assert hist[-1].total <= hist[0].total
    np.testing.assert_allclose(Q.angle_between(out[0], traj[0]), 0.0, atol=1e-6)  # q0 fixed
