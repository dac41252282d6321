"""Property tests of the calibration model and the static-period detector (hypothesis).

Any valid :class:`Calibration` (a signed assignment of the six raw channels to the six body
axes, scales and biases) survives JSON and inverts its own model; an injected static start is
recovered at any IMU rate between 100 and 300 Hz.
"""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.calibration import (
    ACC_NOMINAL_SCALE,
    GYRO_NOMINAL_SCALE,
    Calibration,
    detect_static_period,
)


def _vec(lo: float, hi: float) -> st.SearchStrategy[tuple[float, float, float]]:
    x = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    return st.tuples(x, x, x)


def _signed(nominal: float) -> st.SearchStrategy[tuple[float, float, float]]:
    mag = st.floats(0.8 * nominal, 1.2 * nominal)
    s = st.builds(lambda m, neg: -m if neg else m, mag, st.booleans())
    return st.tuples(s, s, s)


@st.composite
def calibrations(draw: st.DrawFn) -> Calibration:
    """Valid calibrations: channels a permutation of 0..5 split 3 + 3, signed scales, biases."""
    chans = draw(st.permutations(range(6)))
    return Calibration(
        acc_channels=(chans[0], chans[1], chans[2]),
        acc_scale=draw(_signed(ACC_NOMINAL_SCALE)),
        acc_bias=draw(_vec(-600.0, 900.0)),
        gyro_channels=(chans[3], chans[4], chans[5]),
        gyro_scale=draw(_signed(GYRO_NOMINAL_SCALE)),
        gyro_bias=draw(_vec(300.0, 420.0)),
        description=draw(st.text(max_size=20)),
    )


@settings(max_examples=60, deadline=None)
@given(calibrations())
def test_json_round_trip_is_exact(c):
    assert Calibration.from_dict(json.loads(c.to_json()), "test") == c


@settings(max_examples=60, deadline=None)
@given(calibrations(), st.integers(0, 2**32 - 1))
def test_inverse_model_round_trip(c, seed):
    rng = np.random.default_rng(seed)
    gyro = rng.uniform(-8.0, 8.0, (20, 3))  # rad/s
    acc = rng.uniform(-2.0, 2.0, (20, 3))  # g
    bias = rng.uniform(300.0, 420.0, 3)  # counts
    counts = c.counts_from_si(gyro, acc, gyro_bias=bias)
    np.testing.assert_allclose(c.gyro_from_counts(counts, bias), gyro, atol=1e-9)
    np.testing.assert_allclose(c.acc_from_counts(counts), acc, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    rate_hz=st.floats(100.0, 300.0),
    static_s=st.floats(1.0, 4.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_detect_static_period_recovers_an_injected_static_start(rate_hz, static_s, seed):
    rng = np.random.default_rng(seed)
    n = int(round((static_s + 3.0) * rate_hz))
    ts = 1000.0 + np.arange(n) / rate_hz
    rest = rng.uniform(340.0, 400.0, 3)
    g = rest + rng.normal(0.0, 0.5, (n, 3))  # sensor noise, counts
    t = ts - ts[0] - static_s
    moving = t > 0
    axis = rng.normal(size=3)
    # motion from rest: about 40 counts (~40 deg/s) at 1 Hz on a random axis
    g[moving] += 40.0 * np.sin(2 * np.pi * t[moving])[:, None] * axis / np.linalg.norm(axis)
    true = int(np.argmax(moving))
    found = detect_static_period(ts, g)
    assert abs(found - true) <= max(3, int(0.02 * rate_hz)), (found, true)
