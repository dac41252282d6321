"""Error messages print plain numbers, not numpy 2's scalar repr (``np.float64(1.5)``)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from core import io
from core.errors import DataError


def _message(path: Path) -> str:
    with pytest.raises(DataError) as err:
        io.load_imu(path)
    return str(err.value)


def test_non_increasing_timestamps_are_printed_as_plain_numbers(tmp_path):
    data = np.zeros((7, 10))
    data[0] = np.arange(10) * 0.01 + 64992.0
    data[0, 4] = data[0, 3] - 0.005  # sample 4 goes back in time
    path = tmp_path / "imu.p"
    path.write_bytes(pickle.dumps(data, protocol=2))
    msg = _message(path)
    assert "not strictly increasing" in msg
    assert f"sample 4 ({float(data[0, 4])!r}) after sample 3 ({float(data[0, 3])!r})" in msg
    assert "np." not in msg


def test_unknown_numpy_keys_are_printed_as_plain_numbers(tmp_path):
    obj = {"vals": np.zeros((6, 3)), "ts": np.arange(3.0), np.int64(7): 1}
    path = tmp_path / "imu.p"
    path.write_bytes(pickle.dumps(obj, protocol=2))
    msg = _message(path)
    assert "unknown key(s) 7 " in msg and "np." not in msg


def _estimate_message(ts: np.ndarray) -> str:
    """The DataError of estimating on in-memory samples with timestamps ``ts`` (the
    containers do not validate; :func:`core.estimators.check_samples` does)."""
    from core.data import ImuSamples
    from core.estimators import estimate

    n = ts.shape[0]
    acc = np.tile([0.0, 0.0, 1.0], (n, 1))
    samples = ImuSamples(source="mem", ts=ts, gyro=np.zeros((n, 3)), acc=acc)
    with pytest.raises(DataError) as err:
        estimate(samples, "integrate", q0=np.array([1.0, 0.0, 0.0, 0.0]))
    return str(err.value)


def test_estimator_non_increasing_timestamps_are_plain_numbers():
    ts = np.arange(10) * 0.01 + 64992.0
    ts[4] = ts[3] - 0.005
    msg = _estimate_message(ts)
    assert msg.startswith("mem: timestamps not strictly increasing at sample 4")
    assert f"({float(ts[4])!r} after {float(ts[3])!r})" in msg
    assert "np." not in msg


def test_estimator_non_finite_timestamp_is_a_plain_number():
    ts = np.arange(10) * 0.01
    ts[6] = np.inf
    msg = _estimate_message(ts)
    assert msg == "mem: timestamp inf at sample 6 is not finite seconds (|t| <= 1e11)"
    ts[6] = 2e11
    assert "timestamp 200000000000.0 at sample 6" in _estimate_message(ts)
