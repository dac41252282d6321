"""Accuracy benchmark: roll/pitch/yaw MAE vs VICON for each estimator with default settings.

Runs the given methods (default: ``integrate`` and ``pgd``) on the shared ECE276A sets 1-6
(skipped with a message if absent) and on the synthetic rig, prints per-set MAE (degrees,
ZYX, initial yaw aligned; see docs/evaluation.md) and the means, and checks the accuracy
targets on the course sets:

* PGD mean roll and pitch MAE <= 1.5 deg each (default settings, the seed's cost);
* PGD mean yaw MAE no worse than plain integration's.

Usage::

    PYTHONPATH=. python benchmarks/bench_accuracy.py [--data DIR] [--methods integrate,pgd]
        [--synthetic-seeds 0,1] [--broad [DIR]] [--json out.json [--force]]

Exit status 0 when every checked target holds (or nothing could be checked), 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from core.calibration import calibrate, default_calibration  # noqa: E402
from core.errors import ImuPanoramaError  # noqa: E402
from core.estimators import estimate  # noqa: E402
from core.evaluation import evaluate_vicon  # noqa: E402
from core.initial import initial_orientation  # noqa: E402
from core.io import atomic_write_bytes, find_course_sets, load_imu, load_vicon  # noqa: E402

TARGET_TILT_MAE_DEG = 1.5


def default_data_dir() -> Path:
    env = os.environ.get("IMU_PANORAMA_SHARED_DATA")
    return (Path(env) if env else REPO.parent / "shared" / "data") / "ece276a"


def run_case(name: str, samples, vicon, methods: list[str]) -> list[dict]:
    """Every method on one set -> rows of metrics."""
    rows = []
    q0 = initial_orientation(samples)
    for method in methods:
        t = time.perf_counter()
        res = estimate(samples, method, q0=q0)
        m = evaluate_vicon(res.ts, res.quat, vicon)
        rows.append({
            "set": name, "method": method, **{f"{k}_mae": v for k, v in m.mae_deg.items()},
            "geodesic_mean": m.geodesic_mean_deg, "iterations": res.iterations,
            "seconds": time.perf_counter() - t, "n": len(samples),
        })
    return rows


def print_table(rows: list[dict]) -> None:
    print(f"{'set':<14}{'method':<12}{'roll':>7}{'pitch':>7}{'yaw':>7}{'geo':>7}"
          f"{'iters':>7}{'sec':>7}")
    for r in rows:
        print(f"{r['set']:<14}{r['method']:<12}{r['roll_mae']:7.2f}{r['pitch_mae']:7.2f}"
              f"{r['yaw_mae']:7.2f}{r['geodesic_mean']:7.2f}{r['iterations']:7d}"
              f"{r['seconds']:7.2f}")


def means(rows: list[dict], methods: list[str]) -> dict[str, dict[str, float]]:
    out = {}
    for method in methods:
        sel = [r for r in rows if r["method"] == method]
        if sel:
            out[method] = {k: float(np.mean([r[k] for r in sel]))
                           for k in ("roll_mae", "pitch_mae", "yaw_mae", "geodesic_mean")}
    return out


def run_broad(root: Path, methods: list[str], tqdm) -> dict:
    """Inclination RMSE (BROAD's official metric, 6-D: heading is not scored) per trial."""
    from core.evaluation import broad_errors, broad_group_means, load_broad_groups
    from core.io import load_broad

    trials = sorted(root.glob("*.mat")) if root.is_dir() else []
    if not trials:
        print(f"BROAD trials not found under {root}; skipping them")
        return {}
    per: dict[str, dict[str, dict[str, float]]] = {m: {} for m in methods}
    lines = []
    for path in tqdm(trials, desc="BROAD", unit="trial", leave=False):
        trial = load_broad(path)
        q0 = initial_orientation(trial.samples)
        vals = []
        for method in methods:
            res = estimate(trial.samples, method, q0=q0)
            per[method][path.stem] = broad_errors(res.quat, trial.ref_quat, trial.movement)
            vals.append(per[method][path.stem]["inclination_rmse_deg"])
        lines.append(f"{path.stem:<40}" + "".join(f"{v:12.2f}" for v in vals))
    print(f"\nBROAD inclination RMSE [deg] (6-D: heading has no reference)\n{'trial':<40}"
          + "".join(f"{m:>12}" for m in methods))
    print("\n".join(lines))
    out: dict = {"per_trial": per}
    if (root / "trials.json").is_file():
        groups = load_broad_groups(root / "trials.json")
        out["groups"] = {m: broad_group_means(per[m], groups) for m in methods}
        for g in ("all_trials", "undisturbed", "disturbed"):
            row = [out["groups"][m].get(g, {}).get("inclination_rmse_deg", float("nan"))
                   for m in methods]
            print(f"{'mean ' + g:<40}" + "".join(f"{v:12.2f}" for v in row))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=default_data_dir())
    ap.add_argument("--methods", default="integrate,pgd")
    ap.add_argument("--synthetic-seeds", default="0")
    ap.add_argument("--broad", type=Path, nargs="?", const=default_data_dir().parent / "broad",
                    default=None, help="also score the BROAD trials in DIR (default: the "
                    "shared ones): 6-D inclination RMSE per trial and group means")
    ap.add_argument("--json", type=Path, help="also write the rows and means as JSON")
    ap.add_argument("--force", action="store_true", help="overwrite --json")
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):  # type: ignore[no-redef]
            return x

    course_rows: list[dict] = []
    sets = []
    if args.data.is_dir():
        sets = [s for s in find_course_sets(args.data) if s.vicon is not None and not s.is_broad]
    if not sets:
        print(f"shared ECE276A sets not found under {args.data}; skipping them")
    calib = default_calibration()
    for cs in tqdm(sets, desc="course sets", unit="set", leave=False):
        try:
            samples, _ = calibrate(load_imu(cs.imu), calib)
            course_rows += run_case(cs.name, samples, load_vicon(cs.vicon), methods)
        except ImuPanoramaError as err:
            print(f"set {cs.name}: skipped: {err}")
    synth_rows: list[dict] = []
    from core.synthetic import make_rig

    for seed in [int(s) for s in args.synthetic_seeds.split(",") if s]:
        rig = make_rig(seed=seed, with_camera=False)
        samples, _ = calibrate(rig.raw_imu, rig.calibration)
        synth_rows += run_case(f"synthetic{seed}", samples, rig.vicon, methods)

    print_table(course_rows + synth_rows)
    status = 0
    result: dict = {"rows": course_rows + synth_rows}
    if course_rows:
        mm = means(course_rows, methods)
        result["course_means"] = mm
        print("\nmean over the course sets:")
        for method, v in mm.items():
            print(f"  {method:<12} roll {v['roll_mae']:.2f}  pitch {v['pitch_mae']:.2f}  "
                  f"yaw {v['yaw_mae']:.2f}  geodesic {v['geodesic_mean']:.2f} deg")
        checks = []
        if "pgd" in mm:
            for ax in ("roll", "pitch"):
                ok = mm["pgd"][f"{ax}_mae"] <= TARGET_TILT_MAE_DEG
                checks.append((f"pgd mean {ax} MAE <= {TARGET_TILT_MAE_DEG}", ok))
            if "integrate" in mm:
                ok = mm["pgd"]["yaw_mae"] <= mm["integrate"]["yaw_mae"]
                checks.append(("pgd mean yaw MAE <= integration's", ok))
        for text, ok in checks:
            print(f"  [{'PASS' if ok else 'FAIL'}] {text}")
            status |= 0 if ok else 1
        result["checks"] = {t: ok for t, ok in checks}
    if args.broad is not None:
        result["broad"] = run_broad(args.broad, methods, tqdm)
    if args.json is not None:
        atomic_write_bytes(args.json, json.dumps(result, indent=2).encode(), force=args.force)
    return status


if __name__ == "__main__":
    sys.exit(main())
