"""Shared test fixtures.

Real datasets are read from ``../shared/data`` next to the checkout (CI has them there) or from
``$IMU_PANORAMA_SHARED_DATA``; tests that need them skip with a clear reason when absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# No per-example deadline by default: the 2-core CI machines are shared and noisy, and a first
# example that compiles or imports can take longer than hypothesis' 200 ms. Tests that use the
# deadline to catch hangs set their own.
settings.register_profile("imu-panorama", deadline=None)
settings.load_profile("imu-panorama")

REPO_ROOT = Path(__file__).resolve().parents[1]


def _shared_data_dir() -> Path:
    env = os.environ.get("IMU_PANORAMA_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def ece276a_dir() -> Path:
    """``../shared/data/ece276a`` (imu/, vicon/); skips the test when it is absent."""
    d = _shared_data_dir() / "ece276a"
    if not (d / "imu").is_dir():
        pytest.skip(f"shared ECE276A data not found at {d} (set IMU_PANORAMA_SHARED_DATA)")
    return d


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    """``../shared/data/broad`` (*.mat trials); skips the test when it is absent."""
    d = _shared_data_dir() / "broad"
    if not any(d.glob("*.mat")):
        pytest.skip(f"shared BROAD data not found at {d} (set IMU_PANORAMA_SHARED_DATA)")
    return d
