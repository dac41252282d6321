"""Estimate the orientation and score it against VICON.

Runs plain gyro integration and the smoother (the default method) on the same calibrated
recording and compares their roll / pitch / yaw errors against VICON.

Shows: :func:`core.estimators.estimate`, :class:`core.estimators.EstimateResult`,
:func:`core.evaluation.evaluate_vicon`, :func:`core.evaluation.estimate_clock_offset`.

    PYTHONPATH=. python examples/02_estimate.py [--seed 0] [--duration 20] [--methods ...]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from core.calibration import calibrate
from core.estimators import ESTIMATORS, estimate
from core.evaluation import estimate_clock_offset, evaluate_vicon
from core.synthetic import make_rig


def main(
    *, seed: int = 0, duration_s: float = 20.0, methods: Sequence[str] = ("integrate", "smoother")
) -> dict[str, dict[str, float]]:
    """Estimate with each method; returns method -> {roll, pitch, yaw} MAE in degrees."""
    rig = make_rig(seed, duration_s=duration_s, with_camera=False)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    results: dict[str, dict[str, float]] = {}
    for method in methods:
        res = estimate(samples, method)
        # the clock offset is estimated from the rates, reported and (here) applied
        offset_s = estimate_clock_offset(res.ts, res.quat, rig.vicon)
        m = evaluate_vicon(res.ts, res.quat, rig.vicon, clock_offset=offset_s)
        results[method] = dict(m.mae_deg)
        print(f"{method:>10}: {res.seconds:6.2f} s, clock offset {1000 * offset_s:+5.1f} ms, MAE "
              + ", ".join(f"{k} {v:.2f} deg" for k, v in m.mae_deg.items()))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds")
    parser.add_argument("--methods", nargs="+", default=["integrate", "smoother"],
                        choices=sorted(ESTIMATORS))
    args = parser.parse_args()
    main(seed=args.seed, duration_s=args.duration, methods=args.methods)
