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
