"""Tests of core.so3: skew matrices and the SO(3) Jacobians against numerical derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from core import quaternion as quat
from core.so3 import (
    exp_inv_and_right_jacobian,
    exp_matrix,
    hat,
    jacobians_inv,
    left_jacobian_inv,
    right_jacobian,
    right_jacobian_inv,
)


def _exp(phi: np.ndarray) -> np.ndarray:
    return quat.from_rotvec(phi)


def _log(q: np.ndarray) -> np.ndarray:
    return quat.to_rotvec(q)


def _numeric(f, h: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian (3, 3) of a map R^3 -> R^3 at 0."""
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        cols.append((f(e) - f(-e)) / (2 * h))
    return np.stack(cols, axis=1)


# rotation vectors: generic, large (~170 deg), tiny (series branch) and zero
PHIS = [np.array([0.3, -0.5, 0.8]), np.array([2.0, 1.5, -1.2]), np.array([1e-5, -2e-5, 3e-5]),
        np.zeros(3)]


def test_hat_is_the_cross_product() -> None:
    rng = np.random.default_rng(0)
    v, u = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", hat(v), u), np.cross(v, u), atol=1e-15)
    np.testing.assert_allclose(hat(v), -np.swapaxes(hat(v), 1, 2))


@pytest.mark.parametrize("phi", PHIS)
def test_right_jacobian_matches_numerical(phi: np.ndarray) -> None:
    # Exp(phi + d) = Exp(phi) Exp(Jr(phi) d): d -> Log(Exp(phi)^-1 Exp(phi + d))
    q = _exp(phi)
    num = _numeric(lambda d: _log(quat.multiply(quat.conjugate(q), _exp(phi + d))))
    np.testing.assert_allclose(right_jacobian(phi), num, atol=1e-8)


@pytest.mark.parametrize("phi", PHIS)
def test_inverse_jacobians_match_numerical(phi: np.ndarray) -> None:
    q = _exp(phi)
    num_r = _numeric(lambda d: _log(quat.multiply(q, _exp(d))) - phi)
    num_l = _numeric(lambda d: _log(quat.multiply(_exp(d), q)) - phi)
    np.testing.assert_allclose(right_jacobian_inv(phi), num_r, atol=1e-8)
    np.testing.assert_allclose(left_jacobian_inv(phi), num_l, atol=1e-8)
    np.testing.assert_allclose(right_jacobian_inv(phi) @ right_jacobian(phi), np.eye(3),
                               atol=1e-12)


def test_batched_shapes_and_series_branch_continuity() -> None:
    rng = np.random.default_rng(1)
    phi = rng.normal(size=(2, 4, 3))
    for f in (right_jacobian, right_jacobian_inv, left_jacobian_inv):
        J = f(phi)
        assert J.shape == (2, 4, 3, 3)
        np.testing.assert_allclose(J[1, 2], f(phi[1, 2]), atol=1e-15)
        # just below / above the series threshold |phi|^2 = 1e-8 the two branches agree
        a, b = np.array([0.99e-4, 0.0, 0.0]), np.array([1.01e-4, 0.0, 0.0])
        np.testing.assert_allclose(f(a), f(b), atol=1e-5)
        np.testing.assert_allclose(f(a)[1, 2] / a[0], f(b)[1, 2] / b[0], rtol=1e-6)


@pytest.mark.parametrize("phi", PHIS)
def test_exp_matrix_and_the_fused_helpers(phi: np.ndarray) -> None:
    np.testing.assert_allclose(exp_matrix(phi), quat.to_matrix(_exp(phi)), atol=1e-14)
    e_inv, jr = exp_inv_and_right_jacobian(phi[None])
    np.testing.assert_allclose(e_inv[0], quat.to_matrix(_exp(phi)).T, atol=1e-14)
    np.testing.assert_allclose(jr[0], right_jacobian(phi), atol=1e-15)
    jr_inv, jl_inv = jacobians_inv(phi[None])
    np.testing.assert_allclose(jr_inv[0], right_jacobian_inv(phi), atol=1e-15)
    np.testing.assert_allclose(jl_inv[0], left_jacobian_inv(phi), atol=1e-15)
    np.testing.assert_allclose(jl_inv[0], right_jacobian_inv(phi) @ exp_matrix(phi).T,
                               atol=1e-12)
