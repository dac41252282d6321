"""Synthetic webcam benchmark: rendering time of the camera frames with and without the
webcam effects, and what the effects amount to.

Builds the default 40 s rig (626 frames at 17 frames/s) with ``camera_preset="ideal"`` (no
effects, the historical frames, bit-identical) and with ``"webcam"`` (delay, misalignment,
motion blur, low-texture windows), alternating ``--repeat`` times in the same run so the ratio
is measured under the same machine load; also the IMU-only rig (``with_camera=False``). Prints
the motion-blur sub-render counts per frame, the blur length in pixels and the FAST corner
counts and ORB keypoints inside / outside the low-texture windows
(FAST at threshold 10 also fires on the dark stretches' noise; ORB's threshold-20 FAST
ranked by Harris does not).

    PYTHONPATH=. python benchmarks/bench_synthetic_camera.py [--seeds 0 1] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from core import quaternion as Q
from core.panorama.camera import PinholeCamera
from core.synthetic import _exposure_rotations, make_rig


def _time(fn) -> tuple[float, object]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()[0]:.2f}")
    fast = cv2.FastFeatureDetector_create()
    orb = cv2.ORB_create(nfeatures=1000)
    f_px = max(PinholeCamera().fx, PinholeCamera().fy)
    for seed in args.seeds:
        t_imu = min(_time(lambda s=seed: make_rig(s, with_camera=False, camera_preset="webcam"))[0]
                    for _ in range(3))
        ideal, webcam = [], []
        rig = None
        for _ in range(args.repeat):
            ideal.append(_time(lambda s=seed: make_rig(s, camera_preset="ideal"))[0])
            dt, rig = _time(lambda s=seed: make_rig(s, camera_preset="webcam"))
            webcam.append(dt)
        eff = rig.camera_effects
        k = len(rig.camera)
        print(f"seed {seed} ({rig.world_image}, {k} frames): IMU-only {t_imu:.3f} s; "
              f"ideal {min(ideal):.2f} s, webcam {min(webcam):.2f} s, "
              f"ratio {min(webcam) / min(ideal):.2f}")
        print(f"  delay {1e3 * eff.delay_s:.1f} ms (time_offset {1e3 * eff.time_offset_s:.1f} ms)"
              f", misalignment {eff.misalignment_deg:.2f} deg, exposure "
              f"{1e3 * eff.exposure_s:.1f} ms")
        t_mid = rig.camera.ts - rig.raw_imu.ts[0] - eff.delay_s
        subs = _exposure_rotations(rig.motion, t_mid, eff.exposure_s, rig.R_body_cam)
        n = np.array([s.shape[0] for s in subs])
        half = 0.5 * eff.exposure_s
        blur_px = f_px * Q.angle_between(rig.motion.quat(t_mid - half),
                                         rig.motion.quat(t_mid + half))
        print(f"  blur length px: median {np.median(blur_px):.1f}, p90 "
              f"{np.percentile(blur_px, 90):.1f}, max {blur_px.max():.1f}; sub-renders/frame: "
              f"mean {n.mean():.2f}, max {n.max()}")
        t = rig.camera.ts - rig.raw_imu.ts[0]
        gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in rig.camera.frames]
        corners = np.array([len(fast.detect(g)) for g in gray])
        orbs = np.array([len(orb.detect(g, None)) for g in gray])
        inside = np.zeros(k, bool)
        for a, b, kind, strength in eff.low_texture:
            m = (t > a) & (t < b)
            inside |= m
            print(f"  low texture {kind} {a:.1f}-{b:.1f} s (strength {strength:.2f}): "
                  f"{int(m.sum())} frames, median FAST corners {np.median(corners[m]):.0f}, "
                  f"ORB keypoints {np.median(orbs[m]):.0f}")
        print(f"  elsewhere: median FAST corners {np.median(corners[~inside]):.0f}, "
              f"ORB keypoints {np.median(orbs[~inside]):.0f}")


if __name__ == "__main__":
    main()
