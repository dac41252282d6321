"""Property tests for core.quaternion (Hamilton, wxyz, body -> world), numpy and JAX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from core import quaternion as quat

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
vec4 = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
vec3 = arrays(np.float64, 3, elements=finite)
batch4 = arrays(np.float64, (5, 4), elements=finite).filter(
    lambda q: np.all(np.linalg.norm(q, axis=1) > 1e-3))


def unit(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def same_rotation(p: np.ndarray, q: np.ndarray, atol: float = 1e-9) -> bool:
    """p == +-q (a rotation has two unit quaternions)."""
    return bool(np.all(np.abs(np.abs(np.sum(p * q, axis=-1)) - 1.0) < atol))


@settings(deadline=None)  # a loaded 2-core CI machine can take > 200 ms for the first example
@given(batch4)
def test_exp_log_roundtrip_any_nonzero(q: np.ndarray) -> None:
    np.testing.assert_allclose(quat.exp(quat.log(q)), q, rtol=1e-9, atol=1e-9)


@given(batch4)
def test_product_with_inverse_is_identity(q: np.ndarray) -> None:
    ident = np.broadcast_to(quat.identity(), q.shape)
    np.testing.assert_allclose(quat.multiply(q, quat.inverse(q)), ident, atol=1e-12)
    np.testing.assert_allclose(quat.multiply(quat.inverse(q), q), ident, atol=1e-12)


@given(batch4, batch4, batch4)
def test_product_is_associative_and_norm_multiplicative(p, q, r) -> None:
    np.testing.assert_allclose(quat.multiply(quat.multiply(p, q), r),
                               quat.multiply(p, quat.multiply(q, r)), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(quat.multiply(p, q), axis=-1),
                               np.linalg.norm(p, axis=-1) * np.linalg.norm(q, axis=-1), rtol=1e-12)


def test_hamilton_convention() -> None:
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_allclose(quat.multiply(i, j), k)
    np.testing.assert_allclose(quat.multiply(j, i), -k)
    # 90 deg about z maps body x to world y (body -> world, v_w = q v_b q^-1).
    qz = quat.from_rotvec(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(quat.rotate(qz, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-15)


@given(batch4, arrays(np.float64, (5, 3), elements=finite))
def test_rotate_matches_matrix_and_sandwich(q: np.ndarray, v: np.ndarray) -> None:
    q = unit(q)
    R = quat.to_matrix(q)
    np.testing.assert_allclose(quat.rotate(q, v), np.einsum("nij,nj->ni", R, v), atol=1e-9)
    v4 = np.concatenate([np.zeros((5, 1)), v], axis=1)
    sandwich = quat.multiply(quat.multiply(q, v4), quat.conjugate(q))
    np.testing.assert_allclose(sandwich[:, 1:], quat.rotate(q, v), atol=1e-9)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)


@given(batch4)
def test_from_matrix_inverts_to_matrix(q: np.ndarray) -> None:
    q = unit(q)
    back = quat.from_matrix(quat.to_matrix(q))
    assert same_rotation(back, q)
    assert np.all(back[:, 0] >= 0)


@given(vec3.filter(lambda v: np.linalg.norm(v) < np.pi - 1e-3))
def test_rotvec_roundtrip(phi: np.ndarray) -> None:
    q = quat.from_rotvec(phi)
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(quat.to_rotvec(q), phi, atol=1e-9)
    assert quat.angle_between(q, quat.identity()) == pytest.approx(np.linalg.norm(phi), abs=1e-7)


@given(vec4, vec4, st.floats(0.0, 1.0))
def test_slerp_endpoints_and_angle_fraction(a: np.ndarray, b: np.ndarray, u: float) -> None:
    a, b = unit(a), unit(b)
    ts = np.array([0.0, 2.0])
    src = np.stack([a, b])
    out = quat.slerp(ts, src, np.array([0.0, 2.0, 2.0 * u, 3.0]))
    assert same_rotation(out[0], a) and same_rotation(out[1], b)
    total = quat.angle_between(a, b)
    # the interpolant lies on the shortest arc at fraction u of the angle
    assert quat.angle_between(a, out[2]) == pytest.approx(u * total, abs=1e-6)
    assert quat.angle_between(out[2], b) == pytest.approx((1 - u) * total, abs=1e-6)
    assert np.all(np.isnan(out[3]))  # outside the source times


@given(st.floats(-np.pi, np.pi), st.floats(-1.35, 1.35), st.floats(-np.pi, np.pi))
def test_euler_roundtrip_away_from_gimbal_lock(roll: float, pitch: float, yaw: float) -> None:
    q = quat.from_euler_zyx(np.array([roll, pitch, yaw]))
    rpy = quat.to_euler_zyx(q)
    back = quat.from_euler_zyx(rpy)
    assert same_rotation(back, q, atol=1e-9)
    assert rpy[1] == pytest.approx(pitch, abs=1e-9)
    # R = Rz(yaw) Ry(pitch) Rx(roll)
    c, s = np.cos, np.sin
    Rx = np.array([[1, 0, 0], [0, c(roll), -s(roll)], [0, s(roll), c(roll)]])
    Ry = np.array([[c(pitch), 0, s(pitch)], [0, 1, 0], [-s(pitch), 0, c(pitch)]])
    Rz = np.array([[c(yaw), -s(yaw), 0], [s(yaw), c(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(quat.to_matrix(q), Rz @ Ry @ Rx, atol=1e-12)


def _all_ops(p, q, small, u, v):
    return (quat.multiply(p, q), quat.log(p), quat.normalize(p), quat.inverse(p),
            quat.conjugate(p), quat.exp(small), quat.rotate(u, v), quat.to_matrix(u))


_all_ops_jax = jax.jit(_all_ops)  # one compilation for every example


@settings(max_examples=40, deadline=None)
@given(batch4, batch4)
def test_numpy_and_jax_agree(p: np.ndarray, q: np.ndarray) -> None:
    p32, q32 = p.astype(np.float32).astype(np.float64), q.astype(np.float32).astype(np.float64)
    args = (p32, q32, 0.1 * q32, unit(p32), q32[:, 1:])  # exp grows like e^w: keep it small
    ref = _all_ops(*args)
    got = _all_ops_jax(*(jnp.asarray(a, jnp.float32) for a in args))
    # log near -1 (a full turn): the axis is arbitrary there (float32 flushes denormals), so
    # compare those rows through exp(log p) = p instead
    full_turn = (p32[:, 0] < 0) & (np.linalg.norm(p32[:, 1:], axis=1) < 1e-3 * np.abs(p32[:, 0]))
    for i, (r, g) in enumerate(zip(ref, got, strict=True)):
        assert isinstance(g, jax.Array)
        g = np.asarray(g)
        if i == 1:
            np.testing.assert_allclose(quat.exp(g.astype(np.float64)), p32, rtol=1e-4, atol=1e-4)
            g, r = g[~full_turn], r[~full_turn]
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=2e-5 * max(1, np.abs(r).max(initial=0)))
    assert isinstance(quat.multiply(p, q), np.ndarray)


def test_multiply_wxyz_matches_multiply() -> None:
    rng = np.random.default_rng(1)
    p, q = rng.normal(size=(7, 4)), rng.normal(size=(7, 4))
    comps = quat.multiply_wxyz(tuple(p.T), tuple(q.T))
    np.testing.assert_allclose(np.stack(comps, axis=-1), quat.multiply(p, q))


@jax.jit
def _singular_checks(qj):
    lg = quat.log(qj)
    return (lg, quat.exp(lg), jax.jacobian(quat.log)(qj), jax.jacobian(quat.exp)(lg),
            jax.jacobian(quat.exp)(jnp.zeros(4, qj.dtype)),
            jax.grad(lambda x: jnp.sum(quat.to_rotvec(x) ** 2))(qj))


@pytest.mark.parametrize("q", [
    [1.0, 0.0, 0.0, 0.0],  # identity: |v| = 0
    [0.0, 1.0, 0.0, 0.0],  # 180 deg about x: w = 0
    [0.0, 0.0, 0.6, 0.8],  # 180 deg, general axis
    [-1.0, 0.0, 0.0, 0.0],  # 360 deg
])
def test_log_exp_values_and_gradients_finite_at_singular_points(q: list[float]) -> None:
    qj = jnp.asarray(q, jnp.float32)
    lg, back, g_log, g_exp, g_exp0, g_norm = _singular_checks(qj)
    assert np.all(np.isfinite(np.asarray(lg)))
    # exp(log q) = q even there
    np.testing.assert_allclose(np.asarray(back), q, atol=1e-6)
    for g in (g_log, g_exp, g_exp0, g_norm):
        assert np.all(np.isfinite(np.asarray(g)))
    # at the identity d exp / d v = I (first order: exp(0, v) = (1, v))
    np.testing.assert_allclose(np.asarray(g_exp0)[1:, 1:], np.eye(3), atol=1e-6)


def test_log_gradient_matches_finite_differences_near_identity_and_half_turn() -> None:
    h = 1e-6
    with jax.enable_x64(True):
        jac = jax.jit(jax.jacobian(quat.log))
        for q in ([1.0, 1e-7, -2e-7, 3e-8], [1e-6, 0.6, 0.0, 0.8], [0.9, 0.3, -0.2, 0.1]):
            q = unit(np.asarray(q))
            J = np.asarray(jac(jnp.asarray(q, jnp.float64)))
            for k in range(4):  # central differences in numpy float64
                e = np.zeros(4)
                e[k] = h
                fd = (quat.log(q + e) - quat.log(q - e)) / (2 * h)
                np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-5)
