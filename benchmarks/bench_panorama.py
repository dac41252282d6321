"""Panorama stitching benchmark: throughput, memory and quality on the synthetic rig.

Prints, for 1920x960 panoramas from 320x240 frames (default 1700 frames, the synthetic rig's
motion at 17 frames/s) and for both blends and both projections: stitch seconds, frames/s,
peak memory beyond the loaded input, and the coverage-masked PSNR against the world image with
the true rotations (noise-free frames, and frames with the default exposure jitter and noise).
A plain vectorised numpy forward splat (nearest pixel) runs on the same frames as a reference,
so the speed-up is a ratio measured under the same machine load (printed with ``uptime``).

    PYTHONPATH=. python benchmarks/bench_panorama.py [--frames 1700] [--width 1920]
"""

from __future__ import annotations

import argparse
import math
import os
import time
import tracemalloc

import cv2
import numpy as np

from core import quaternion as Q
from core.data import Camera
from core.panorama import (
    Cylindrical,
    Equirectangular,
    PinholeCamera,
    Stitcher,
    frame_orientations,
    render_camera_frames,
    stitch,
)
from core.panorama.pipeline import rotations_from_matrices
from core.panorama.quality import masked_psnr, world_reference
from core.synthetic import load_world_image, make_rig


def _peak_mb(proj, blend: str, cam: Camera, ori, n: int) -> float:
    """Peak numpy memory (tracemalloc) of stitching the first ``n`` frames, MB: the stitcher's
    panorama, accumulators, scratch buffers and temporaries (the input is not counted)."""
    idx = np.zeros(len(cam), bool)
    idx[:n] = ori.used[:n]
    sub = type(ori)(R=ori.R, used=idx)
    tracemalloc.start()
    tracemalloc.reset_peak()
    st = Stitcher(proj, blend=blend)
    stitch(st, cam, sub)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def splat_baseline(frames: np.ndarray, R: np.ndarray, width: int) -> float:
    """Frames/s of a plain vectorised numpy forward splat (nearest panorama pixel)."""
    h = width // 2
    pano = np.zeros((h, width, 3), np.uint8)
    rays = PinholeCamera(frames.shape[2], frames.shape[1]).rays().reshape(-1, 3)
    rays = rays.astype(np.float32)
    t = time.perf_counter()
    for k in range(frames.shape[0]):
        d = rays @ R[k].T.astype(np.float32)
        lon = np.arctan2(d[:, 1], d[:, 0])
        lat = np.arcsin(np.clip(d[:, 2], -1.0, 1.0))
        c = ((0.5 - lon / (2 * np.pi)) * width).astype(np.int32) % width
        r = np.clip(((0.5 - lat / np.pi) * h).astype(np.int32), 0, h - 1)
        pano[r, c] = frames[k].reshape(-1, 3)
    return frames.shape[0] / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1700)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--baseline-frames", type=int, default=400)
    args = ap.parse_args()

    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} "
          f"{os.getloadavg()[2]:.2f} on {os.cpu_count()} cores; cv2 threads "
          f"{cv2.getNumThreads()}")
    rate = 17.0
    duration = args.frames / rate + 3.5
    rig = make_rig(seed=0, with_camera=False, duration_s=duration)
    cam_ts = rig.truth.ts[0] + 3.0 + np.arange(args.frames) / rate
    ori = frame_orientations(cam_ts, rig.truth.ts, rig.truth.quat)
    world = load_world_image()
    t = time.perf_counter()
    clean = render_camera_frames(world, ori.R, noise_std=0.0, exposure_jitter=0.0)
    noisy_store = np.empty((*clean.shape[1:], args.frames), np.uint8)  # course layout
    noisy = render_camera_frames(world, ori.R, rng=1, out=np.moveaxis(noisy_store, -1, 0))
    print(f"rendered 2 x {args.frames} frames 320x240 in {time.perf_counter() - t:.1f} s "
          f"(input {clean.nbytes / 2**20:.0f} MB per set)")

    n_b = min(args.baseline_frames, args.frames)
    c0 = time.process_time()
    base = splat_baseline(clean[:n_b], ori.R[:n_b], args.width)
    base_cpu = n_b / (time.process_time() - c0)
    print(f"numpy forward splat baseline: {base:.0f} frames/s wall, {base_cpu:.0f} per CPU "
          f"second ({n_b} frames)")

    print(f"\n{'projection':12s} {'blend':5s} {'frames':>6s} {'stitch s':>8s} {'frames/s':>8s} "
          f"{'x splat':>7s} {'cpu f/s':>7s} {'MB@200':>6s} {'MB@all':>6s} {'coverage':>8s} "
          f"{'PSNR clean':>10s} {'PSNR noisy':>10s} {'fps course':>10s}")
    for proj in (Equirectangular(args.width), Cylindrical(args.width)):
        gt = world_reference(world, proj)
        for blend in ("last", "mean"):
            st = Stitcher(proj, blend=blend)
            cam = Camera("bench", cam_ts, clean)
            c0 = time.process_time()
            rep = stitch(st, cam, ori)
            cpu_fps = rep.frames_used / (time.process_time() - c0)
            psnr_clean = masked_psnr(st.image(), gt)
            mem = [_peak_mb(proj, blend, cam, ori, n) for n in (200, args.frames)]
            st2 = Stitcher(proj, blend=blend)
            rep2 = stitch(st2, Camera("bench", cam_ts, noisy), ori)
            psnr_noisy = masked_psnr(st2.image(), gt)
            print(f"{proj.name:12s} {blend:5s} {rep.frames_used:6d} {rep.stitch_seconds:8.2f} "
                  f"{rep.frames_per_second:8.0f} {rep.frames_per_second / base:7.2f} "
                  f"{cpu_fps:7.0f} {mem[0]:6.1f} {mem[1]:6.1f} {rep.coverage:8.3f} "
                  f"{psnr_clean:10.2f} {psnr_noisy:10.2f} {rep2.frames_per_second:10.0f}")
    # exposure matching on the noisy frames (PSNR also after one global gain: the matched
    # panorama keeps the first frame's exposure)
    for blend in ("last", "mean"):
        st = Stitcher(Equirectangular(args.width), blend=blend, exposure="match")
        rep = stitch(st, Camera("bench", cam_ts, noisy), ori)
        img = st.image()
        gt = world_reference(world, st.projection)
        print(f"exposure match, spherical {blend}, noisy frames: PSNR "
              f"{masked_psnr(img, gt):.2f} dB, {masked_psnr(img, gt, fit_gain=True):.2f} dB "
              f"after a global gain; {rep.frames_per_second:.0f} frames/s")
    # a rotation error of a few degrees lowers PSNR clearly
    proj = Equirectangular(args.width)
    gt = world_reference(world, proj)
    err = Q.to_matrix(Q.from_rotvec(np.array([0.0, 0.0, math.radians(3.0)])))
    st = Stitcher(proj)
    for k in range(args.frames):
        st.add(clean[k], ori.R[k] @ err)
    print(f"\nPSNR with a 3 deg yaw error (spherical, last): {masked_psnr(st.image(), gt):.2f} dB")
    # the quality figure: the embedded rig stitched with its own VICON rotations
    rig0 = make_rig(seed=0, camera_preset="ideal")  # VICON rotations at the true frame times
    cam0 = rig0.camera
    ori_v = rotations_from_matrices(cam0.ts, rig0.vicon.ts, rig0.vicon.rots)
    ori_t = frame_orientations(cam0.ts, rig0.truth.ts, rig0.truth.quat)
    clean0 = render_camera_frames(world, ori_t.R, noise_std=0.0, exposure_jitter=0.0)
    print(f"\nembedded rig (seed 0, {len(cam0)} frames) with its VICON rotations "
          f"({ori_v.n_used} frames inside VICON's range), spherical 1920x960, PSNR dB "
          "(after one global gain):")
    for name, frames in (("noise-free frames", clean0), ("the rig's frames", cam0.frames)):
        row = []
        for blend, exposure in (("last", "none"), ("mean", "none"), ("mean", "match")):
            st = Stitcher(proj, blend=blend, exposure=exposure)
            stitch(st, Camera("rig", cam0.ts, frames), ori_v)
            img = st.image()
            row.append(f"{blend}/{exposure} {masked_psnr(img, gt):.2f} "
                       f"({masked_psnr(img, gt, fit_gain=True):.2f})")
        print(f"  {name:18s} " + "   ".join(row))
    print("'fps course' = frames read from the course's (H, W, 3, K) layout (block transposed);"
          " 'cpu f/s' = frames per CPU second of this process (all threads); MB@n = peak numpy "
          "memory of the stitcher over the first n frames")
    print(f"load at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
