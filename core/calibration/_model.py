"""The calibration model: datasheet constants, :class:`Calibration` and its JSON form.

Model (per body axis ``k`` of ``x, y, z`` = forward, left, up)::

    acc[k]  = (raw[acc_channels[k]]  - acc_bias[k])  * acc_scale[k]    # g
    gyro[k] = (raw[gyro_channels[k]] - gyro_bias[k]) * gyro_scale[k]   # rad/s

``raw`` is the row of six ADC channels in *file* order; ``*_channels`` are indices 0..5 into it,
``*_scale`` are signed (a negative scale flips the axis).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import DataError, OutputExistsError
from core.hints import Idx3, Vec3

# Datasheet constants (starting point only; the real sensitivities differ by 3-10 % per axis).

#: ADC reference voltage, mV, and full-scale count of the 10-bit converter.
VREF_MV = 3300.0
ADC_MAX = 1023.0
#: ADXL335 accelerometer sensitivity, mV/g, and zero-g level (Vs / 2), mV.
ACC_MV_PER_G = 300.0
ACC_ZERO_MV = 1650.0
#: LPR530AL / LY530ALH gyro (4x outputs) sensitivity, mV/(deg/s), and zero-rate level, mV.
GYRO_MV_PER_DPS = 3.33
GYRO_ZERO_MV = 1230.0

#: Datasheet accelerometer scale, g per count (~0.01075).
ACC_NOMINAL_SCALE = VREF_MV / ADC_MAX / ACC_MV_PER_G
#: Datasheet gyro scale, rad/s per count (~0.01691).
GYRO_NOMINAL_SCALE = VREF_MV / ADC_MAX / GYRO_MV_PER_DPS * math.pi / 180.0
#: Datasheet zero levels in counts.
ACC_NOMINAL_ZERO = ACC_ZERO_MV / VREF_MV * ADC_MAX
GYRO_NOMINAL_ZERO = GYRO_ZERO_MV / VREF_MV * ADC_MAX

#: Name of the shipped calibration asset.
DEFAULT_ASSET = "ece276a_calibration.json"

YAW_NOTE = (
    "Yaw is unobservable from gravity: the accelerometer fixes roll and pitch only; yaw comes "
    "from the integrated gyro and drifts with its bias and scale errors (and is wrong wherever "
    "the gyro saturates)."
)


def _vec3(x: Sequence[float], name: str, source: str) -> Vec3:
    try:
        v = tuple(float(a) for a in x)
    except (TypeError, ValueError) as err:
        raise DataError(source, f"calibration field {name!r} must be 3 numbers") from err
    if len(v) != 3 or not all(math.isfinite(a) for a in v):
        raise DataError(source, f"calibration field {name!r} must be 3 finite numbers")
    return (v[0], v[1], v[2])


@dataclass(frozen=True)
class Calibration:
    """ADC -> SI calibration of the six-channel course IMU (body x forward, y left, z up).

    Attributes:
        acc_channels: raw channel index (0..5, file order) of body ax, ay, az.
        acc_scale: signed g per count of body ax, ay, az.
        acc_bias: counts (of the source channel) that read 0 g; a sensor constant.
        gyro_channels: raw channel index (0..5) of body wx, wy, wz.
        gyro_scale: signed rad/s per count of body wx, wy, wz.
        gyro_bias: default zero-rate counts of body wx, wy, wz (used when a recording has no
            static start; otherwise the static period's mean is used).
        gyro_clip_low: counts at or below which a gyro channel is saturated (body order).
        gyro_clip_high: counts at or above which a gyro channel is saturated (body order).
        description: provenance (how it was produced).
    """

    acc_channels: Idx3 = (0, 1, 2)
    acc_scale: Vec3 = (ACC_NOMINAL_SCALE,) * 3
    acc_bias: Vec3 = (ACC_NOMINAL_ZERO,) * 3
    gyro_channels: Idx3 = (3, 4, 5)
    gyro_scale: Vec3 = (GYRO_NOMINAL_SCALE,) * 3
    gyro_bias: Vec3 = (GYRO_NOMINAL_ZERO,) * 3
    gyro_clip_low: Vec3 = (0.0, 0.0, 0.0)
    gyro_clip_high: Vec3 = (ADC_MAX, ADC_MAX, ADC_MAX)
    description: str = ""

    def __post_init__(self) -> None:
        chans = tuple(self.acc_channels) + tuple(self.gyro_channels)
        if sorted(int(c) for c in chans) != list(range(6)):
            raise DataError(
                "calibration", f"channels {chans} must use each raw channel 0..5 exactly once"
            )
        if any(s == 0 for s in tuple(self.acc_scale) + tuple(self.gyro_scale)):
            raise DataError("calibration", "scales must be non-zero")

    # -- conversions -----------------------------------------------------------------------
    def acc_from_counts(self, counts: np.ndarray) -> np.ndarray:
        """(N, 6) raw counts -> (N, 3) specific force in g, body frame."""
        c = np.asarray(counts, dtype=np.float64)
        return (c[:, list(self.acc_channels)] - np.asarray(self.acc_bias)) * np.asarray(
            self.acc_scale
        )

    def gyro_counts(self, counts: np.ndarray) -> np.ndarray:
        """(N, 6) raw counts -> (N, 3) gyro counts in body axis order (bias not removed)."""
        return np.asarray(counts, dtype=np.float64)[:, list(self.gyro_channels)]

    def acc_counts(self, counts: np.ndarray) -> np.ndarray:
        """(N, 6) raw counts -> (N, 3) accelerometer counts in body axis order."""
        return np.asarray(counts, dtype=np.float64)[:, list(self.acc_channels)]

    def gyro_from_counts(
        self, counts: np.ndarray, bias: Sequence[float] | None = None
    ) -> np.ndarray:
        """(N, 6) raw counts -> (N, 3) angular velocity in rad/s, body frame.

        ``bias`` (counts, body order) defaults to the stored :attr:`gyro_bias`.
        """
        b = np.asarray(self.gyro_bias if bias is None else bias, dtype=np.float64)
        return (self.gyro_counts(counts) - b) * np.asarray(self.gyro_scale)

    def counts_from_si(
        self, gyro: np.ndarray, acc: np.ndarray, gyro_bias: Sequence[float] | None = None
    ) -> np.ndarray:
        """Inverse model: body gyro (N, 3) rad/s and acc (N, 3) g -> (N, 6) float raw counts.

        No noise, rounding or clipping (the synthetic rig adds those).
        """
        gyro = np.asarray(gyro, dtype=np.float64)
        acc = np.asarray(acc, dtype=np.float64)
        gb = np.asarray(self.gyro_bias if gyro_bias is None else gyro_bias, dtype=np.float64)
        out = np.empty((gyro.shape[0], 6))
        out[:, list(self.acc_channels)] = acc / np.asarray(self.acc_scale) + np.asarray(
            self.acc_bias
        )
        out[:, list(self.gyro_channels)] = gyro / np.asarray(self.gyro_scale) + gb
        return out

    def replace(self, **changes: object) -> Calibration:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    # -- json ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, object]:
        """Plain-json dictionary (lists for tuples) with a units note."""
        d: dict[str, object] = {
            k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
        }
        d["units"] = {
            "acc_scale": "g per count (signed)",
            "gyro_scale": "rad/s per count (signed)",
            "acc_bias": "counts",
            "gyro_bias": "counts",
            "gyro_clip_low": "counts",
            "gyro_clip_high": "counts",
            "channels": "index 0..5 into the six raw ADC channels in file order",
            "body_axes": "x forward, y left, z up",
        }
        d["format"] = "imu-panorama calibration v1"
        return d

    def to_json(self, path: str | os.PathLike[str] | None = None, *, force: bool = False) -> str:
        """JSON text; with ``path`` also written there (refuses to overwrite unless ``force``)."""
        text = json.dumps(self.to_dict(), indent=2) + "\n"
        if path is not None:
            p = Path(path)
            if p.exists() and not force:
                raise OutputExistsError(p)
            tmp = p.with_name(p.name + ".tmp")
            tmp.write_text(text)
            os.replace(tmp, p)
        return text

    @classmethod
    def from_dict(cls, d: object, source: str = "calibration") -> Calibration:
        """Build from a dict as written by :meth:`to_dict` (unknown keys ignored)."""
        if not isinstance(d, dict):
            raise DataError(source, "calibration json must be an object")
        kw: dict[str, object] = {}
        for f in dataclasses.fields(cls):
            if f.name not in d:
                if f.name == "description":
                    continue
                raise DataError(source, f"calibration field {f.name!r} is missing")
            val = d[f.name]
            if f.name == "description":
                kw[f.name] = str(val)
            elif f.name.endswith("_channels"):
                try:
                    idx = tuple(int(a) for a in val)
                except (TypeError, ValueError) as err:
                    raise DataError(source, f"{f.name!r} must be 3 integers") from err
                if len(idx) != 3 or any(i < 0 or i > 5 for i in idx):
                    raise DataError(source, f"{f.name!r} must be 3 integers in 0..5")
                kw[f.name] = idx
            else:
                kw[f.name] = _vec3(val, f.name, source)
        try:
            return cls(**kw)  # type: ignore[arg-type]
        except DataError as err:
            raise DataError(source, err.problem) from err

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> Calibration:
        """Read a calibration file; a missing or malformed file raises :class:`DataError`."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as err:
            raise DataError(p, f"cannot read calibration file ({err.strerror or err})") from err
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DataError(p, f"not valid json ({err})") from err
        return cls.from_dict(d, str(p))


def default_calibration() -> Calibration:
    """The shipped calibration fitted on ECE 276A sets 1-6 (``assets/ece276a_calibration.json``)."""
    from assets import asset_path

    try:
        path = asset_path(DEFAULT_ASSET)
    except FileNotFoundError as err:
        raise DataError(DEFAULT_ASSET, "shipped calibration asset is missing") from err
    return Calibration.from_json(path)


def nominal_calibration() -> Calibration:
    """Datasheet calibration with the naive channel order (Ax, Ay, Az, Wx, Wy, Wz), + signs."""
    return Calibration(description="datasheet nominal, naive channel order and signs")
