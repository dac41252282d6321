"""Calibrate a raw recording.

Turns the synthetic rig's raw 10-bit ADC counts into body-frame rad/s and g, prints what the
calibration found (static start, gyro bias, saturation) and checks the result against the rig's
true angular velocity.

Shows: :func:`core.synthetic.make_rig`, :func:`core.calibration.calibrate`,
:meth:`core.calibration.CalibrationReport.summary`, :class:`core.data.ImuSamples`.

    PYTHONPATH=. python examples/00_calibrate.py [--seed 0] [--duration 20] [--saturation]
"""

from __future__ import annotations

import argparse

import numpy as np

from core.calibration import calibrate
from core.synthetic import make_rig


def main(*, seed: int = 0, duration_s: float = 20.0, saturation: bool = False) -> dict[str, float]:
    """Calibrate the rig's recording; returns the static period and the gyro error (rad/s)."""
    rig = make_rig(seed, duration_s=duration_s, with_camera=False, saturation=saturation)
    samples, report = calibrate(rig.raw_imu, rig.calibration)
    print(report.summary())

    # The gyro bias comes from the detected static start; compare with the true rates where
    # the gyro was not saturated (there the reading does not measure the rate at all).
    ok = ~samples.gyro_saturated.any(axis=1)
    err = samples.gyro[ok] - rig.truth_gyro[ok]
    rms = float(np.sqrt(np.mean(err**2)))
    print(f"static start: detected {report.static_samples} samples, true {rig.static_samples}")
    print(f"gyro RMS error vs truth: {rms:.4f} rad/s over {int(ok.sum())} unsaturated samples")
    return {
        "static_samples": float(report.static_samples),
        "true_static_samples": float(rig.static_samples),
        "gyro_rms_rad_s": rms,
        "saturated_fraction": report.saturated_fraction,
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds")
    parser.add_argument("--saturation", action="store_true", help="add a spin beyond the range")
    args = parser.parse_args()
    main(seed=args.seed, duration_s=args.duration, saturation=args.saturation)
