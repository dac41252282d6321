"""Adapters to published orientation filters, used as comparators (6-D: gyro + accelerometer).

Every adapter takes calibrated :class:`core.data.ImuSamples` (gyro rad/s, acc g, body frame
x forward / y left / z up, ``+1 g`` up at rest) and returns ``(N, 4)`` unit quaternions
``(w, x, y, z)`` body -> world with world z up, one per sample, like the project's own
estimators. Each library's own conventions are converted here:

=================  =========================  ==========================  ======================
adapter            library call               units in                    frame / quaternion out
=================  =========================  ==========================  ======================
``vqf_offline``    ``vqf.offlineVQF``         rad/s, m/s^2, fixed Ts      ENU, wxyz (``quat6D``)
``vqf``            ``vqf.VQF.updateBatch``    rad/s, m/s^2, fixed Ts      ENU, wxyz (``quat6D``)
``madgwick``       ``ahrs.filters.Madgwick``  rad/s, any acc unit         z up, wxyz
``mahony``         ``ahrs.filters.Mahony``    rad/s, any acc unit         z up, wxyz
``ekf``            ``ahrs.filters.EKF``       rad/s, normalised acc       ``frame='NED'``, wxyz
``fusion``         ``imufusion.Ahrs``         deg/s, g                    ``CONVENTION_ENU``, wxyz
=================  =========================  ==========================  ======================

Notes on conventions (each is checked by ``tests/test_baselines.py`` on a known rotation):

* ahrs' EKF with ``frame='ENU'`` expects the accelerometer to read ``-g`` up; with the
  ``+g``-up specific force of this project it is upright only with ``frame='NED'`` (its gravity
  reference is then ``+z``), and its quaternion is then body -> world z up as here.
* imufusion 1.3.3's ``AhrsSettings(...)`` constructor ignores ``convention``: the adapter sets
  the properties one by one.
* VQF needs one fixed sample time; recordings with jittering steps (the course rig) use the
  median step ``Ts`` with the gyro rescaled by ``tau_t / Ts`` so the integrated angle of each
  step is the true one (without this, offline VQF loses about 1 degree of roll on the course
  sets). The ahrs filters and Fusion get the true per-sample step.
* Every library is fed in its own timing: sample ``t`` (gyro and accelerometer) drives the
  update into sample ``t`` (ahrs: ``updateIMU(q_{t-1}, gyr[t], acc[t], dt)``). Feeding
  ``gyr[t-1]`` instead lags the estimate by one sample and costs up to 1 degree of inclination
  on BROAD's fast trials. The ahrs loops start from the same initial orientation as the
  project's estimators (tilt from the static start); VQF and Fusion initialise themselves from
  the first accelerometer samples.

Gains: each library's documented defaults (VQF: its published defaults, tuned by its authors
on BROAD; Madgwick beta 0.033 (``ahrs`` default, 6-D); Mahony k_P 1, k_I 0.3; EKF spectral
noises var_gyr 0.3^2, var_acc 0.5^2; Fusion gain 0.5, recovery period 5 s). One change,
chosen on the shared ECE276A sets: Fusion's acceleration rejection is 20 deg instead of its
examples' 10 deg (see :func:`fusion`). Gains are never changed per set.

The packages are an optional extra: ``pip install 'imu-panorama[baselines]'``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.data import ImuSamples
from core.errors import ImuPanoramaError

#: Standard gravity, m/s^2 (VQF takes m/s^2).
G0 = 9.80665
INSTALL_HINT = "pip install 'imu-panorama[baselines]'"


class MissingBaselineError(ImuPanoramaError, ImportError):
    """An optional comparator package is not installed."""

    def __init__(self, package: str, method: str) -> None:
        self.package = package
        super().__init__(f"{method}: needs the optional package '{package}' "
                         f"(install the comparators with: {INSTALL_HINT})")


def _import(module: str, method: str):
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise MissingBaselineError(module.split(".")[0], method) from err


@dataclass(frozen=True)
class Baseline:
    """A comparator.

    Attributes:
        name: registry key (``"vqf_offline"``, ...).
        package: the pip package it needs.
        description: one line, with the gains used.
        run: ``run(samples, q0) -> (N, 4)`` wxyz body -> world.
    """

    name: str
    package: str
    description: str
    run: Callable[[ImuSamples, np.ndarray], np.ndarray]

    def available(self) -> bool:
        """True when the package imports."""
        try:
            importlib.import_module(self.package)
        except ImportError:
            return False
        return True


def _steps(samples: ImuSamples) -> np.ndarray:
    dt = np.diff(np.asarray(samples.ts, dtype=np.float64))
    return np.concatenate([dt, dt[-1:]]) if dt.size else np.array([0.01])


def _median_dt(samples: ImuSamples) -> float:
    return float(np.median(_steps(samples)))


def _c(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _vqf_gyro(samples: ImuSamples, ts_fixed: float) -> np.ndarray:
    """Gyro rescaled so that VQF's fixed-step integration ``w_t Ts`` into sample ``t`` equals
    the true step's ``w_t (ts[t] - ts[t-1])`` (VQF's own timing: sample ``t`` drives the step
    into ``t``)."""
    dt = np.diff(np.asarray(samples.ts, dtype=np.float64))
    tau = np.concatenate([dt[:1], dt]) if dt.size else np.array([ts_fixed])
    return _c(np.asarray(samples.gyro, dtype=np.float64) * (tau / ts_fixed)[:, None])


def vqf_offline(samples: ImuSamples, q0: np.ndarray | None = None) -> np.ndarray:
    """Offline VQF (forward-backward, bias estimation, rest detection), 6-D, default params."""
    vqf = _import("vqf", "vqf_offline")
    ts_fixed = _median_dt(samples)
    out = vqf.offlineVQF(_vqf_gyro(samples, ts_fixed), _c(samples.acc * G0), None, ts_fixed)
    return quat.normalize(np.asarray(out["quat6D"], dtype=np.float64))


def vqf_online(samples: ImuSamples, q0: np.ndarray | None = None) -> np.ndarray:
    """Online (causal) VQF, 6-D, default params."""
    vqf = _import("vqf", "vqf")
    ts_fixed = _median_dt(samples)
    f = vqf.VQF(ts_fixed)
    out = f.updateBatch(_vqf_gyro(samples, ts_fixed), _c(samples.acc * G0))
    return quat.normalize(np.asarray(out["quat6D"], dtype=np.float64))


def _ahrs_loop(update: Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray],
               samples: ImuSamples, q0: np.ndarray) -> np.ndarray:
    n = len(samples)
    dt = _steps(samples)
    out = np.empty((n, 4))
    q = quat.normalize(np.asarray(q0, dtype=np.float64))
    out[0] = q
    gyro = np.asarray(samples.gyro, dtype=np.float64)
    acc = np.asarray(samples.acc, dtype=np.float64)
    for t in range(n - 1):
        q = update(q, gyro[t + 1], acc[t + 1], float(dt[t]))
        out[t + 1] = q
    return quat.normalize(out)


def madgwick(samples: ImuSamples, q0: np.ndarray, gain: float = 0.033) -> np.ndarray:
    """Madgwick's gradient-descent filter (ahrs), 6-D; ``gain`` = beta (ahrs default 0.033)."""
    filters = _import("ahrs.filters", "madgwick")
    f = filters.Madgwick(gain=gain)
    return _ahrs_loop(lambda q, w, a, dt: f.updateIMU(q, w, a, dt=dt), samples, q0)


def mahony(samples: ImuSamples, q0: np.ndarray, k_p: float = 1.0,
           k_i: float = 0.3) -> np.ndarray:
    """Mahony's complementary filter (ahrs), 6-D; proportional / integral gains (defaults)."""
    filters = _import("ahrs.filters", "mahony")
    f = filters.Mahony(k_P=k_p, k_I=k_i)
    return _ahrs_loop(lambda q, w, a, dt: f.updateIMU(q, w, a, dt=dt), samples, q0)


def ekf(samples: ImuSamples, q0: np.ndarray,
        noises: tuple[float, float, float] = (0.3**2, 0.5**2, 0.8**2)) -> np.ndarray:
    """Quaternion EKF (ahrs), 6-D, ``frame='NED'`` (upright with a +g-up accelerometer, see
    the module notes); ``noises`` = (var_gyr, var_acc, var_mag), ahrs defaults."""
    filters = _import("ahrs.filters", "ekf")
    # magnetic_ref as a dip angle avoids ahrs' world-magnetic-model computation (unused in 6-D)
    f = filters.EKF(frame="NED", noises=list(noises), magnetic_ref=60.0)

    def update(q: np.ndarray, w: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
        return f.update(q, w, a / max(np.linalg.norm(a), 1e-9), dt=dt)

    return _ahrs_loop(update, samples, q0)


def fusion(samples: ImuSamples, q0: np.ndarray | None = None, gain: float = 0.5,
           acceleration_rejection: float = 20.0, recovery_seconds: float = 5.0) -> np.ndarray:
    """x-io Fusion AHRS (imufusion), 6-D, ENU; gain 0.5 and recovery trigger period 5 s as in
    Fusion's examples, acceleration rejection 20 deg (the examples' 10 deg rejects most of the
    hand-held course recordings: 7.1/4.2 deg roll/pitch MAE on ECE276A 1-6 instead of
    1.0/0.84). Gyro range: 2000 deg/s (no saturation)."""
    imufusion = _import("imufusion", "fusion")
    rate = 1.0 / _median_dt(samples)
    settings = imufusion.AhrsSettings()
    # 1.3.3's constructor ignores `convention`: set the properties
    settings.convention = imufusion.CONVENTION_ENU
    settings.gain = gain
    settings.gyroscope_range = 2000.0
    settings.acceleration_rejection = acceleration_rejection
    settings.magnetic_rejection = 0.0
    settings.rejection_timeout = int(round(recovery_seconds * rate))
    settings.sample_rate = rate
    f = imufusion.Ahrs()
    f.set_settings(settings)
    n = len(samples)
    dt = _steps(samples)
    gyro = np.degrees(np.asarray(samples.gyro, dtype=np.float64))
    acc = np.asarray(samples.acc, dtype=np.float64)
    out = np.empty((n, 4))
    for t in range(n):
        # 1.3.3: update_no_magnetometer(gyro deg/s, acc g) uses the stored sample period
        f.set_sample_period(float(dt[t - 1] if t else dt[0]))
        f.update_no_magnetometer(gyro[t], acc[t])
        out[t] = np.asarray(f.get_quaternion(), dtype=np.float64)
    return quat.normalize(out)


BASELINES: dict[str, Baseline] = {
    b.name: b
    for b in (
        Baseline("vqf_offline", "vqf", "offline VQF 6-D (vqf, default params)", vqf_offline),
        Baseline("vqf", "vqf", "online VQF 6-D (vqf, default params)", vqf_online),
        Baseline("madgwick", "ahrs", "Madgwick 6-D (ahrs, beta 0.033)", madgwick),
        Baseline("mahony", "ahrs", "Mahony 6-D (ahrs, k_P 1, k_I 0.3)", mahony),
        Baseline("ekf", "ahrs", "quaternion EKF 6-D (ahrs, frame NED, default noises)", ekf),
        Baseline("fusion", "imufusion", "x-io Fusion 6-D (imufusion, gain 0.5, rejection 20 deg)",
                 fusion),
    )
}


def run_baseline(name: str, samples: ImuSamples, q0: np.ndarray) -> np.ndarray:
    """Run the comparator ``name`` (a key of :data:`BASELINES`); (N, 4) wxyz body -> world."""
    try:
        b = BASELINES[name]
    except KeyError:
        raise ImuPanoramaError(f"unknown baseline '{name}' (choose from "
                               f"{', '.join(BASELINES)})") from None
    return b.run(samples, q0)
