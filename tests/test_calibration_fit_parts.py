"""The VICON fit's helpers (core/calibration/_fit_*.py), each tested on its own.

Tables for the closed-form parts (signed permutation, least squares), a small synthetic rig for
the parts that need a recording (windows, clock-offset refinement, set preparation).
"""

from __future__ import annotations

import numpy as np
import pytest

from core.calibration import Calibration
from core.calibration._fit_acc import acc_lsq, fit_accelerometer
from core.calibration._fit_data import best_signed_perm, prepare_set
from core.calibration._fit_gyro import (
    gyro_slopes,
    gyro_windows,
    refine_offset,
    robust_gyro_scales,
)
from core.errors import DataError
from core.synthetic import make_rig

#: Scrambled calibration of the synthetic rig: gyro body wx, wy, wz <- raw channels 5, 3, 4.
RIG_CALIB = Calibration(
    acc_channels=(2, 0, 1),
    acc_scale=(-0.0098, 0.0101, -0.0095),
    acc_bias=(505.0, -498.0, 512.0),
    gyro_channels=(5, 3, 4),
    gyro_scale=(0.0160, -0.0172, 0.0155),
    gyro_bias=(371.0, 380.0, 366.0),
)


@pytest.fixture(scope="module")
def prepared():
    rig = make_rig(3, duration_s=20.0, with_camera=False, calibration=RIG_CALIB)
    messages: list[str] = []
    p = prepare_set(rig.raw_imu, rig.vicon, Calibration(), 1.0, messages.append)
    return rig, p, messages


@pytest.mark.parametrize(
    ("perm", "signs"),
    [
        ((0, 1, 2), (1.0, 1.0, 1.0)),
        ((2, 0, 1), (-1.0, 1.0, -1.0)),
        ((1, 2, 0), (1.0, -1.0, -1.0)),
        ((2, 1, 0), (-1.0, -1.0, 1.0)),
    ],
)
def test_best_signed_perm_finds_the_cheapest_permutation_and_its_signs(perm, signs):
    cost = np.full((3, 3), 5.0)
    slope = np.full((3, 3), 7.0)
    for j in range(3):
        cost[j, perm[j]] = 0.1 * (j + 1)
        slope[j, perm[j]] = 2.0 * signs[j]
    got_perm, got_signs, table = best_signed_perm(cost, slope)
    assert got_perm == perm
    assert got_signs == signs
    assert len(table) == 6
    assert min(table.values()) == pytest.approx(0.6)


def test_best_signed_perm_breaks_ties_by_order_and_zero_slope_counts_as_plus():
    perm, signs, table = best_signed_perm(np.ones((3, 3)), np.zeros((3, 3)))
    assert perm == (0, 1, 2)
    assert signs == (1.0, 1.0, 1.0)
    assert set(table.values()) == {3.0}


def test_acc_lsq_recovers_offset_and_slope_of_every_pair():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(200, 3))
    bias = np.array([500.0, -480.0, 510.0])
    counts_per_g = np.array([102.0, -99.0, 105.0])
    a = bias + g[:, [1, 2, 0]] * counts_per_g  # channel c measures body axis (1, 2, 0)[c]
    alpha, beta, cost = acc_lsq(g, a)
    for c, j in enumerate((1, 2, 0)):
        assert alpha[j, c] == pytest.approx(bias[c])
        assert beta[j, c] == pytest.approx(counts_per_g[c])
        assert cost[j, c] == pytest.approx(0.0, abs=1e-12)
        assert cost[(j + 1) % 3, c] > 10.0


def test_fit_accelerometer_ignores_samples_with_linear_acceleration():
    rng = np.random.default_rng(1)
    g = rng.normal(size=(400, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    scales = np.array([0.0098, -0.0101, 0.0095])  # g per count, body order
    bias = np.array([505.0, -498.0, 512.0])  # counts, body order
    perm = (2, 0, 1)  # raw channel of body ax, ay, az
    a = np.empty_like(g)
    a[:, list(perm)] = g / scales + bias
    a[:40] += 30.0  # 0.3 g of linear acceleration on a tenth of the samples
    fit = fit_accelerometer(g, a, acc_max_dev_g=0.05)
    assert fit.perm == perm
    np.testing.assert_allclose(fit.scales, scales, rtol=1e-9)
    np.testing.assert_allclose(fit.bias, bias, atol=1e-6)


def test_gyro_slopes_are_per_axis_least_squares_and_need_ten_windows():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(50, 3))
    y = x[:, [1, 0, 2]] * np.array([0.016, -0.017, 0.015])
    slope, cost = gyro_slopes([(y[:20], x[:20]), (y[20:], x[20:])])
    np.testing.assert_allclose([slope[0, 1], slope[1, 0], slope[2, 2]], [0.016, -0.017, 0.015])
    assert cost[0, 1] == pytest.approx(0.0, abs=1e-20) and cost[0, 0] > 0
    with pytest.raises(DataError, match="too few"):
        gyro_slopes([(y[:9], x[:9])])


def test_robust_gyro_scales_drop_a_glitched_window():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(100, 3))
    scales = np.array([0.016, -0.017, 0.015])
    y = x * scales
    y[7] += 5.0  # a VICON marker glitch
    got = robust_gyro_scales([(y, x)], (0, 1, 2), scales * 1.1)
    np.testing.assert_allclose(got, scales, rtol=1e-12)


def test_prepare_set_finds_static_start_bias_and_offset(prepared):
    rig, p, messages = prepared
    assert abs(p.n_static - rig.static_samples) <= 0.05 * rig.static_samples
    true_bias_raw = np.empty(3)
    true_bias_raw[[c - 3 for c in RIG_CALIB.gyro_channels]] = rig.gyro_bias_counts
    np.testing.assert_allclose(p.gyro_bias, true_bias_raw, atol=0.5)
    assert abs(p.coarse_offset_s) < 0.01
    assert p.saturated.shape == (rig.raw_imu.ts.shape[0], 3)
    assert p.saturated.any(axis=1).mean() < 0.02  # an unsaturated rig: few false alarms
    assert any("static" in m for m in messages)


def test_gyro_windows_match_vicon_through_the_true_scales(prepared):
    _, p, _ = prepared
    y, x = gyro_windows(p, 0.0, 0.1)
    assert y.shape == x.shape and y.shape[0] > 100
    body = [c - 3 for c in RIG_CALIB.gyro_channels]
    pred = x[:, body] * np.asarray(RIG_CALIB.gyro_scale)
    assert np.sqrt(np.mean((y - pred) ** 2)) < 0.01  # rad per 0.1 s window
    # a window longer than the recording leaves nothing
    assert gyro_windows(p, 0.0, 1e3)[0].shape == (0, 3)


def test_refine_offset_returns_to_the_true_clock_offset(prepared):
    _, p, _ = prepared
    body = tuple(c - 3 for c in RIG_CALIB.gyro_channels)
    scales = np.asarray(RIG_CALIB.gyro_scale)
    refined = refine_offset(p, 0.012, (body[0], body[1], body[2]), scales, 0.1)
    assert abs(refined) < 0.004
