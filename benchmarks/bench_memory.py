"""Memory benchmark: a 500k-sample IMU set and a 2000-frame camera set end to end, and the
size limits.

Each measured stage runs in its own child process (so one stage's peak does not hide the
next one's) and reports, per step, the wall time, the resident set size after the step and
the *peak* RSS during the step (Linux ``VmHWM``, reset before every step by writing ``5`` to
``/proc/self/clear_refs``; where that is not possible the process-wide ``ru_maxrss`` is
reported instead and marked ``(process peak)``).

Stages:

* ``imu``: synthetic rig of ``--samples`` IMU samples (100 Hz, VICON 100 Hz) written in the
  course layout (``imuRaw1.p`` (7, N) and ``viconRot1.p``, protocol-2 pickles), then
  ``load_imu`` -> ``load_vicon`` -> ``calibrate`` -> ``estimate(integrate)`` ->
  ``estimate(pgd, iters=--pgd-iters)`` -> ``evaluate_vicon``.
* ``camera``: ``--frames`` 240x320 RGB frames (17 Hz; random content, the memory does not
  depend on it) written as ``cam1.p`` (dict ``cam`` (H, W, 3, K) uint8, protocol 2 as the course
  files), then ``load_camera`` -> ``stitch_trajectory`` on a 1920x960 equirectangular
  panorama (orientation from a synthetic rig's ground truth) -> PNG encoding.
* ``limits``: the same files loaded with ``IMU_PANORAMA_MAX_IMU_SAMPLES``,
  ``IMU_PANORAMA_MAX_CAMERA_FRAMES`` and ``IMU_PANORAMA_MAX_FILE_BYTES`` set below their size:
  each must be refused with a ``SizeLimitError`` (message printed) and a small peak. The
  sample and frame limits are checked on each array's header before its data is read; as a
  reference, the same run loads ``cam1.p`` whole (limit lifted): what refusing it used to
  cost (the limit was checked only after the load). Before that change, refusing the
  2000-frame ``cam1.p`` at a 1000-frame limit took 4.5 s and 1.4 GB on a quiet machine (17.2 s
  and 1402 MB peak on a loaded one, same machine as the "after" figures in docs/inputs.md).

Usage::

    PYTHONPATH=. python benchmarks/bench_memory.py [--samples 500000] [--frames 2000]
        [--pgd-iters 5] [--stages imu,camera,limits] [--json out.json]

Exit status 0 when every stage ran, each peak stayed below ``--budget-gb`` (default 12 GB,
half of these 24 GB machines) and every over-limit input was refused; 1 otherwise.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

MB = 1024 * 1024


def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class Meter:
    """Records (step, seconds, rss MB, peak MB) rows."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def step(self, name: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        gc.collect()
        exact = _reset_peak()
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        dt = time.perf_counter() - t
        rss = (_status_kb("VmRSS") or 0) / 1024
        hwm = _status_kb("VmHWM") if exact else None
        peak = hwm / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        self.rows.append({"step": name, "seconds": round(dt, 2), "rss_mb": round(rss, 1),
                          "peak_mb": round(peak, 1), "exact_peak": bool(hwm)})
        print(f"  {name:<42s} {dt:8.2f} s   rss {rss:8.1f} MB   peak {peak:8.1f} MB"
              + ("" if hwm else " (process peak)"), flush=True)
        return out


# ------------------------------------------------------------------------------ preparation


def prepare(work: Path, n_samples: int, n_frames: int) -> None:
    """Write imuRaw1.p, viconRot1.p, cam1.p and traj.npz into ``work`` (not measured)."""
    import numpy as np

    from core.synthetic import make_rig, write_rig

    t = time.perf_counter()
    rig = make_rig(seed=0, duration_s=n_samples / 100.0, with_camera=False, vicon_dropouts=0)
    write_rig(rig, work, "1", force=True)
    for sub in ("imu", "vicon"):
        for p in (work / sub).iterdir():
            p.replace(work / p.name)
    n = len(rig.raw_imu.ts)
    del rig
    gc.collect()
    # camera: 17 Hz from 3 s into a rig long enough for all frames
    rate = 17.0
    cam_rig = make_rig(seed=1, duration_s=n_frames / rate + 6.0, with_camera=False)
    ts = cam_rig.raw_imu.ts[0] + 3.0 + np.arange(n_frames) / rate
    np.savez(work / "traj.npz", ts=cam_rig.truth.ts, quat=cam_rig.truth.quat)
    rng = np.random.default_rng(0)
    cam = rng.integers(0, 256, size=(240, 320, 3, n_frames), dtype=np.uint8)
    with open(work / "cam1.p", "wb") as f:
        pickle.dump({"cam": cam, "ts": ts[None, :]}, f, protocol=2)
    del cam
    sizes = {p.name: p.stat().st_size / MB for p in work.iterdir() if p.is_file()}
    print(f"prepared in {time.perf_counter() - t:.1f} s: {n} IMU samples; "
          + ", ".join(f"{k} {v:.0f} MB" for k, v in sorted(sizes.items())), flush=True)


# ------------------------------------------------------------------------------ stages


def stage_imu(work: Path, pgd_iters: int) -> dict[str, Any]:
    from core import io
    from core.calibration import calibrate, default_calibration
    from core.estimators import estimate
    from core.evaluation import evaluate_vicon

    m = Meter()
    base = (_status_kb("VmRSS") or 0) / 1024
    print(f"  (interpreter + imports: rss {base:.0f} MB)")
    raw = m.step("load_imu (imuRaw1.p)", io.load_imu, work / "imuRaw1.p")
    vicon = m.step("load_vicon (viconRot1.p)", io.load_vicon, work / "viconRot1.p")
    samples, _ = m.step("calibrate", calibrate, raw, default_calibration())
    integ = m.step("estimate integrate", estimate, samples, "integrate")
    pgd = m.step(f"estimate pgd ({pgd_iters} iterations)", estimate, samples, "pgd",
                 iters=pgd_iters)
    met = m.step("evaluate_vicon (pgd)", evaluate_vicon, pgd.ts, pgd.quat, vicon)
    del integ
    return {"stage": "imu", "n_samples": len(samples), "n_vicon": len(vicon),
            "pgd_iterations": pgd.iterations, "pgd_compile_s": round(pgd.compile_seconds, 2),
            "mae_deg": {k: round(v, 3) for k, v in met.mae_deg.items()}, "rows": m.rows}


def stage_camera(work: Path, width: int) -> dict[str, Any]:
    import cv2
    import numpy as np

    from core import io
    from core.data import Trajectory
    from core.panorama.pipeline import stitch_trajectory
    from core.panorama.projection import Equirectangular
    from core.panorama.stitcher import Stitcher

    m = Meter()
    z = np.load(work / "traj.npz")
    traj = Trajectory(z["ts"], z["quat"])
    cam = m.step("load_camera (cam1.p)", io.load_camera, work / "cam1.p")
    st = Stitcher(Equirectangular(width))
    _, report = m.step(f"stitch {len(cam)} frames ({width} wide)", stitch_trajectory, cam,
                       traj, st)
    img = st.image()
    png = m.step("PNG encode", lambda: cv2.imencode(".png", cv2.cvtColor(
        np.ascontiguousarray(img), cv2.COLOR_RGBA2BGRA))[1])
    return {"stage": "camera", "n_frames": len(cam), "frame_shape": list(cam.frames.shape[1:]),
            "frames_added": st.frames_added, "coverage": round(st.coverage, 4),
            "png_mb": round(png.nbytes / MB, 1), "report": report.to_dict(), "rows": m.rows}


def stage_limits(work: Path, n_samples: int, n_frames: int) -> dict[str, Any]:
    from core import io
    from core.errors import SizeLimitError

    cases = [
        ("IMU samples", io.load_imu, "imuRaw1.p", io.MAX_IMU_SAMPLES_ENV, n_samples // 5),
        ("VICON samples", io.load_vicon, "viconRot1.p", io.MAX_IMU_SAMPLES_ENV, n_samples // 5),
        ("camera frames", io.load_camera, "cam1.p", io.MAX_CAMERA_FRAMES_ENV, n_frames // 2),
        ("file bytes (IMU)", io.load_imu, "imuRaw1.p", io.MAX_FILE_BYTES_ENV,
         (work / "imuRaw1.p").stat().st_size // 2),
        ("file bytes (camera)", io.load_camera, "cam1.p", io.MAX_FILE_BYTES_ENV,
         (work / "cam1.p").stat().st_size // 2),
    ]
    m = Meter()
    results = []
    for what, fn, name, env, limit in cases:
        saved = os.environ.get(env)
        os.environ[env] = str(limit)

        def attempt(fn: Any = fn, name: str = name) -> str | None:
            try:
                fn(work / name)
            except SizeLimitError as err:
                return str(err)
            return None

        try:
            msg = m.step(f"{what} over {env}={limit}", attempt)
        finally:
            if saved is None:
                os.environ.pop(env)
            else:
                os.environ[env] = saved
        print(f"    -> {msg if msg else 'NOT REFUSED'}")
        results.append({"what": what, "env": env, "limit": limit, "refused": msg is not None,
                        "message": msg, "peak_mb": m.rows[-1]["peak_mb"],
                        "seconds": m.rows[-1]["seconds"]})
    refusal = next(r for r in results if r["what"] == "camera frames")
    cam = m.step("reference: load_camera (cam1.p) whole", io.load_camera, work / "cam1.p")
    full = m.rows[-1]
    print(f"  refusing cam1.p ({len(cam)} frames) at a {n_frames // 2}-frame limit: "
          f"{refusal['seconds']:.2f} s, peak {refusal['peak_mb']:.0f} MB; loading it whole "
          f"(what refusing cost when the limit was checked after the load): "
          f"{full['seconds']:.2f} s, peak {full['peak_mb']:.0f} MB")
    del cam
    return {"stage": "limits", "cases": results, "rows": m.rows,
            "camera_refusal": {"seconds": refusal["seconds"], "peak_mb": refusal["peak_mb"],
                               "full_load_seconds": full["seconds"],
                               "full_load_peak_mb": full["peak_mb"]}}


# ------------------------------------------------------------------------------ driver


def _child(args: argparse.Namespace) -> int:
    work = Path(args.work)
    if args.child == "imu":
        out = stage_imu(work, args.pgd_iters)
    elif args.child == "camera":
        out = stage_camera(work, args.width)
    else:
        out = stage_limits(work, args.samples, args.frames)
    # ru_maxrss survives fork + exec on Linux (it would report the parent's preparation), so
    # the stage peak is the largest per-step peak; only without VmHWM fall back to ru_maxrss.
    rows = out["rows"]
    out["process_peak_mb"] = max(r["peak_mb"] for r in rows) if all(
        r["exact_peak"] for r in rows) else round(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    Path(args.result).write_text(json.dumps(out))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=500_000)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--pgd-iters", type=int, default=5)
    ap.add_argument("--width", type=int, default=1920, help="panorama width, pixels")
    ap.add_argument("--stages", default="imu,camera,limits")
    ap.add_argument("--budget-gb", type=float, default=12.0)
    ap.add_argument("--json", help="write the results here (refuses to overwrite)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)
    if args.json and Path(args.json).exists():
        print(f"{args.json}: exists; refusing to overwrite", file=sys.stderr)
        return 2
    stages = [s for s in args.stages.split(",") if s]
    results: list[dict[str, Any]] = []
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as d:
        work = Path(d)
        prepare(work, args.samples, args.frames)
        for stage in stages:
            print(f"[{stage}]", flush=True)
            res_path = work / f"{stage}.json"
            cmd = [sys.executable, __file__, "--child", stage, "--work", str(work),
                   "--result", str(res_path), "--samples", str(args.samples),
                   "--frames", str(args.frames), "--pgd-iters", str(args.pgd_iters),
                   "--width", str(args.width)]
            env = dict(os.environ, PYTHONPATH=str(REPO))
            rc = subprocess.call(cmd, env=env, timeout=1800)
            if rc != 0 or not res_path.exists():
                print(f"  stage {stage} failed (exit {rc})")
                ok = False
                continue
            res = json.loads(res_path.read_text())
            results.append(res)
            print(f"  stage peak {res['process_peak_mb']:.0f} MB")
            if res["process_peak_mb"] > args.budget_gb * 1024:
                print(f"  over the {args.budget_gb} GB budget")
                ok = False
            if stage == "limits" and not all(c["refused"] for c in res["cases"]):
                ok = False
    print("\nsummary (peak RSS per stage, MB):")
    for res in results:
        print(f"  {res['stage']:<8s} {res['process_peak_mb']:8.0f}")
    if args.json:
        from core.io import atomic_write_bytes

        atomic_write_bytes(args.json, json.dumps({"args": vars(args), "results": results},
                                                 indent=1).encode())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
