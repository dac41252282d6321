"""Camera-aided orientation benchmark on the synthetic webcam rig (several worlds and seeds).

For each rig (``make_rig(seed, world_image=w)``, ``camera_preset="webcam"``: 40 s, ~630
frames with motion blur, a camera delay, a small misalignment and low-texture stretches) it
prints, before (IMU-only smoother) and after ``refine_with_camera``:

* yaw and roll/pitch MAE against the truth (at the IMU samples) and against the rig's VICON
  (``core.evaluation.evaluate_vicon``, heading aligned over the first second);
* panorama PSNR against the world image (``core.panorama.quality``; 1024 x 512, ``mean``
  blend with exposure matching, global gain fitted) with the refined frame rotations, the
  IMU-only ones (no time offset, nominal camera) and the true camera rotations;
* the recovered time offset and camera rotation against the true ones;
* the refinement's wall and CPU time per stage and in total;

and, in the same run, OpenCV's ``cv2.Stitcher_create(cv2.Stitcher_PANORAMA)`` on an evenly
spaced subsample (default 30 frames) of the first rig as the vision-only anchor.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_vision.py \
        [--seeds 0 1] [--worlds st_fagans_interior_1k.jpg forest_slope_1k.jpg] \
        [--duration 40] [--anchor-frames 30]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import cv2
import numpy as np

from core import quaternion as Q
from core.calibration import calibrate
from core.data import Camera
from core.estimators import estimate
from core.evaluation import evaluate_vicon
from core.initial import initial_orientation
from core.panorama import Equirectangular, PinholeCamera, Stitcher, stitch
from core.panorama.pipeline import FrameOrientations, frame_orientations
from core.panorama.quality import masked_psnr, world_reference
from core.synthetic import load_world_image, make_rig
from core.vision import refine_with_camera


def _mae(q: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    e = np.degrees(Q.to_euler_zyx(q) - Q.to_euler_zyx(truth))
    e = (e + 180.0) % 360.0 - 180.0
    m = np.abs(e).mean(axis=0)
    return float(m[2]), float(max(m[0], m[1]))


def _psnr(camera: Camera, R: np.ndarray, world: np.ndarray, width: int) -> float:
    proj = Equirectangular(width)
    st = Stitcher(proj, PinholeCamera(), blend="mean", exposure="match")
    used = np.isfinite(R).all(axis=(1, 2))
    stitch(st, camera, FrameOrientations(R=np.where(used[:, None, None], R, np.nan),
                                         used=used))
    return masked_psnr(st.image(), world_reference(world, proj), fit_gain=True)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Q.to_rotvec(Q.from_matrix(R)))))


def run_rig(seed: int, world_name: str, duration: float, width: int) -> dict:
    rig = make_rig(seed, duration_s=duration, world_image=world_name)
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    q0 = initial_orientation(samples)
    imu = estimate(samples, "smoother", q0=q0).quat
    cam = rig.camera
    stages = {}
    cpu0 = time.process_time()
    res = refine_with_camera(samples, q0, imu, cam,
                             progress=lambda s, f: stages.setdefault(s, time.process_time()))
    cpu = time.process_time() - cpu0
    truth = Q.slerp(rig.truth.ts, rig.truth.quat, samples.ts)
    refined = res.refined_quat if res.refined_quat is not None else res.quat
    out = {"seed": seed, "world": world_name, "frames": len(cam),
           "mae_imu": _mae(imu, truth), "mae_ref": _mae(refined, truth),
           "accepted": res.accepted, "reason": res.reason, "report": res.report(),
           "stage_seconds": res.stage_seconds, "cpu_seconds": cpu}
    for name, q in (("vicon_imu", imu), ("vicon_ref", refined)):
        m = evaluate_vicon(samples.ts, q, rig.vicon)
        out[name] = (m.mae_deg["yaw"], max(m.mae_deg["roll"], m.mae_deg["pitch"]))
    out["offset_true_ms"] = rig.camera_time_offset_s * 1e3
    out["offset_est_ms"] = res.time_offset_s * 1e3
    out["rot_true_deg"] = _angle_deg(rig.R_body_cam)
    out["rot_err_deg"] = _angle_deg(res.R_body_cam @ rig.R_body_cam.T)
    world = load_world_image(world_name)
    R_imu = frame_orientations(cam.ts, samples.ts, imu, 0.0).R
    R_ref = res.frame_rotations(samples.ts, cam.ts) if res.accepted else R_imu
    R_true = rig.camera_rotations_at(cam.ts)
    out["psnr"] = {k: _psnr(cam, R, world, width)
                   for k, R in (("imu", R_imu), ("refined", R_ref), ("truth", R_true))}
    return out


def anchor(seed: int, world_name: str, duration: float, n: int) -> tuple[float, int]:
    """cv2.Stitcher (PANORAMA) on ``n`` frames, every 10th from the first (before the rig's
    first low-texture stretch: with a blank frame in the set the Stitcher aborts with a
    FLANN assertion): (seconds, status; -1 = OpenCV error)."""
    rig = make_rig(seed, duration_s=duration, world_image=world_name)
    idx = np.minimum(np.arange(n) * 10, len(rig.camera) - 1)
    imgs = [np.ascontiguousarray(rig.camera.frames[k][:, :, ::-1]) for k in idx]
    st = cv2.Stitcher_create(cv2.Stitcher_PANORAMA)
    t0 = time.perf_counter()
    try:
        status, _ = st.stitch(imgs)
    except cv2.error:  # e.g. too few features to match in some images
        status = -1
    return time.perf_counter() - t0, int(status)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--worlds", nargs="+",
                    default=["st_fagans_interior_1k.jpg", "forest_slope_1k.jpg"])
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--anchor-frames", type=int, default=30)
    args = ap.parse_args()
    print("load:", os.getloadavg())
    rows = []
    for seed, world in zip(args.seeds, args.worlds, strict=False):
        r = run_rig(seed, world, args.duration, args.width)
        rows.append(r)
        rep = r["report"]
        print(f"\nseed {seed} {world}: {r['frames']} frames, accepted={r['accepted']}")
        print(f"  reason: {r['reason']}")
        print(f"  yaw / roll-pitch MAE vs truth: IMU {r['mae_imu'][0]:.3f} / "
              f"{r['mae_imu'][1]:.3f} deg -> refined {r['mae_ref'][0]:.3f} / "
              f"{r['mae_ref'][1]:.3f} deg")
        print(f"  vs VICON: IMU {r['vicon_imu'][0]:.3f} / {r['vicon_imu'][1]:.3f} -> refined "
              f"{r['vicon_ref'][0]:.3f} / {r['vicon_ref'][1]:.3f} deg")
        p = r["psnr"]
        print(f"  panorama PSNR (gain fitted): IMU {p['imu']:.2f} dB, refined "
              f"{p['refined']:.2f} dB, true rotations {p['truth']:.2f} dB")
        print(f"  time offset: true {r['offset_true_ms']:.1f} ms, estimated "
              f"{r['offset_est_ms']:.1f} ms; camera rotation true {r['rot_true_deg']:.2f} deg, "
              f"estimated {rep['camera_rotation_deg']:.2f} deg, error {r['rot_err_deg']:.3f} deg")
        print(f"  pairs {rep['pairs']} (loops {rep['loop_closures']}), inliers median "
              f"{rep['inliers_median']:.0f}, residual median {rep['residual_median_deg']:.3f} deg, "
              f"frames used {rep['frames_used']} / skipped {rep['frames_skipped']}")
        st = ", ".join(f"{k} {v:.2f}" for k, v in r["stage_seconds"].items())
        print(f"  refine wall {rep['refine_seconds']:.2f} s ({st}); CPU {r['cpu_seconds']:.2f} s")
    if args.anchor_frames > 0 and rows:
        sec, status = anchor(args.seeds[0], args.worlds[0], args.duration, args.anchor_frames)
        per = rows[0]["report"]["refine_seconds"]
        print(f"\ncv2.Stitcher PANORAMA on {args.anchor_frames} frames: {sec:.1f} s (status "
              f"{status}); refine_with_camera on {rows[0]['frames']} frames: {per:.1f} s "
              f"({sec / per if per > 0 else math.nan:.1f}x the time for "
              f"{rows[0]['frames'] / args.anchor_frames:.0f}x the frames)")
    print("load:", os.getloadavg())


if __name__ == "__main__":
    main()
