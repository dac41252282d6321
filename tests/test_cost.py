"""Tests of the seed cost (core.cost): zero on exact data, gradients vs autodiff and finite
differences, the closed-form arctangent, weights and the residual-term extension point."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core import quaternion as quat
from core.cost import (
    CostInputs,
    ResidualTerm,
    SeedCost,
    gravity_residuals,
    half_angle_over_norm,
    motion_increments,
    motion_residuals,
    pack,
    prepare_inputs,
)
from core.data import ImuSamples
from core.errors import DataError
from core.integration import integrate


def exact_rig(n: int = 400, seed: int = 0) -> tuple[ImuSamples, np.ndarray]:
    """Samples that a smooth known rotation explains exactly (cost zero at the truth).

    Jittering steps 6-14 ms; the gyro sample w_t is the constant body rate that carries q_t to
    q_{t+1} in tau_t (the motion model's convention); acc_t = R_t^T e_z (g, +1 g up).
    """
    rng = np.random.default_rng(seed)
    ts = 1000.0 + np.concatenate([[0.0], np.cumsum(rng.uniform(0.006, 0.014, n - 1))])
    t = ts - ts[0]
    rpy = np.stack([0.4 * np.sin(0.9 * t), 0.3 * np.sin(0.6 * t + 1.0), 0.8 * t + 0.2], axis=1)
    q = quat.from_euler_zyx(rpy)
    rel = quat.multiply(quat.conjugate(q[:-1]), q[1:])
    gyro = np.zeros((n, 3))
    gyro[:-1] = quat.to_rotvec(rel) / np.diff(ts)[:, None]
    gyro[-1] = gyro[-2]
    acc = quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, 1.0]))
    return ImuSamples("exact", ts, gyro, acc), q


def vg(cost: SeedCost, inputs: CostInputs, gradient: str = "analytic"):
    """Jitted ``(Q, weights) -> (values, gradient)`` (one compilation instead of eager ops)."""
    return jax.jit(lambda Q, w=None: cost.value_and_grad(Q, inputs, w, gradient=gradient))


def perturbed_state(q: np.ndarray, scale: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    qp = quat.multiply(q, quat.from_rotvec(scale * rng.normal(size=(q.shape[0], 3))))
    qp[0] = q[0]
    return qp


def test_cost_is_zero_for_exact_data() -> None:
    samples, q = exact_rig()
    cost = SeedCost()
    vals = cost.evaluate(q, samples)
    assert vals["motion"] < 1e-20 and vals["gravity"] < 1e-20
    # the integration of exact gyro reproduces the truth, so it is also a zero-cost point
    np.testing.assert_allclose(integrate(samples, q[0]), q, atol=1e-10)
    # ... and the float32 device path agrees (rounding only)
    inputs = prepare_inputs(samples, q[0])
    Q = jnp.asarray(pack(q), jnp.float32)
    for grad in ("analytic", "autodiff"):
        v, _ = vg(cost, inputs, grad)(Q)
        assert float(jnp.sum(v)) < 1e-6
    # a perturbed trajectory is not
    assert cost.evaluate(perturbed_state(q, 0.01), samples)["total"] > 1e-3


def test_residual_definitions() -> None:
    """Motion residual = rotation vector between prediction and estimate; gravity in g."""
    samples, q = exact_rig(50)
    d = np.concatenate([motion_increments(samples.ts, samples.gyro), [[1.0, 0, 0, 0]]])
    inputs = CostInputs(dq_pad=d.T, pair_mask=np.ones(50), acc=samples.acc.T, q0=q[0])
    qp = q.copy()
    kick = np.array([0.0, 0.02, 0.0])  # rotate q_10 by 0.02 rad about body y
    qp[10] = quat.multiply(q[10], quat.from_rotvec(kick))
    r = motion_residuals(qp, inputs)
    # pair 9 (q_9 -> q_10): residual 2 log(q_10'^-1 q_10) = -kick; pair 10 sees +kick rotated
    np.testing.assert_allclose(r[9, 1:], -kick, atol=1e-6)
    assert np.linalg.norm(r[10, 1:]) == pytest.approx(0.02, abs=1e-6)
    assert np.abs(r[:, 0]).max() < 1e-12  # scalar part zero on the unit sphere
    g = gravity_residuals(qp, inputs)
    assert g.shape == (49, 4)  # rows t = 1..N-1
    # h(q R_y) = R_y^T h(q): the residual is a_10 - R_y^T a_10
    a10 = samples.acc[10]
    expected = a10 - quat.rotate(quat.conjugate(quat.from_rotvec(kick)), a10)
    np.testing.assert_allclose(g[9, 1:], expected, atol=1e-9)
    assert np.linalg.norm(expected) > 1e-3
    assert np.abs(np.delete(g, 9, axis=0)).max() < 1e-9


def test_half_angle_over_norm_matches_atan2() -> None:
    rng = np.random.default_rng(2)
    q = rng.normal(size=(20000, 4))
    q[:50, 1:] *= 1e-9  # near +-identity
    q[50:100, 0] *= 1e-9  # near half turns
    q[100:110, 1:] = 0.0
    q = quat.normalize(q)
    w, n2 = q[:, 0], np.sum(q[:, 1:] ** 2, axis=1)
    got = np.asarray(jax.jit(half_angle_over_norm)(jnp.asarray(w, jnp.float32),
                                                   jnp.asarray(n2, jnp.float32)))
    n = np.sqrt(n2)
    ref = np.where(n > 0, np.arctan2(n, w) / np.where(n > 0, n, 1), 1 / w)
    ok = (w > 0) | (n > 1e-6)  # near -1 the ratio ~ pi/|v| is ill-conditioned in float32
    np.testing.assert_allclose(got[ok], ref[ok], rtol=3e-6)
    assert np.all(np.isfinite(got))
    # the angle itself (ratio * |v|) is accurate wherever it is defined (v != 0)
    np.testing.assert_allclose((got * n)[n > 0], np.arctan2(n, w)[n > 0], atol=2e-6)


def _states(n: int = 300):
    samples, q = exact_rig(n)
    noisy = ImuSamples("noisy", samples.ts, samples.gyro + 0.05, samples.acc + 0.02)
    return noisy, perturbed_state(q, 0.05)


def test_analytic_gradient_matches_autodiff_float32() -> None:
    samples, qp = _states()
    inputs = prepare_inputs(samples, qp[0])
    Q = jnp.asarray(pack(qp), jnp.float32)
    w = jnp.asarray([0.7, 1.9], jnp.float32)  # unequal weights exercise the weighting
    cost = SeedCost()
    va, ga = vg(cost, inputs, "analytic")(Q, w)
    vd, gd = vg(cost, inputs, "autodiff")(Q, w)
    np.testing.assert_allclose(np.asarray(va), np.asarray(vd), rtol=1e-4)
    ga, gd = np.stack(ga), np.stack(gd)
    assert ga.shape == (4, len(samples) - 1)
    scale = np.abs(gd).max()
    assert scale > 1e-2  # not a trivially zero gradient
    np.testing.assert_allclose(ga, gd, atol=1e-4 * scale)


def test_gradient_matches_finite_differences_float64() -> None:
    samples, qp = _states(120)
    cost = SeedCost.with_weights(1.3, 0.6)
    with jax.enable_x64(True):
        inputs = prepare_inputs(samples, qp[0], dtype=jnp.float64)
        Q = jnp.asarray(pack(qp), jnp.float64)
        f = jax.jit(lambda Qv: jnp.sum(cost.term_values(Qv, inputs)))
        _, g = jax.jit(lambda Qv: cost.value_and_grad(Qv, inputs, gradient="analytic"))(Q)
        g = np.stack(g)  # nodes 1..N-1
        rng = np.random.default_rng(3)
        h = 1e-6
        for _ in range(5):
            v = np.zeros((4, len(samples) + 1))
            v[:, 1:-1] = rng.normal(size=(4, len(samples) - 1))
            fd = (float(f(Q + h * v)) - float(f(Q - h * v))) / (2 * h)
            assert float(np.sum(g * v[:, 1:-1])) == pytest.approx(fd, rel=1e-6, abs=1e-8)
        # single coordinates, including the last node (only one motion pair)
        for node, comp in ((1, 0), (57, 2), (len(samples) - 1, 3)):
            v = np.zeros((4, len(samples) + 1))
            v[comp, node] = 1.0
            fd = (float(f(Q + h * v)) - float(f(Q - h * v))) / (2 * h)
            assert g[comp, node - 1] == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_weights_scale_terms_linearly() -> None:
    samples, qp = _states(100)
    inputs = prepare_inputs(samples, qp[0])
    Q = jnp.asarray(pack(qp), jnp.float32)
    cost = SeedCost()
    f = vg(cost, inputs)
    v1, g1 = f(Q, jnp.asarray([1.0, 0.0]))
    v2, g2 = f(Q, jnp.asarray([0.0, 1.0]))
    v3, g3 = f(Q, jnp.asarray([2.0, 3.0]))
    np.testing.assert_allclose(np.asarray(v3), [2 * v1[0], 3 * v2[1]], rtol=1e-5)
    assert float(v1[1]) == 0.0 and float(v2[0]) == 0.0
    np.testing.assert_allclose(np.stack(g3), 2 * np.stack(g1) + 3 * np.stack(g2), atol=1e-4)
    ev = cost.evaluate(np.asarray(qp), samples, weights=[2.0, 3.0])
    assert ev["total"] == pytest.approx(float(jnp.sum(v3)), rel=1e-4)


def test_extra_term_without_closed_form_uses_autodiff() -> None:
    """The extension point: a new term is appended, the optimizer code does not change."""
    samples, qp = _states(80)
    inputs = prepare_inputs(samples, qp[0])
    Q = jnp.asarray(pack(qp), jnp.float32)

    def smooth(q, inp):  # penalise quaternion differences (a toy regulariser)
        return q[1:] - q[:-1]

    base = SeedCost()
    extended = SeedCost(base.terms + (ResidualTerm("smooth", 0.5, smooth),))
    va, ga = vg(extended, inputs, "analytic")(Q)
    vd, gd = vg(extended, inputs, "autodiff")(Q)
    assert extended.names == ("motion", "gravity", "smooth")
    np.testing.assert_allclose(np.asarray(va), np.asarray(vd), rtol=1e-4)
    np.testing.assert_allclose(np.stack(ga), np.stack(gd), atol=1e-4 * np.abs(np.stack(gd)).max())
    vb, _ = vg(base, inputs)(Q)
    np.testing.assert_allclose(np.asarray(va[:2]), np.asarray(vb), rtol=1e-6)


def test_prepare_inputs_rejects_bad_samples() -> None:
    samples, q = exact_rig(20)
    with pytest.raises(DataError, match="strictly increasing"):
        prepare_inputs(ImuSamples("dup", samples.ts[::-1].copy(), samples.gyro, samples.acc), q[0])
    bad = samples.acc.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        prepare_inputs(ImuSamples("nan", samples.ts, samples.gyro, bad), q[0])
    with pytest.raises(DataError, match="N >= 2"):
        prepare_inputs(ImuSamples("one", samples.ts[:1], samples.gyro[:1], samples.acc[:1]), q[0])
    with pytest.raises(DataError, match="initial quaternion"):
        prepare_inputs(samples, [0.0, 0.0, 0.0, 0.0])
