"""Fit a calibration against VICON.

Builds recordings of a board whose channels are permuted, with mixed signs and off-datasheet
scales, and recovers that calibration from the IMU counts and VICON's orientations alone.

Shows: :class:`core.calibration.Calibration`, :func:`core.calibration.fit_calibration_detailed`,
:meth:`core.calibration.CalibrationFit.summary`, :meth:`core.calibration.Calibration.to_json`.

    PYTHONPATH=. python examples/01_fit_calibration.py [--sets 2] [--duration 20] [--out c.json]
"""

from __future__ import annotations

import argparse

import numpy as np

from core.calibration import Calibration, fit_calibration_detailed
from core.synthetic import make_rig

#: The board to recover: body axis <- raw channel, signed scales, biases in counts.
BOARD = Calibration(
    acc_channels=(2, 0, 1),
    acc_scale=(-0.0098, 0.0101, -0.0095),
    acc_bias=(505.0, -498.0, 512.0),
    gyro_channels=(5, 3, 4),
    gyro_scale=(0.0160, -0.0172, 0.0155),
    gyro_bias=(371.0, 380.0, 366.0),
)


def main(*, sets: int = 2, duration_s: float = 20.0, out: str | None = None) -> Calibration:
    """Fit the board's calibration from ``sets`` recordings; returns the fitted calibration."""
    rigs = [make_rig(seed, duration_s=duration_s, with_camera=False, calibration=BOARD,
                     vicon_clock_offset_s=0.05 * seed) for seed in range(sets)]
    fit = fit_calibration_detailed([(r.raw_imu, r.vicon) for r in rigs], progress=print)
    print(fit.summary())
    c = fit.calibration
    print(f"channels recovered: acc {c.acc_channels == BOARD.acc_channels}, "
          f"gyro {c.gyro_channels == BOARD.gyro_channels}")
    err = np.abs(np.asarray(c.gyro_scale) / np.asarray(BOARD.gyro_scale) - 1.0)
    print(f"largest gyro scale error: {100 * float(err.max()):.2f} %")
    if out is not None:
        c.to_json(out)
        print(f"wrote {out}")
    return c


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=2, help="number of recordings")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per recording")
    parser.add_argument("--out", default=None, help="write the calibration JSON here")
    args = parser.parse_args()
    main(sets=args.sets, duration_s=args.duration, out=args.out)
