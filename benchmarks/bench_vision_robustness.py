"""Robustness of the camera-aided estimate on synthetic recordings unlike the development rig.

``core.vision`` was developed on ``make_rig(camera_preset="webcam")`` (17 Hz pinhole
60 x 45 deg, 400-degree sweep, delay 20-60 ms, misalignment 1-2 deg). The product is judged on
recordings we do not have: other scenes, other cameras. This script builds a matrix of rigs
that differ from it along one or two axes each (every world image, camera delay -100..+200 ms,
misalignment 0.5-3 deg, 10 and 30 Hz, a wide pinhole and an angular camera, a 180-degree sweep
that never closes the loop, a gyro-saturating spin, strong exposure jitter) and scores each
IMU-only (default smoother) vs camera-aided (``core.vision.camera_aided_estimate``, what the
CLI runs):

* yaw and roll/pitch MAE against the rig's VICON (``core.evaluation.evaluate_vicon`` with the
  clock offset from ``estimate_clock_offset``, as ``app/cli/estimate.py`` does) and against the
  truth at the IMU samples;
* the recovered time offset and camera rotation against ``rig.camera_time_offset_s`` /
  ``rig.R_body_cam``; accepted + reason; refine seconds;
* panorama PSNR (1024 x 512 equirectangular, ``Stitcher(blend="mean", exposure="match")``,
  ``masked_psnr(..., fit_gain=True)`` against ``world_reference``) with the IMU-only and the
  camera-aided frame orientations (``CameraAidedEstimate.frame_orientations``) and with the
  true camera orientation (``rig.camera_trajectory()``: the frames placed at the correct
  camera time, the "VICON placement" reference).

Targets (issue 10): with the camera, yaw MAE vs VICON <= 2 deg, roll/pitch <= 0.35 deg,
PSNR >= truth-placed - 6 dB, and never worse than IMU-only (yaw, roll/pitch: +0.05 deg
tolerance; PSNR: -0.2 dB). ``make_rig`` renders only its 320x240 60 x 45 deg pinhole, so the
camera-model and exposure-jitter cases re-render the rig's frames here with
``core.panorama.render.render_camera_frames`` (same effects: delay, misalignment, motion blur,
low-texture windows) and pass the model to the refinement and the stitcher.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_vision_robustness.py \
        [--cases dev world_night ...] [--duration 25] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from core import quaternion as Q
from core.calibration import calibrate
from core.data import Camera
from core.evaluation import estimate_clock_offset, evaluate_vicon
from core.initial import initial_orientation
from core.panorama import Equirectangular, Stitcher, stitch
from core.panorama.camera import AngularCamera, PinholeCamera
from core.panorama.pipeline import FrameOrientations, frame_orientations
from core.panorama.quality import masked_psnr, world_reference
from core.panorama.render import render_camera_frames
from core.rates import trusted_gyro_samples
from core.synthetic import _exposure_rotations, list_world_images, load_world_image, make_rig
from core.vision import camera_aided_estimate

YAW_TARGET_DEG = 2.0
RP_TARGET_DEG = 0.35
PSNR_GAP_DB = 6.0
WORSE_TOL_DEG = 0.05
WORSE_TOL_DB = 0.2


@dataclass(frozen=True)
class Case:
    """One synthetic recording: ``make_rig`` keywords plus an optional re-render."""

    name: str
    world: str
    seed: int = 0
    rig: dict = field(default_factory=dict)
    camera_model: PinholeCamera | AngularCamera | None = None  # None = make_rig's pinhole
    exposure_jitter: float | None = None  # None = make_rig's render (0.05)

    def describe(self) -> str:
        bits = [self.world.replace("_1k.jpg", "")]
        bits += [f"{k}={v}" for k, v in self.rig.items() if k != "duration_s"]
        if self.camera_model is not None:
            c = self.camera_model
            bits.append(f"{c.model} {c.hfov_deg:.0f}x{c.vfov_deg:.0f}")
        if self.exposure_jitter is not None:
            bits.append(f"exposure_jitter={self.exposure_jitter}")
        return " ".join(bits)


def cases(duration: float) -> list[Case]:
    """The matrix: one axis (or two) away from the development rig per case; every world."""
    w = list_world_images()
    d = {"duration_s": duration}
    return [
        Case("dev", "st_fagans_interior_1k.jpg", 0, dict(d)),  # control: the dev rig, shorter
        Case("delay_m100", "dikhololo_night_1k.jpg", 1,
             d | {"camera_delay_s": -0.100, "camera_misalignment_deg": 0.5}),
        Case("delay_p150", "empty_warehouse_01_1k.jpg", 2,
             d | {"camera_delay_s": 0.150, "camera_misalignment_deg": 3.0}),
        Case("delay_p200", "kiara_1_dawn_1k.jpg", 3, d | {"camera_delay_s": 0.200}),
        Case("rate_10hz", "lebombo_1k.jpg", 4, d | {"camera_rate_hz": 10.0}),
        Case("rate_30hz", "potsdamer_platz_1k.jpg", 5,
             d | {"camera_rate_hz": 30.0, "camera_misalignment_deg": 3.0}),
        Case("wide_pinhole", "rooitou_park_1k.jpg", 6, dict(d),
             camera_model=PinholeCamera(320, 240, 90.0, 70.0)),
        Case("angular_cam", "studio_small_03_1k.jpg", 7, d | {"camera_delay_s": 0.080},
             camera_model=AngularCamera(320, 240, 50.0, 38.0)),
        Case("slow_sweep180", "venice_sunset_1k.jpg", 8, d | {"yaw_sweep_deg": 180.0}),
        Case("saturation", "forest_slope_1k.jpg", 9, d | {"saturation": True}),
        Case("exposure_jitter", w[0], 10, d | {"camera_delay_s": 0.050},
             exposure_jitter=0.3),
    ]


def render_frames(rig, world: str, model, exposure_jitter: float, seed: int,
                  rate_hz: float, start_s: float = 3.0) -> Camera:
    """The rig's camera re-rendered through ``model`` (as make_rig does: stamps jittered +-3
    ms, exposure middle at IMU time stamp - delay, misalignment, motion blur, low texture)."""
    eff = rig.camera_effects
    t0 = float(rig.raw_imu.ts[0])
    duration = float(rig.raw_imu.ts[-1] - t0)
    rng = np.random.default_rng(seed + 555)
    tc = np.arange(start_s, duration - 0.2, 1.0 / rate_hz)
    tc = tc + rng.uniform(-0.003, 0.003, tc.shape[0])
    t_mid = tc - eff.delay_s
    R_bc = eff.R_body_cam
    Rc = Q.to_matrix(rig.motion.quat(t_mid)) @ R_bc
    sub = _exposure_rotations(rig.motion, t_mid, eff.exposure_s, R_bc) \
        if eff.exposure_s > 0 else None
    lv = eff.levels(tc)
    low = bool(eff.low_texture)
    frames = render_camera_frames(
        load_world_image(world), Rc, camera=model, rng=np.random.default_rng(seed + 7919),
        exposure_jitter=exposure_jitter, exposure_R=sub,
        gain=lv["gain"] if low else None, defocus_px=lv["defocus_px"] if low else None,
        noise_scale=lv["noise_scale"] if low else None)
    return Camera(source=f"synthetic(seed={seed})/cam-rerendered", ts=t0 + tc, frames=frames)


def _mae_truth(q: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    e = np.degrees(Q.to_euler_zyx(q) - Q.to_euler_zyx(truth))
    e = (e + 180.0) % 360.0 - 180.0
    m = np.abs(e).mean(axis=0)
    return float(m[2]), float(max(m[0], m[1]))


def _psnr(camera: Camera, ori: FrameOrientations, model, world: np.ndarray,
          width: int) -> float:
    proj = Equirectangular(width)
    st = Stitcher(proj, model, blend="mean", exposure="match")
    R = np.where(ori.used[:, None, None], ori.R, np.nan)
    stitch(st, camera, FrameOrientations(R=R, used=ori.used))
    return masked_psnr(st.image(), world_reference(world, proj), fit_gain=True)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Q.to_rotvec(Q.from_matrix(R[None]))[0])))


def run_case(c: Case, width: int) -> dict:
    t_start = time.perf_counter()
    needs_render = c.camera_model is not None or c.exposure_jitter is not None
    rig = make_rig(c.seed, world_image=c.world, with_camera=not needs_render, **c.rig)
    model = c.camera_model if c.camera_model is not None else PinholeCamera()
    if needs_render:
        cam = render_frames(rig, c.world, model,
                            0.05 if c.exposure_jitter is None else c.exposure_jitter, c.seed,
                            c.rig.get("camera_rate_hz", 17.0))
    else:
        cam = rig.camera
    t_rig = time.perf_counter() - t_start
    samples, _ = calibrate(rig.raw_imu, rig.calibration)
    q0 = initial_orientation(samples)
    t1 = time.perf_counter()
    cae = camera_aided_estimate(samples, cam, q0=q0, camera_model=model)
    t_est = time.perf_counter() - t1
    ref = cae.refinement
    imu_q, cam_q = cae.imu_only.quat, cae.result.quat
    # the camera-aided trajectory as if the guard had accepted it (diagnosis only)
    forced_q = ref.refined_quat if ref.refined_quat is not None else cam_q
    try:
        off = estimate_clock_offset(samples.ts, samples.gyro, rig.vicon,
                                    valid=trusted_gyro_samples(samples.gyro_saturated,
                                                               len(samples)))
    except Exception:  # noqa: BLE001 - as the CLI: fall back to 0
        off = 0.0
    off = off if math.isfinite(off) else 0.0
    vic = {}
    for k, q in (("imu", imu_q), ("cam", cam_q), ("forced", forced_q)):
        m = evaluate_vicon(samples.ts, q, rig.vicon, clock_offset=off)
        vic[k] = (m.mae_deg["yaw"], max(m.mae_deg["roll"], m.mae_deg["pitch"]))
    truth = Q.slerp(rig.truth.ts, rig.truth.quat, samples.ts)
    tru = {k: _mae_truth(q, truth) for k, q in (("imu", imu_q), ("cam", cam_q),
                                                 ("forced", forced_q))}
    world = load_world_image(c.world)
    ctraj = rig.camera_trajectory()
    ori_true = frame_orientations(cam.ts, ctraj.ts, ctraj.quat, 0.0)
    ori_imu = frame_orientations(cam.ts, samples.ts, imu_q, 0.0)
    ori_cam = cae.frame_orientations(cam.ts)
    t2 = time.perf_counter()
    psnr = {"imu": _psnr(cam, ori_imu, model, world, width),
            "cam": _psnr(cam, ori_cam, model, world, width),
            "truth": _psnr(cam, ori_true, model, world, width)}
    t_pano = time.perf_counter() - t2
    rep = ref.report()
    out = {
        "case": c.name, "describe": c.describe(), "frames": len(cam),
        "vicon_clock_offset_s": off, "vicon": vic, "truth": tru, "psnr": psnr,
        "offset_true_ms": rig.camera_time_offset_s * 1e3,
        "offset_est_ms": ref.time_offset_s * 1e3,
        "rot_true_deg": _angle_deg(rig.R_body_cam),
        "rot_est_deg": ref.camera_rotation_deg,
        "rot_err_deg": _angle_deg(ref.R_body_cam @ rig.R_body_cam.T),
        "accepted": ref.accepted, "reason": ref.reason, "report": rep,
        "stage_seconds": ref.stage_seconds, "guard": ref.guard,
        "seconds": {"rig": t_rig, "estimate": t_est, "refine": ref.refine_seconds,
                    "panoramas": t_pano},
    }
    out["misses"] = misses(out)
    return out


def misses(r: dict) -> list[str]:
    """The targets this case misses (empty = all met)."""
    out = []
    yi, rpi = r["vicon"]["imu"]
    yc, rpc = r["vicon"]["cam"]
    if not r["accepted"]:
        out.append("rejected")
    if yc > YAW_TARGET_DEG:
        out.append(f"yaw {yc:.2f}>{YAW_TARGET_DEG}")
    if rpc > RP_TARGET_DEG:
        out.append(f"rp {rpc:.2f}>{RP_TARGET_DEG}")
    p = r["psnr"]
    if p["cam"] < p["truth"] - PSNR_GAP_DB:
        out.append(f"psnr {p['cam']:.1f}<{p['truth'] - PSNR_GAP_DB:.1f}")
    if yc > yi + WORSE_TOL_DEG or rpc > rpi + WORSE_TOL_DEG or p["cam"] < p["imu"] - WORSE_TOL_DB:
        out.append("worse than IMU-only")
    return out


HEADER = (f"{'case':15s} {'frm':>4s} | {'yaw V imu>cam':>13s} {'rp V imu>cam':>12s} | "
          f"{'yaw T':>5s} {'rp T':>5s} | {'off true/est ms':>15s} | {'rot t/e/err':>14s} | "
          f"{'PSNR imu/cam/true':>17s} | acc {'ref s':>5s} | misses")


def row(r: dict) -> str:
    vi, vc, tc = r["vicon"]["imu"], r["vicon"]["cam"], r["truth"]["cam"]
    p = r["psnr"]
    return (f"{r['case']:15s} {r['frames']:4d} | {vi[0]:5.2f}>{vc[0]:6.2f} "
            f"{vi[1]:5.2f}>{vc[1]:5.2f} | {tc[0]:5.2f} {tc[1]:5.2f} | "
            f"{r['offset_true_ms']:+6.0f}/{r['offset_est_ms']:+7.1f} | "
            f"{r['rot_true_deg']:4.2f}/{r['rot_est_deg']:4.2f}/{r['rot_err_deg']:4.2f} | "
            f"{p['imu']:5.1f}/{p['cam']:5.1f}/{p['truth']:5.1f} | "
            f"{'Y' if r['accepted'] else 'N':3s} {r['seconds']['refine']:5.1f} | "
            f"{', '.join(r['misses']) or 'ok'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=25.0)
    ap.add_argument("--cases", nargs="+", default=None, help="case names (default: all)")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--json", default=None, help="write the full results here")
    args = ap.parse_args()
    matrix = [c for c in cases(args.duration) if args.cases is None or c.name in args.cases]
    print("load:", " ".join(f"{x:.1f}" for x in os.getloadavg()), flush=True)
    for c in matrix:
        print(f"  {c.name}: {c.describe()}")
    print("\nV = vs VICON (deg), T = camera-aided vs truth (deg), rot = camera rotation "
          "true / estimated / error (deg), PSNR dB (gain fitted)")
    print(HEADER, flush=True)
    t0 = time.perf_counter()
    results = []
    for c in matrix:
        r = run_case(c, args.width)
        results.append(r)
        print(row(r), flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1, default=float)
    print(f"\nwall {time.perf_counter() - t0:.0f} s; load:",
          " ".join(f"{x:.1f}" for x in os.getloadavg()))
    print("\nreasons:")
    for r in results:
        print(f"  {r['case']}: {'accepted' if r['accepted'] else 'REJECTED'}: {r['reason']} "
              f"(VICON clock offset used: {r['vicon_clock_offset_s'] * 1e3:+.0f} ms, true 0)")
    bad = [r for r in results if r["misses"]]
    print(f"\n{len(bad)} of {len(results)} cases miss a target "
          f"(yaw<={YAW_TARGET_DEG}, rp<={RP_TARGET_DEG} vs VICON, PSNR within {PSNR_GAP_DB} dB "
          "of truth-placed, never worse than IMU-only):")
    for r in bad:
        print(f"  {r['case']} ({r['describe']}): {', '.join(r['misses'])}")


if __name__ == "__main__":
    main()
