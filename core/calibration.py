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

Public API: :class:`Calibration`, :func:`default_calibration`, :func:`nominal_calibration`,
:func:`detect_static_period`, :func:`detect_saturation`, :func:`calibrate`,
:class:`CalibrationReport`, :func:`fit_calibration`, :func:`fit_calibration_detailed`,
:func:`estimate_clock_offset`, :func:`vicon_body_rates`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core import quaternion as quat
from core.data import ImuSamples, RawImu, Vicon
from core.errors import DataError, OutputExistsError

# --------------------------------------------------------------------------------------------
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

_Vec3 = tuple[float, float, float]
_Idx3 = tuple[int, int, int]


def _vec3(x: Sequence[float], name: str, source: str) -> _Vec3:
    try:
        v = tuple(float(a) for a in x)
    except (TypeError, ValueError) as err:
        raise DataError(source, f"calibration field {name!r} must be 3 numbers") from err
    if len(v) != 3 or not all(math.isfinite(a) for a in v):
        raise DataError(source, f"calibration field {name!r} must be 3 finite numbers")
    return v  # type: ignore[return-value]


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

    acc_channels: _Idx3 = (0, 1, 2)
    acc_scale: _Vec3 = (ACC_NOMINAL_SCALE,) * 3
    acc_bias: _Vec3 = (ACC_NOMINAL_ZERO,) * 3
    gyro_channels: _Idx3 = (3, 4, 5)
    gyro_scale: _Vec3 = (GYRO_NOMINAL_SCALE,) * 3
    gyro_bias: _Vec3 = (GYRO_NOMINAL_ZERO,) * 3
    gyro_clip_low: _Vec3 = (0.0, 0.0, 0.0)
    gyro_clip_high: _Vec3 = (ADC_MAX, ADC_MAX, ADC_MAX)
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


# --------------------------------------------------------------------------------------------
# Static period and saturation


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centered moving mean over ``n`` samples along axis 0 (edges use the available part)."""
    n = max(1, int(n))
    c = np.cumsum(np.vstack([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    i = np.arange(x.shape[0])
    lo = np.clip(i - n // 2, 0, x.shape[0])
    hi = np.clip(i - n // 2 + n, 0, x.shape[0])
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def detect_static_period(
    ts: np.ndarray,
    gyro_counts: np.ndarray,
    *,
    window_s: float = 0.3,
    threshold_counts: float = 3.0,
    persist_s: float = 0.15,
    min_static_s: float = 0.5,
) -> int:
    """Number of samples of the initial static period, from low gyro activity.

    The rest level of each gyro channel is the median over the first ``window_s``; a sample is
    "moving" when the 5-sample moving mean of any channel departs from that level by more than
    ``threshold_counts`` (default 3 counts, about 3 deg/s; at least 6 times the noise of the
    mean, estimated from the first window). Motion must persist for ``persist_s`` seconds (so a
    single glitch does not end the static period); the end is then walked back to where the
    excursion started. Returns 0 when the recording does not start with at least
    ``min_static_s`` seconds at rest.

    Args:
        ts: (N,) seconds.
        gyro_counts: (N, 3) (or (N, k)) raw gyro ADC counts, any channel order; bias included.
    """
    ts = np.asarray(ts, dtype=np.float64)
    g = np.asarray(gyro_counts, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    n = g.shape[0]
    if n < 3 or ts.shape[0] != n:
        return 0
    dt = float(np.median(np.diff(ts)))
    if not dt > 0:
        return 0
    w = max(5, int(round(window_s / dt)))
    if n < w:
        return 0
    smooth = 5
    first = g[:w]
    ref = np.median(first, axis=0)
    mad = 1.4826 * np.median(np.abs(first - ref), axis=0)
    sigma = np.maximum(np.maximum(mad, first.std(axis=0)), 0.3)
    thr = np.maximum(threshold_counts, 6.0 * sigma / math.sqrt(smooth))
    # The first window itself must look static (spread within the noise).
    if np.any(np.ptp(_moving_mean(first, smooth), axis=0) > 2 * thr):
        return 0

    def find_end(level: np.ndarray) -> int:
        dev = np.abs(_moving_mean(g, smooth) - level) > thr
        moving = dev.any(axis=1)
        p = max(1, int(round(persist_s / dt)))
        # first index where at least 80 % of the next p samples are moving
        mv = np.convolve(moving.astype(float), np.ones(p), mode="full")[p - 1 :] / p
        cand = np.flatnonzero(moving & (mv >= 0.8))
        if cand.size == 0:
            return n
        k = int(cand[0])
        # walk back to the start of the excursion: the per-sample deviation within 2 sigma.
        raw_dev = np.abs(g - level) > np.maximum(2.0 * sigma, 1.0)
        while k > 0 and raw_dev[k - 1].any():
            k -= 1
        return k

    end = find_end(ref)
    if end >= w:
        # refine the rest level over the whole static part (tolerates a slow bias drift)
        end = find_end(np.median(g[:end], axis=0))
    if ts[min(end, n - 1)] - ts[0] < min_static_s or end < w:
        return 0
    return int(end)


@dataclass(frozen=True)
class SaturationRun:
    """A run of consecutive saturated samples of one gyro axis.

    Attributes:
        axis: body axis name (``"wx"``, ``"wy"``, ``"wz"``).
        channel: raw channel index (0..5).
        level: the clip level in counts.
        start: first sample index; stop: one past the last.
        t_start, t_stop: seconds relative to the first sample.
    """

    axis: str
    channel: int
    level: float
    start: int
    stop: int
    t_start: float
    t_stop: float


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def detect_saturation(
    gyro_counts: np.ndarray,
    calib: Calibration,
    *,
    rest_level: Sequence[float] | None = None,
    min_run: int = 8,
    min_ratio: float = 3.0,
    min_offset_counts: float = 6.0,
    hold_run: int = 20,
    hold_tol_counts: float = 0.5,
) -> tuple[np.ndarray, list[tuple[int, float]]]:
    """Saturation mask of gyro counts (body axis order, (N, 3)).

    Three rules, each marking samples whose gyro reading does not measure the true rate:

    1. *ADC rail*: at or beyond the calibration's clip levels (``gyro_clip_low/high``).
    2. *Clipped extreme*: a channel's extreme value in this recording that is held for at
       least ``min_run`` consecutive samples, occurs at least ``min_ratio`` times as often as
       the next value inward, and lies at least ``min_offset_counts`` from the rest level (a
       rotating rig does not hold the exact same extreme rate; an amplifier at its rail does).
       Marks that axis wherever it is at or beyond the level.
    3. *Held reading*: at least ``hold_run`` consecutive samples in which every gyro channel
       stays within ``hold_tol_counts`` of a level that is at least ``min_offset_counts`` away
       from the rest level on some axis (the gyro output frozen at a saturation value while
       the rig moves; the shared sets 1, 2, 4, 5 show this at about (382, 383, 382) counts).
       Marks all three axes.

    ``rest_level`` (counts, body order) defaults to the recording's median.
    Returns ``(mask (N, 3) bool, observed [(axis, level), ...])`` with the clip levels found
    in the data (axis index 0..2 and the held level in counts).
    """
    g = np.asarray(gyro_counts, dtype=np.float64)
    n = g.shape[0]
    lo = np.asarray(calib.gyro_clip_low)
    hi = np.asarray(calib.gyro_clip_high)
    mask = (g <= lo) | (g >= hi)
    rest = np.median(g, axis=0) if rest_level is None else np.asarray(rest_level, float)
    observed: list[tuple[int, float]] = []
    for k in range(g.shape[1]):
        x = g[:, k]
        for ext, inward in ((x.max(), -1.0), (x.min(), 1.0)):
            if abs(ext - rest[k]) < min_offset_counts:
                continue
            at = x == ext
            longest = max((b - a for a, b in _runs(at)), default=0)
            n_ext = int(at.sum())
            n_next = int((x == ext + inward).sum())
            if longest >= min_run and n_ext >= min_ratio * max(n_next, 1):
                observed.append((k, float(ext)))
                mask[:, k] |= (x >= ext) if inward < 0 else (x <= ext)
    if n >= hold_run:
        win = np.lib.stride_tricks.sliding_window_view(g, hold_run, axis=0)  # (n-h+1, 3, h)
        flat = (np.ptp(win, axis=-1) <= 2.0 * hold_tol_counts).all(axis=1)
        away = (np.abs(np.median(win, axis=-1) - rest) >= min_offset_counts).any(axis=1)
        start = flat & away
        if start.any():
            held = np.convolve(start.astype(float), np.ones(hold_run), mode="full")[:n] > 0
            mask |= held[:, None]
            for a, b in _runs(held):
                for k in range(g.shape[1]):
                    lvl = float(np.median(g[a:b, k]))
                    if not any(o == (k, lvl) for o in observed):
                        observed.append((k, lvl))
    return mask, observed


# --------------------------------------------------------------------------------------------
# Calibration of a recording


@dataclass(frozen=True)
class StaticCheck:
    """The seed's check over the static period (per body axis, mean absolute error).

    Attributes:
        acc_mae_g: (3,) mean |a - [0, 0, 1]| in g.
        gyro_mae_rad_s: (3,) mean |w| in rad/s.
    """

    acc_mae_g: tuple[float, float, float]
    gyro_mae_rad_s: tuple[float, float, float]


@dataclass(frozen=True)
class CalibrationReport:
    """What :func:`calibrate` found.

    Attributes:
        source: the recording.
        static_samples: length of the initial static period in samples (0 if none).
        static_seconds: the same in seconds.
        gyro_bias_counts: (3,) gyro bias used, counts, body axis order.
        gyro_bias_source: ``"static period"`` or ``"calibration default"``.
        acc_bias_counts: (3,) accelerometer bias used, counts, body axis order.
        acc_bias_source: ``"calibration"`` or ``"static period (level assumed)"``.
        before: static check with the datasheet nominal calibration (naive order and signs,
            datasheet zero levels); None without a static period.
        after: static check with this calibration; None without a static period.
        saturation_runs: gyro saturation runs (time ranges and channels).
        saturated_fraction: fraction of samples with any gyro axis saturated.
        observed_clip_levels: [(axis name, counts)] clip levels found in the data itself.
        yaw_note: yaw is unobservable from gravity.
    """

    source: str
    static_samples: int
    static_seconds: float
    gyro_bias_counts: tuple[float, float, float]
    gyro_bias_source: str
    acc_bias_counts: tuple[float, float, float]
    acc_bias_source: str
    before: StaticCheck | None
    after: StaticCheck | None
    saturation_runs: tuple[SaturationRun, ...] = ()
    saturated_fraction: float = 0.0
    observed_clip_levels: tuple[tuple[str, float], ...] = ()
    yaw_note: str = YAW_NOTE

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly dictionary."""
        return dataclasses.asdict(self)

    def summary(self) -> str:
        """Multi-line human-readable summary (degrees where angles)."""
        lines = [
            f"{self.source}: static start {self.static_samples} samples "
            f"({self.static_seconds:.2f} s); gyro bias from {self.gyro_bias_source} "
            f"{_fmt(self.gyro_bias_counts, 2)} counts; acc bias from {self.acc_bias_source} "
            f"{_fmt(self.acc_bias_counts, 2)} counts",
        ]
        for name, chk in (("before (datasheet, naive order)", self.before), ("after", self.after)):
            if chk is not None:
                lines.append(
                    f"  static check {name}: acc MAE vs [0,0,1] g {_fmt(chk.acc_mae_g, 4)}, "
                    f"gyro MAE vs 0 rad/s {_fmt(chk.gyro_mae_rad_s, 4)}"
                )
        if self.saturation_runs:
            total = sum(r.stop - r.start for r in self.saturation_runs)
            lines.append(
                f"  gyro saturation: {len(self.saturation_runs)} runs, {total} samples "
                f"({100 * self.saturated_fraction:.1f} %); "
                + ", ".join(
                    f"{r.axis}@{r.level:g} {r.t_start:.2f}-{r.t_stop:.2f} s"
                    for r in self.saturation_runs[:6]
                )
                + (" ..." if len(self.saturation_runs) > 6 else "")
            )
        else:
            lines.append("  gyro saturation: none")
        lines.append("  " + self.yaw_note)
        return "\n".join(lines)


def _fmt(v: Sequence[float], nd: int) -> str:
    return "[" + ", ".join(f"{x:.{nd}f}" for x in v) + "]"


_GYRO_AXES = ("wx", "wy", "wz")


def _check(acc: np.ndarray, gyro: np.ndarray) -> StaticCheck:
    return StaticCheck(
        acc_mae_g=tuple(np.mean(np.abs(acc - np.array([0.0, 0.0, 1.0])), axis=0).tolist()),
        gyro_mae_rad_s=tuple(np.mean(np.abs(gyro), axis=0).tolist()),
    )


def calibrate(
    raw: RawImu,
    calib: Calibration | None = None,
    *,
    static: str | int = "auto",
    acc_bias: str = "calibration",
) -> tuple[ImuSamples, CalibrationReport]:
    """Convert a raw recording to calibrated body-frame samples.

    Args:
        raw: the recording (counts in file channel order).
        calib: calibration (default: :func:`default_calibration`).
        static: ``"auto"`` (detect, :func:`detect_static_period`), an explicit number of
            samples, or ``0`` / ``"none"`` to use the calibration's default gyro bias.
        acc_bias: ``"calibration"`` (the fitted sensor constant, default) or ``"static"``
            (re-estimated from the static period assuming the body z axis points up, i.e.
            a = [0, 0, 1] g there; only for a rig known to start level).

    Returns:
        ``(ImuSamples, CalibrationReport)``: gyro in rad/s and acc in g (body x forward, y
        left, z up; +1 g on the up axis at rest), the per-axis saturation mask and the static
        period length.
    """
    calib = default_calibration() if calib is None else calib
    ts = np.asarray(raw.ts, dtype=np.float64)
    counts = np.asarray(raw.counts, dtype=np.float64)
    if counts.ndim != 2 or counts.shape[1] != 6 or counts.shape[0] != ts.shape[0]:
        raise DataError(raw.source, f"expected (N, 6) counts for N={ts.shape[0]} timestamps")
    if counts.shape[0] < 2:
        raise DataError(raw.source, "need at least 2 IMU samples")
    gcounts = calib.gyro_counts(counts)
    if static == "auto":
        n_static = detect_static_period(ts, gcounts)
    elif static in ("none", None):
        n_static = 0
    else:
        try:
            n_static = int(static)
        except (TypeError, ValueError) as err:
            raise DataError(
                raw.source, f"static must be 'auto' or a sample count: {static!r}"
            ) from err
        if not 0 <= n_static <= counts.shape[0]:
            raise DataError(raw.source, f"static period {n_static} outside 0..{counts.shape[0]}")
    if n_static >= 2:
        gb = gcounts[:n_static].mean(axis=0)
        gb_src = "static period"
    else:
        gb = np.asarray(calib.gyro_bias)
        gb_src = "calibration default"
    if acc_bias == "calibration":
        ab = np.asarray(calib.acc_bias)
        ab_src = "calibration"
    elif acc_bias == "static":
        if n_static < 2:
            raise DataError(raw.source, "no static period to re-estimate the accelerometer bias")
        mean = calib.acc_counts(counts[:n_static]).mean(axis=0)
        ab = mean - np.array([0.0, 0.0, 1.0]) / np.asarray(calib.acc_scale)
        ab_src = "static period (level assumed)"
    else:
        raise DataError(raw.source, f"acc_bias must be 'calibration' or 'static': {acc_bias!r}")
    used = calib.replace(acc_bias=tuple(float(b) for b in ab))
    acc = used.acc_from_counts(counts)
    gyro = used.gyro_from_counts(counts, gb)
    sat, observed = detect_saturation(gcounts, calib, rest_level=gb)

    before = after = None
    if n_static >= 2:
        nom = nominal_calibration()
        before = _check(
            nom.acc_from_counts(counts[:n_static]), nom.gyro_from_counts(counts[:n_static])
        )
        after = _check(acc[:n_static], gyro[:n_static])
    t = ts - ts[0]
    runs: list[SaturationRun] = []
    for k in range(3):
        for a, b in _runs(sat[:, k]):
            runs.append(
                SaturationRun(
                    axis=_GYRO_AXES[k],
                    channel=int(calib.gyro_channels[k]),
                    level=float(gcounts[a, k]),
                    start=a,
                    stop=b,
                    t_start=float(t[a]),
                    t_stop=float(t[b - 1]),
                )
            )
    runs.sort(key=lambda r: r.start)
    samples = ImuSamples(
        source=raw.source, ts=ts, gyro=gyro, acc=acc, gyro_saturated=sat, static_end=n_static
    )
    report = CalibrationReport(
        source=raw.source,
        static_samples=n_static,
        static_seconds=float(t[n_static - 1]) if n_static > 0 else 0.0,
        gyro_bias_counts=tuple(float(x) for x in gb),
        gyro_bias_source=gb_src,
        acc_bias_counts=tuple(float(x) for x in ab),
        acc_bias_source=ab_src,
        before=before,
        after=after,
        saturation_runs=tuple(runs),
        saturated_fraction=float(sat.any(axis=1).mean()),
        observed_clip_levels=tuple((_GYRO_AXES[k], lvl) for k, lvl in observed),
    )
    return samples, report


# --------------------------------------------------------------------------------------------
# Fitting against VICON


def _dejitter(ts: np.ndarray, half: int = 4) -> np.ndarray:
    """De-jittered timestamps: local linear fit over 2 * half + 1 frames (in frame index).

    VICON stamps jitter by several ms around a regular 100 Hz. The fit is exact for a regular
    time base (also at the ends) and is done separately on each segment between gaps longer
    than 2.5 median steps (NaN dropouts), so a gap is never smeared into its neighbours.
    """
    ts = np.asarray(ts, dtype=np.float64)
    out = ts.copy()
    if ts.shape[0] < 3:
        return out
    d = np.diff(ts)
    cuts = np.flatnonzero(d > 2.5 * np.median(d)) + 1
    for seg in np.split(np.arange(ts.shape[0]), cuts):
        n = seg.shape[0]
        if n < 3:
            continue
        t = ts[seg]
        i = np.arange(n, dtype=np.float64)
        lo = np.clip(np.arange(n) - half, 0, n)
        hi = np.clip(np.arange(n) + half + 1, 0, n)

        def csum(x: np.ndarray) -> np.ndarray:
            return np.concatenate([[0.0], np.cumsum(x)])

        c1, ci, ct, cii, cit = (
            csum(np.ones(n)),
            csum(i),
            csum(t - t[0]),
            csum(i * i),
            csum(i * (t - t[0])),
        )
        s1, si, st = c1[hi] - c1[lo], ci[hi] - ci[lo], ct[hi] - ct[lo]
        sii, sit = cii[hi] - cii[lo], cit[hi] - cit[lo]
        den = s1 * sii - si * si
        slope = np.where(den > 0, (s1 * sit - si * st) / np.where(den > 0, den, 1.0), 0.0)
        icpt = (st - slope * si) / s1
        out[seg] = t[0] + icpt + slope * i
    return out


def _clean_vicon(vicon: Vicon) -> tuple[np.ndarray, np.ndarray]:
    """Finite frames, sorted, with de-jittered timestamps -> (ts (M,), quat (M, 4))."""
    ts = np.asarray(vicon.ts, dtype=np.float64)
    R = np.asarray(vicon.rots, dtype=np.float64)
    ok = np.isfinite(ts) & np.isfinite(R).all(axis=(1, 2))
    ts, R = ts[ok], R[ok]
    order = np.argsort(ts, kind="stable")
    ts, R = ts[order], R[order]
    if ts.shape[0] < 20:
        raise DataError(vicon.source, "fewer than 20 valid VICON frames")
    tsm = _dejitter(ts)
    keep = np.concatenate([[True], np.diff(tsm) > 1e-6])
    q = quat.from_matrix(R[keep])
    # make the sequence sign-continuous
    flip = np.cumsum(np.concatenate([[0], (np.sum(q[1:] * q[:-1], axis=1) < 0).astype(int)])) % 2
    q = np.where(flip[:, None] == 1, -q, q)
    return tsm[keep], q


def vicon_body_rates(vicon: Vicon, *, span: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular velocity from VICON rotations, ``(ts (M',), omega (M', 3) rad/s)``.

    Central differences over ``2 * span`` frames (``rotvec(q_{k-s}^-1 q_{k+s}) / dt``) on
    de-jittered timestamps; NaN frames are skipped.
    """
    ts, q = _clean_vicon(vicon)
    a, b = q[: -2 * span], q[2 * span :]
    w = (
        quat.to_rotvec(quat.multiply(quat.conjugate(a), b))
        / (ts[2 * span :] - ts[: -2 * span])[:, None]
    )
    return ts[span:-span], w


def estimate_clock_offset(
    raw: RawImu,
    vicon: Vicon,
    calib: Calibration | None = None,
    *,
    max_offset_s: float = 1.0,
) -> float:
    """IMU -> VICON clock offset ``d`` in seconds, such that ``t_vicon = t_imu + d``.

    The gyro counts are turned into body rates with the calibration's scales and the
    static-period bias (axis order and signs do not matter: only the rate magnitude is used),
    then :func:`core.evaluation.estimate_clock_offset` correlates them with VICON's rates.
    """
    from core.evaluation import estimate_clock_offset as correlate_rates

    calib = nominal_calibration() if calib is None else calib
    ts = np.asarray(raw.ts, dtype=np.float64)
    g = calib.gyro_counts(raw.counts)
    n_static = detect_static_period(ts, g)
    bias = g[:n_static].mean(axis=0) if n_static >= 2 else np.median(g, axis=0)
    rates = (g - bias) * np.abs(np.asarray(calib.gyro_scale))
    return float(correlate_rates(ts, rates, vicon, max_offset=max_offset_s))


@dataclass(frozen=True)
class SetFit:
    """Per-recording diagnostics of :func:`fit_calibration_detailed`.

    Attributes:
        source: IMU file.
        clock_offset_s: t_vicon = t_imu + offset.
        static_samples: initial static period used for the gyro bias.
        gyro_bias_counts: (3,) static-period gyro bias, body order.
        gyro_windows: number of motion windows compared with VICON.
        gyro_outliers: windows beyond 4 x the median residual (VICON marker glitches), not
            used in the fit.
        gyro_rms_rad_s: RMS residual of the windowed gyro fit over the inliers (rad/s).
        acc_samples: number of low-motion samples used in the accelerometer fit.
        acc_rms_g: RMS residual of the accelerometer fit vs VICON gravity (g).
        saturated_samples: samples excluded because a gyro axis was saturated.
    """

    source: str
    clock_offset_s: float
    static_samples: int
    gyro_bias_counts: tuple[float, float, float]
    gyro_windows: int
    gyro_outliers: int
    gyro_rms_rad_s: float
    acc_samples: int
    acc_rms_g: float
    saturated_samples: int


@dataclass(frozen=True)
class CalibrationFit:
    """Result of :func:`fit_calibration_detailed`: the calibration and per-set diagnostics.

    Attributes:
        calibration: the fitted calibration.
        sets: per-recording diagnostics.
        gyro_perm_cost: {(channels, signs) as text: summed squared residual} of the signed
            permutations tried for the gyro (lower is better); acc_perm_cost likewise.
    """

    calibration: Calibration
    sets: tuple[SetFit, ...]
    gyro_perm_cost: dict[str, float] = field(default_factory=dict)
    acc_perm_cost: dict[str, float] = field(default_factory=dict)

    def summary(self) -> str:
        """Human-readable text: the calibration vs datasheet and per-set residuals."""
        c = self.calibration
        axes = ("x", "y", "z")
        lines = ["accelerometer (body axis <- raw channel, scale g/count, vs datasheet, bias):"]
        for k in range(3):
            lines.append(
                f"  a{axes[k]} <- ch{c.acc_channels[k]}  {c.acc_scale[k]:+.6f} "
                f"({100 * (abs(c.acc_scale[k]) / ACC_NOMINAL_SCALE - 1):+.1f} %)  "
                f"bias {c.acc_bias[k]:.2f}"
            )
        lines.append("gyro (body axis <- raw channel, scale rad/s/count, vs datasheet, bias):")
        for k in range(3):
            lines.append(
                f"  w{axes[k]} <- ch{c.gyro_channels[k]}  {c.gyro_scale[k]:+.6f} "
                f"({100 * (abs(c.gyro_scale[k]) / GYRO_NOMINAL_SCALE - 1):+.1f} %)  "
                f"default bias {c.gyro_bias[k]:.2f}"
            )
        lines.append("per set: clock offset, gyro windows / RMS, acc samples / RMS, saturated")
        for s in self.sets:
            lines.append(
                f"  {s.source}: offset {1000 * s.clock_offset_s:+.1f} ms, gyro {s.gyro_windows} "
                f"win ({s.gyro_outliers} outliers) RMS {s.gyro_rms_rad_s:.4f} rad/s, "
                f"acc {s.acc_samples} smp "
                f"{s.acc_rms_g:.4f} g, saturated {s.saturated_samples}"
            )
        return "\n".join(lines)


def _best_signed_perm(
    cost: np.ndarray, slope: np.ndarray
) -> tuple[tuple[int, int, int], tuple[float, float, float], dict[str, float]]:
    """Pick the permutation minimising summed cost[j, perm[j]]; signs from the slopes."""
    table: dict[str, float] = {}
    best = None
    for perm in itertools.permutations(range(3)):
        tot = float(sum(cost[j, perm[j]] for j in range(3)))
        signs = tuple(float(np.sign(slope[j, perm[j]]) or 1.0) for j in range(3))
        table[f"{perm} {''.join('+' if s > 0 else '-' for s in signs)}"] = tot
        if best is None or tot < best[0]:
            best = (tot, perm, signs)
    assert best is not None
    return best[1], best[2], table  # type: ignore[return-value]


def fit_calibration_detailed(
    pairs: Sequence[tuple[RawImu, Vicon]],
    *,
    base: Calibration | None = None,
    window_s: float = 0.1,
    max_offset_s: float = 1.0,
    acc_max_rate: float = 0.5,
    acc_max_dev_g: float = 0.05,
    progress: Callable[[str], None] | None = None,
) -> CalibrationFit:
    """Fit axis order, signs, scales and biases against VICON from any number of recordings.

    Method (per recording, then pooled):

    1. Gyro bias from the initial static period (:func:`detect_static_period`).
    2. Clock offset by correlating rate magnitudes (:func:`estimate_clock_offset`), refined
       after the first gyro fit by minimising the windowed residual.
    3. Gyro: over non-overlapping windows of ``window_s`` after the static period (skipping
       windows with a saturated sample or a VICON gap), VICON's relative rotation vector
       ``rotvec(q(t_a)^-1 q(t_b))`` ~ ``scale * sum_t (raw_c - bias_c) tau_t`` for each body
       axis; scales by least squares for every (axis, channel) pair, then the signed
       permutation of the three gyro channels with the smallest total residual.
    4. Accelerometer: at low-motion samples (VICON rate below ``acc_max_rate`` rad/s and the
       rig's measured specific force within ``acc_max_dev_g`` of 1 g), VICON's gravity
       direction ``R^T e3`` (g) against ``raw_c = bias_c + g_j / scale_j``: joint bias and
       scale by least squares per (axis, channel), then the best signed permutation.

    Args:
        pairs: (RawImu, Vicon) recordings of the same sensor board.
        base: calibration providing the clip levels and starting scales (datasheet default).
        progress: optional callback receiving one-line progress messages.
    """
    if not pairs:
        raise DataError("fit_calibration", "need at least one (IMU, VICON) pair")
    base = nominal_calibration() if base is None else base
    say = progress or (lambda _m: None)
    prep = []
    for raw, vicon in pairs:
        ts = np.asarray(raw.ts, dtype=np.float64)
        counts = np.asarray(raw.counts, dtype=np.float64)
        if counts.ndim != 2 or counts.shape[1] != 6 or counts.shape[0] != ts.shape[0]:
            raise DataError(raw.source, "expected (N, 6) counts")
        gc = counts[:, 3:6]
        n_static = detect_static_period(ts, gc)
        if n_static >= 2:
            bias = gc[:n_static].mean(axis=0)
        else:  # no static start: the base calibration's default, in raw channel order 3..5
            bias = np.empty(3)
            for k, ch in enumerate(base.gyro_channels):
                bias[(ch - 3) % 3] = base.gyro_bias[k]
            say(f"{raw.source}: no static start; gyro bias from the base calibration")
        sat, _ = detect_saturation(
            gc, base.replace(gyro_channels=(3, 4, 5), acc_channels=(0, 1, 2)), rest_level=bias
        )
        vts, vq = _clean_vicon(vicon)
        off = estimate_clock_offset(
            raw,
            vicon,
            base.replace(gyro_channels=(3, 4, 5), acc_channels=(0, 1, 2)),
            max_offset_s=max_offset_s,
        )
        say(f"{raw.source}: static {n_static} samples, coarse clock offset {1000 * off:+.1f} ms")
        prep.append(
            dict(
                raw=raw,
                ts=ts,
                counts=counts,
                n_static=n_static,
                bias=bias,
                sat=sat,
                vts=vts,
                vq=vq,
                off=off,
            )
        )

    def windows(p: dict, off: float) -> tuple[np.ndarray, np.ndarray]:
        ts, counts = p["ts"], p["counts"]
        dt_med = float(np.median(np.diff(ts)))
        k = max(2, int(round(window_s / dt_med)))
        start = max(p["n_static"], 1)
        idx = np.arange(start, ts.shape[0] - k, k)
        if idx.size == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        ta, tb = ts[idx] + off, ts[idx + k] + off
        vts = p["vts"]
        ok = (ta >= vts[0]) & (tb <= vts[-1])
        # no VICON gap longer than 30 ms around either end
        gap = np.diff(vts)
        for t in (ta, tb):
            j = np.clip(np.searchsorted(vts, t) - 1, 0, len(gap) - 1)
            ok &= gap[j] < 0.03
        satc = np.concatenate([[0], np.cumsum(p["sat"].any(axis=1))])
        ok &= (satc[idx + k] - satc[idx]) == 0
        idx, ta, tb = idx[ok], ta[ok], tb[ok]
        qa = quat.slerp(vts, p["vq"], ta)
        qb = quat.slerp(vts, p["vq"], tb)
        y = quat.to_rotvec(quat.multiply(quat.conjugate(qa), qb))
        dts = np.diff(ts)
        c0 = counts[:, 3:6] - p["bias"]
        # trapezoid rule: centred in time (a forward rectangle would lag by half a step)
        cs = np.vstack(
            [np.zeros((1, 3)), np.cumsum(0.5 * (c0[:-1] + c0[1:]) * dts[:, None], axis=0)]
        )
        x = cs[idx + k] - cs[idx]
        good = np.isfinite(y).all(axis=1)
        return y[good], x[good]

    def gyro_fit(offsets: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        ys, xs, per = [], [], []
        for p, off in zip(prep, offsets, strict=True):
            y, x = windows(p, off)
            ys.append(y)
            xs.append(x)
            per.append((y, x))
        Y, X = np.vstack(ys), np.vstack(xs)
        if Y.shape[0] < 10:
            raise DataError(
                "fit_calibration", "too few moving VICON-overlapping windows to fit the gyro"
            )
        xx = np.sum(X * X, axis=0)
        slope = (Y.T @ X) / xx[None, :]  # slope[j, c]
        cost = np.array(
            [[np.sum((Y[:, j] - slope[j, c] * X[:, c]) ** 2) for c in range(3)] for j in range(3)]
        )
        return slope, cost, np.array(offsets), per

    offsets = [p["off"] for p in prep]
    slope, cost, _, _ = gyro_fit(offsets)
    perm, _signs, _ = _best_signed_perm(cost, slope)
    # refine each set's clock offset with the fitted gyro model, then refit
    scales = np.array([slope[j, perm[j]] for j in range(3)])
    for i, p in enumerate(prep):
        grid = offsets[i] + np.arange(-0.03, 0.0301, 0.002)
        res = []
        for o in grid:
            y, x = windows(p, float(o))
            pred = x[:, list(perm)] * scales
            res.append(np.mean(np.sum((y - pred) ** 2, axis=1)) if y.shape[0] else np.inf)
        res = np.array(res)
        kbest = int(np.argmin(res))
        o = float(grid[kbest])
        if 0 < kbest < len(grid) - 1:
            den = res[kbest - 1] - 2 * res[kbest] + res[kbest + 1]
            if den > 0:
                o += 0.5 * 0.002 * (res[kbest - 1] - res[kbest + 1]) / den
        offsets[i] = o
    slope, cost, _, per = gyro_fit(offsets)
    # one robust pass: drop windows with residual beyond 4 x the median, refit
    perm, _signs, gyro_table = _best_signed_perm(cost, slope)
    scales = np.array([slope[j, perm[j]] for j in range(3)])
    Y = np.vstack([y for y, _ in per])
    X = np.vstack([x for _, x in per])
    r = np.linalg.norm(Y - X[:, list(perm)] * scales, axis=1)
    keep = r <= 4.0 * np.median(r) + 1e-12
    Xp = X[keep][:, list(perm)]
    scales = np.sum(Xp * Y[keep], axis=0) / np.sum(Xp * Xp, axis=0)
    gyro_channels = tuple(3 + c for c in perm)
    say(f"gyro: channels {gyro_channels}, scales {scales}")

    # accelerometer
    G, A, per_acc = [], [], []
    for p, off in zip(prep, offsets, strict=True):
        ts, counts = p["ts"], p["counts"]
        gyro = (counts[:, 3:6][:, list(perm)] - p["bias"][list(perm)]) * scales
        q = quat.slerp(p["vts"], p["vq"], ts + off)
        ok = np.isfinite(q).all(axis=1)
        rate = np.linalg.norm(_moving_mean(gyro, 9), axis=1)
        sel = ok & (rate < acc_max_rate) & ~p["sat"].any(axis=1)
        gb = np.full((ts.shape[0], 3), np.nan)
        gb[ok] = quat.rotate(quat.conjugate(q[ok]), np.array([0.0, 0.0, 1.0]))
        G.append(gb[sel])
        A.append(counts[sel, :3])
        per_acc.append(sel)
    Gm, Am = np.vstack(G), np.vstack(A)
    if Gm.shape[0] < 20:
        raise DataError("fit_calibration", "too few low-motion samples to fit the accelerometer")

    def acc_lsq(g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # a_c = alpha + beta * g_j for every (j, c)
        alpha = np.zeros((3, 3))
        beta = np.zeros((3, 3))
        cost = np.zeros((3, 3))
        for j in range(3):
            M = np.column_stack([np.ones(g.shape[0]), g[:, j]])
            sol, *_ = np.linalg.lstsq(M, a, rcond=None)
            alpha[j], beta[j] = sol[0], sol[1]
            # residual in g units (divide counts by the slope) so channels compare fairly
            cost[j] = np.sum(((a - M @ sol) / np.where(sol[1] == 0, 1, sol[1])) ** 2, axis=0)
        return alpha, beta, cost

    # exclude samples whose measured specific-force magnitude is far from 1 g (linear accel)
    alpha, beta, cost_a = acc_lsq(Gm, Am)
    aperm, _asigns, acc_table = _best_signed_perm(cost_a, beta)
    for _ in range(2):
        ab = np.array([alpha[j, aperm[j]] for j in range(3)])
        asc = 1.0 / np.array([beta[j, aperm[j]] for j in range(3)])
        meas = (Am[:, list(aperm)] - ab) * asc
        dev = np.abs(np.linalg.norm(meas, axis=1) - 1.0)
        resid = np.linalg.norm(meas - Gm, axis=1)
        keep = (dev < acc_max_dev_g) & (resid < max(4 * np.median(resid), 0.01))
        alpha, beta, cost_a = acc_lsq(Gm[keep], Am[keep])
    ab = np.array([alpha[j, aperm[j]] for j in range(3)])
    asc = 1.0 / np.array([beta[j, aperm[j]] for j in range(3)])
    acc_channels = tuple(int(c) for c in aperm)
    say(f"accelerometer: channels {acc_channels}, scales {asc}, bias {ab}")

    biases = np.array([p["bias"] for p in prep if p["n_static"] >= 2])
    default_gb = biases.mean(axis=0)[list(perm)] if biases.size else np.asarray(base.gyro_bias)
    lo = np.asarray(base.gyro_clip_low)
    hi = np.asarray(base.gyro_clip_high)
    calib = Calibration(
        acc_channels=acc_channels,  # type: ignore[arg-type]
        acc_scale=tuple(float(s) for s in asc),  # type: ignore[arg-type]
        acc_bias=tuple(float(b) for b in ab),  # type: ignore[arg-type]
        gyro_channels=gyro_channels,  # type: ignore[arg-type]
        gyro_scale=tuple(float(s) for s in scales),  # type: ignore[arg-type]
        gyro_bias=tuple(float(b) for b in default_gb),  # type: ignore[arg-type]
        gyro_clip_low=tuple(float(v) for v in lo),  # type: ignore[arg-type]
        gyro_clip_high=tuple(float(v) for v in hi),  # type: ignore[arg-type]
        description=f"fitted against VICON on {len(prep)} set(s): "
        + ", ".join(os.path.basename(str(p["raw"].source)) for p in prep),
    )

    # per-set diagnostics with the final calibration
    sets = []
    for p, off, (y, x), sel in zip(prep, offsets, per, per_acc, strict=True):
        r = np.linalg.norm(y - x[:, list(perm)] * scales, axis=1)
        inl = r <= 4.0 * np.median(r) + 1e-12 if r.size else r.astype(bool)
        grms = float(np.sqrt(np.mean(r[inl] ** 2)) / window_s) if inl.any() else float("nan")
        q = quat.slerp(p["vts"], p["vq"], p["ts"][sel] + off)
        gb = quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, 1.0]))
        meas = calib.acc_from_counts(p["counts"][sel])
        arms = (
            float(np.sqrt(np.mean(np.sum((meas - gb) ** 2, axis=1)))) if sel.any() else float("nan")
        )
        sets.append(
            SetFit(
                source=str(p["raw"].source),
                clock_offset_s=float(off),
                static_samples=int(p["n_static"]),
                gyro_bias_counts=tuple(float(b) for b in p["bias"][list(perm)]),  # type: ignore[arg-type]
                gyro_windows=int(y.shape[0]),
                gyro_outliers=int((~inl).sum()),
                gyro_rms_rad_s=grms,
                acc_samples=int(sel.sum()),
                acc_rms_g=arms,
                saturated_samples=int(p["sat"].any(axis=1).sum()),
            )
        )
    return CalibrationFit(
        calibration=calib, sets=tuple(sets), gyro_perm_cost=gyro_table, acc_perm_cost=acc_table
    )


def fit_calibration(pairs: Sequence[tuple[RawImu, Vicon]], **options: object) -> Calibration:
    """Fit a :class:`Calibration` against VICON; see :func:`fit_calibration_detailed`."""
    return fit_calibration_detailed(pairs, **options).calibration  # type: ignore[arg-type]
