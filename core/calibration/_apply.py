"""Calibration of one recording: raw counts -> calibrated body-frame samples and a report."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.data import ImuSamples, RawImu
from core.errors import DataError

from ._model import YAW_NOTE, Calibration, default_calibration, nominal_calibration
from ._saturation import SaturationRun, _runs, detect_saturation
from ._static import detect_static_period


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


def _static_samples(source: str, ts: np.ndarray, gcounts: np.ndarray, static: str | int) -> int:
    """Length of the static period in samples, from the ``static`` option of :func:`calibrate`."""
    if static == "auto":
        return detect_static_period(ts, gcounts)
    if static in ("none", None):
        return 0
    try:
        n_static = int(static)
    except (TypeError, ValueError) as err:
        raise DataError(source, f"static must be 'auto' or a sample count: {static!r}") from err
    if not 0 <= n_static <= gcounts.shape[0]:
        raise DataError(source, f"static period {n_static} outside 0..{gcounts.shape[0]}")
    return n_static


def _acc_bias_counts(
    source: str, counts: np.ndarray, calib: Calibration, n_static: int, acc_bias: str
) -> tuple[np.ndarray, str]:
    """Accelerometer bias (counts, body order) and where it came from (``acc_bias`` option)."""
    if acc_bias == "calibration":
        return np.asarray(calib.acc_bias), "calibration"
    if acc_bias == "static":
        if n_static < 2:
            raise DataError(source, "no static period to re-estimate the accelerometer bias")
        mean = calib.acc_counts(counts[:n_static]).mean(axis=0)
        return mean - np.array([0.0, 0.0, 1.0]) / np.asarray(calib.acc_scale), (
            "static period (level assumed)"
        )
    raise DataError(source, f"acc_bias must be 'calibration' or 'static': {acc_bias!r}")


def _saturation_runs(
    sat: np.ndarray, gcounts: np.ndarray, calib: Calibration, t: np.ndarray
) -> list[SaturationRun]:
    """The runs of the (N, 3) saturation mask, sorted by start; ``t`` in s from the start."""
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
    return runs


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
    n_static = _static_samples(raw.source, ts, gcounts, static)
    if n_static >= 2:
        gb = gcounts[:n_static].mean(axis=0)
        gb_src = "static period"
    else:
        gb = np.asarray(calib.gyro_bias)
        gb_src = "calibration default"
    ab, ab_src = _acc_bias_counts(raw.source, counts, calib, n_static, acc_bias)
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
    runs = _saturation_runs(sat, gcounts, calib, t)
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
