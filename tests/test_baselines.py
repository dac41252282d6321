"""Tests of core.baselines: every comparator is upright and tracks roll/pitch on a known motion."""

from __future__ import annotations

import builtins

import numpy as np
import pytest
from motion_fixtures import make_motion, tilt_error_deg

from core.baselines import BASELINES, INSTALL_HINT, MissingBaselineError, run_baseline
from core.errors import ImuPanoramaError
from core.initial import initial_orientation


@pytest.fixture(scope="module")
def motion():
    # jittering steps like the course rig; starts tilted (not level)
    return make_motion(duration=20.0, rate_hz=100.0, seed=1, jitter=0.3, amplitude=1.5,
                       gyro_noise=0.005, acc_noise=0.005)


@pytest.mark.parametrize("name", list(BASELINES))
def test_adapter_is_upright_and_tracks_tilt(name: str, motion) -> None:
    b = BASELINES[name]
    if not b.available():
        pytest.skip(f"{b.package} not installed ({INSTALL_HINT})")
    s = motion.samples
    q = run_baseline(name, s, initial_orientation(s))
    assert q.shape == (len(s), 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    e = tilt_error_deg(q, motion.truth)[s.static_end:]
    # a frame mistake (NED vs ENU, conjugate, wxyz vs xyzw, deg vs rad) gives tens of degrees
    assert np.mean(e) < 2.0, (name, float(np.mean(e)))
    assert np.percentile(e, 95) < 4.0, (name, float(np.percentile(e, 95)))


def test_ekf_frame_note_holds() -> None:
    """ahrs' EKF is upside down with frame='ENU' for a +g-up accelerometer (why we use NED)."""
    pytest.importorskip("ahrs", reason=INSTALL_HINT)
    from ahrs.filters import EKF

    from core.baselines import _ahrs_loop

    m = make_motion(duration=4.0, rate_hz=100.0, seed=2)
    s = m.samples
    f = EKF(frame="ENU", magnetic_ref=60.0)
    q = _ahrs_loop(lambda q, w, a, dt: f.update(q, w, a / np.linalg.norm(a), dt=dt), s,
                   initial_orientation(s))
    assert np.mean(tilt_error_deg(q, m.truth)[200:]) > 90.0


def test_unknown_baseline_is_a_clear_error(motion) -> None:
    with pytest.raises(ImuPanoramaError, match="unknown baseline"):
        run_baseline("kalman9000", motion.samples, initial_orientation(motion.samples))


def test_missing_package_names_the_extra(monkeypatch, motion) -> None:
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name.split(".")[0] == "vqf":
            raise ImportError("No module named 'vqf'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    import importlib

    monkeypatch.setattr(importlib, "import_module",
                        lambda n, *a: fake_import(n) if n.startswith("vqf") else
                        real_import(n, fromlist=["_"]))
    with pytest.raises(MissingBaselineError, match=r"imu-panorama\[baselines\]"):
        run_baseline("vqf_offline", motion.samples, initial_orientation(motion.samples))
    assert not BASELINES["vqf"].available()
