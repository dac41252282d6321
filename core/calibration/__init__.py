"""IMU calibration: raw 10-bit ADC counts -> body-frame rad/s and g.

Model (per body axis ``k`` of ``x, y, z`` = forward, left, up)::

    acc[k]  = (raw[acc_channels[k]]  - acc_bias[k])  * acc_scale[k]    # g
    gyro[k] = (raw[gyro_channels[k]] - gyro_bias[k]) * gyro_scale[k]   # rad/s

``raw`` is the row of six ADC channels in *file* order (rows 1-6 of the course's (7, N) array);
``*_channels`` are indices 0..5 into it, ``*_scale`` are signed (a negative scale flips the
axis). The accelerometer bias is a sensor constant fitted against VICON's gravity direction
(``R^T e3``, so the rig need not be level); the gyro bias drifts between recordings, so it is
re-estimated from each recording's initial static period (found automatically, see
:func:`detect_static_period`) and the stored value is only the fallback.

Yaw (rotation about world z) is unobservable from gravity: the accelerometer constrains roll and
pitch only; yaw comes from integrating the gyro and drifts with its bias and scale errors.

The package re-exports everything; the code lives in one module per job:

* ``_model``: datasheet constants, :class:`Calibration` and its JSON form,
  :func:`default_calibration`, :func:`nominal_calibration`.
* ``_static``: :func:`detect_static_period`.
* ``_saturation``: :class:`SaturationRun`, :func:`detect_saturation`.
* ``_apply``: :func:`calibrate` -> (:class:`~core.data.ImuSamples`, :class:`CalibrationReport`).
* ``_clock_offset``: :func:`estimate_clock_offset_from_counts` (raw counts vs VICON).
* ``_fit`` / ``_fit_result``: :func:`fit_calibration`, :func:`fit_calibration_detailed`,
  :class:`CalibrationFit`, :class:`SetFit`; the fit's steps in ``_fit_data`` (one recording
  made ready), ``_fit_gyro`` and ``_fit_acc``.

VICON body rates and the rate correlation are in :mod:`core.rates` (shared with
:mod:`core.evaluation`); :func:`vicon_body_rates` is re-exported here.
"""

from core.rates import vicon_body_rates as vicon_body_rates

from ._apply import CalibrationReport as CalibrationReport
from ._apply import StaticCheck as StaticCheck
from ._apply import calibrate as calibrate
from ._clock_offset import estimate_clock_offset_from_counts as estimate_clock_offset_from_counts
from ._fit import fit_calibration as fit_calibration
from ._fit import fit_calibration_detailed as fit_calibration_detailed
from ._fit_result import CalibrationFit as CalibrationFit
from ._fit_result import SetFit as SetFit
from ._model import ACC_MV_PER_G as ACC_MV_PER_G
from ._model import ACC_NOMINAL_SCALE as ACC_NOMINAL_SCALE
from ._model import ACC_NOMINAL_ZERO as ACC_NOMINAL_ZERO
from ._model import ACC_ZERO_MV as ACC_ZERO_MV
from ._model import ADC_MAX as ADC_MAX
from ._model import DEFAULT_ASSET as DEFAULT_ASSET
from ._model import GYRO_MV_PER_DPS as GYRO_MV_PER_DPS
from ._model import GYRO_NOMINAL_SCALE as GYRO_NOMINAL_SCALE
from ._model import GYRO_NOMINAL_ZERO as GYRO_NOMINAL_ZERO
from ._model import GYRO_ZERO_MV as GYRO_ZERO_MV
from ._model import VREF_MV as VREF_MV
from ._model import YAW_NOTE as YAW_NOTE
from ._model import Calibration as Calibration
from ._model import default_calibration as default_calibration
from ._model import nominal_calibration as nominal_calibration
from ._saturation import SaturationRun as SaturationRun
from ._saturation import detect_saturation as detect_saturation
from ._static import detect_static_period as detect_static_period
