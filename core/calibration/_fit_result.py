"""What the VICON fit returns: the calibration and its per-recording diagnostics."""

from __future__ import annotations

from dataclasses import dataclass, field

from ._model import ACC_NOMINAL_SCALE, GYRO_NOMINAL_SCALE, Calibration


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
