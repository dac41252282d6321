"""``imu-panorama estimate``: orientation trajectory from an IMU file (or the synthetic rig).

Writes ``est.npz`` (``ts`` (N,) the input's own timestamps, ``quat`` (N, 4) wxyz body ->
world), a JSON report, the roll/pitch/yaw and cost figures, and prints a short summary. BROAD
``.mat`` trials are recognised by content: their ``opt_quat`` is the reference and the report
adds BROAD's official errors. All estimation and evaluation math lives in :mod:`core`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from app.cli.camera_args import (
    StageProgress,
    add_camera_model_args,
    camera_model_from_args,
    check_camera_model_args,
)
from app.cli.help_format import DefaultsHelpFormatter
from core.errors import DataError, OutputExistsError

if TYPE_CHECKING:
    from core.data import BroadTrial
    from core.estimate_types import EstimateResult
    from core.evaluation import VsViconMetrics

HEADING_NOTE = (
    "6-D estimator (gyro + accelerometer): heading has no reference, so heading and total "
    "errors are meaningless; only inclination (tilt) is scored"
)
YAW_NOTE = "yaw is unobservable from gravity: it comes from integrating the gyro and drifts"


def add_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """Register the ``estimate`` subcommand."""
    from core.estimators import ESTIMATORS

    p = subparsers.add_parser(
        name, help=help_text, formatter_class=DefaultsHelpFormatter,
        description=help_text + ". BROAD .mat trials are recognised by content (their opt_quat "
        "is the reference). Outputs are never overwritten without --force.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--imu", type=Path, help="IMU file: course .p / .npz, or a BROAD .mat")
    src.add_argument("--synthetic", action="store_true",
                     help="use the embedded synthetic rig (with its VICON) instead of a file")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic rig")
    p.add_argument("--vicon", type=Path, help="VICON file to score against")
    p.add_argument("--cam", type=Path,
                   help="camera file (course .p / .npz: cam, ts) of the same recording: the "
                   "frames refine the estimate (time offset, camera rotation, yaw drift); the "
                   "report gets a camera_refinement block")
    p.add_argument("--with-camera", action="store_true",
                   help="with --synthetic: render the rig's camera and refine with it")
    add_camera_model_args(p)
    p.add_argument("--method", default="smoother", choices=sorted(ESTIMATORS),
                   help="estimator (default: smoother, the project's most accurate; pgd is the "
                   "seed's cost with equal weights, solved by projected gradient descent); "
                   + "; ".join(f"{k}: {v.description}" for k, v in sorted(ESTIMATORS.items())))
    p.add_argument("--iters", type=int, default=None,
                   help="maximum iterations (default: the method's own; PGD 200)")
    p.add_argument("--learning-rate", "--lr", dest="learning_rate", metavar="RATE", type=float,
                   default=None,
                   help="PGD step size (--lr is the short spelling; default: the method's "
                   "own, PGD 0.02)")
    p.add_argument("--tol", type=float, default=None,
                   help="stop when the relative cost decrease per iteration is below X; "
                        "0 = run all iterations (PGD default 0)")
    p.add_argument("--calib", type=Path, help="calibration JSON (default: shipped one)")
    p.add_argument("--clock-offset", default="auto",
                   help="VICON clock minus IMU clock in seconds, or 'auto' (default) to "
                        "estimate it from the estimate's angular rates against VICON's and apply "
                        "it, as `compare` does (a pure time shift; it is always reported)")
    p.add_argument("--out", type=Path, help="write the trajectory (.npz: ts, quat)")
    p.add_argument("--report", type=Path, help="write the JSON report")
    p.add_argument("--plot", type=Path,
                   help="write roll/pitch/yaw PNG (and <stem>_cost.png beside it)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.set_defaults(func=run)
    return p


@dataclass
class Inputs:
    """Everything loaded for one run."""

    source: str
    samples: Any  # ImuSamples
    vicon: Any = None  # Vicon | None
    broad: Any = None  # BroadTrial | None
    calibration: dict[str, Any] = field(default_factory=dict)
    saturation_spans: list[tuple[float, float]] = field(default_factory=list)
    camera: Any = None  # Camera | None: frames that refine the estimate


def _outputs(args: argparse.Namespace) -> list[Path]:
    outs = [p for p in (args.out, args.report, args.plot) if p is not None]
    if args.plot is not None:
        from core.plots import cost_plot_path

        outs.append(cost_plot_path(args.plot))
    return outs


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse before any work if an output exists (without --force) or its folder is missing."""
    outs = _outputs(args)
    if len({p.resolve() for p in outs}) != len(outs):
        raise DataError("outputs", "--out, --report and --plot must be different files")
    for p in outs:
        if p.is_dir():
            raise DataError(p, "is a directory; cannot write a file there")
        if p.exists() and not args.force:
            raise OutputExistsError(p)
        if not p.parent.is_dir():
            raise DataError(p, f"directory {p.parent} does not exist")


def _load(args: argparse.Namespace) -> Inputs:
    """The IMU samples, the reference (VICON or BROAD) and the camera, if any."""
    inp = _load_imu(args)
    if args.cam is not None:
        from core.io import load_camera

        if not args.cam.exists():
            raise DataError(args.cam, "no such file")
        inp.camera = load_camera(args.cam)
    return inp


def _load_imu(args: argparse.Namespace) -> Inputs:
    from core.calibration import Calibration, calibrate, default_calibration
    from core.io import is_broad, load_broad, load_imu, load_vicon
    from core.plots import saturation_spans

    if args.imu is not None and args.imu.exists() and is_broad(args.imu) \
            and args.calib is not None:
        raise DataError(args.calib, "BROAD trials are already in SI units; --calib does not "
                        "apply")
    calib = Calibration.from_json(args.calib) if args.calib is not None else None
    if args.synthetic:
        from core.synthetic import make_rig

        rig = make_rig(seed=args.seed, with_camera=args.with_camera,
                       progress=args.with_camera and not args.quiet)
        samples, rep = calibrate(rig.raw_imu, calib if calib is not None else rig.calibration)
        vicon = rig.vicon if args.vicon is None else load_vicon(args.vicon)
        return Inputs(f"synthetic rig (seed {args.seed})", samples, vicon=vicon,
                      calibration=_calibration_summary(rep),
                      saturation_spans=saturation_spans(samples.ts, samples.gyro_saturated),
                      camera=rig.camera)
    path = args.imu
    if not path.exists():
        raise DataError(path, "no such file")
    if is_broad(path):
        trial = load_broad(path)
        vicon = load_vicon(args.vicon) if args.vicon is not None else None
        return Inputs(str(path), trial.samples, vicon=vicon, broad=trial,
                      calibration={"note": "BROAD trial: gyro rad/s and acc m/s^2 converted to "
                                           "g at load; no ADC calibration", "yaw_note": YAW_NOTE})
    raw = load_imu(path)
    samples, rep = calibrate(raw, calib if calib is not None else default_calibration())
    vicon = load_vicon(args.vicon) if args.vicon is not None else None
    return Inputs(str(path), samples, vicon=vicon, calibration=_calibration_summary(rep),
                  saturation_spans=saturation_spans(samples.ts, samples.gyro_saturated))


def _refine(args: argparse.Namespace, inp: Inputs, q0: np.ndarray, res: Any) -> tuple[Any, Any]:
    """The camera-aided estimate on top of ``res`` (core.vision); (result, refinement)."""
    from core.vision import camera_aided_estimate

    model = camera_model_from_args(args, inp.camera.frames.shape)
    bar = StageProgress(not args.quiet)
    try:
        cae = camera_aided_estimate(inp.samples, inp.camera, q0=q0, imu_only=res,
                                    camera_model=model, stage_progress=bar)
    finally:
        bar.close()
    return cae.result, cae.refinement


def _calibration_summary(rep: Any) -> dict[str, Any]:
    d = rep.to_dict() if hasattr(rep, "to_dict") else dict(vars(rep))
    d.setdefault("yaw_note", YAW_NOTE)
    return d


def _parse_clock_offset(value: str) -> float | None:
    if value == "auto":
        return None
    try:
        off = float(value)
    except ValueError:
        raise DataError("--clock-offset", f"expected seconds or 'auto', got {value!r}") from None
    if not math.isfinite(off):
        raise DataError("--clock-offset", f"must be finite, got {value!r}")
    return off


def _jsonable(x: Any) -> Any:
    """Convert numpy types / tuples / NaN for strict JSON (NaN and inf -> null)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, Path):
        return str(x)
    return x


class _Progress:
    """tqdm bar over iterations, fed by the estimator's progress callback."""

    def __init__(self, enabled: bool, desc: str) -> None:
        self.bar = None
        self.enabled = enabled
        self.desc = desc

    def __call__(self, done: int, total: int, cost: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=self.desc, unit="it", leave=False)
        self.bar.update(done - self.bar.n)
        self.bar.set_postfix(cost=f"{cost:.4g}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Run the estimate subcommand; returns 0 (errors are raised as ImuPanoramaError)."""
    from core import evaluation as ev
    from core.estimators import estimate
    from core.initial import initial_orientation

    t_start = time.perf_counter()
    fixed_offset = _check_args(args)
    inp = _load(args)
    samples = inp.samples
    q0 = initial_orientation(samples)
    bar = _Progress(not args.quiet, args.method)
    try:
        res = estimate(samples, args.method, q0=q0, iters=args.iters,
                       learning_rate=args.learning_rate, tol=args.tol, progress=bar)
    finally:
        bar.close()
    imu_only, refinement = res, None
    if inp.camera is not None:
        res, refinement = _refine(args, inp, q0, res)
    integ = imu_only if args.method == "integrate" else estimate(samples, "integrate", q0=q0)

    report = _base_report(inp, res, q0)
    vic_metrics = integ_metrics = None
    if inp.vicon is not None:
        vic_metrics, integ_metrics = _add_vicon_report(
            report, inp, res, integ, imu_only if refinement is not None else None, fixed_offset
        )
    if refinement is not None:
        report["camera"] = inp.camera.source
        report["camera_refinement"] = refinement.report()
    broad = None
    if inp.broad is not None:
        broad = _add_broad_report(report, inp.broad, res, integ)

    report["warnings"] = _warnings(inp, res)
    grav = ev.gravity_consistency(samples, res.quat)
    smooth = ev.smoothness(res.ts, res.quat, gyro=samples.gyro)
    report["checks"] = {"gravity_consistency": grav.to_dict(), "smoothness": smooth.to_dict()}

    if args.out is not None:
        from core.data import Trajectory
        from core.io import save_trajectory

        save_trajectory(args.out, Trajectory(ts=res.ts, quat=res.quat), force=args.force)
    if args.plot is not None:
        _write_plots(args, inp, res, integ, vic_metrics, integ_metrics)
    report["seconds"] = time.perf_counter() - t_start
    if args.report is not None:
        from core.io import atomic_write_bytes

        text = json.dumps(_jsonable(report), indent=2, allow_nan=False) + "\n"
        atomic_write_bytes(args.report, text.encode(), force=args.force)
    if not args.quiet:
        print(_summary(report, inp, vic_metrics, integ_metrics, broad, grav, smooth))
    return 0


def _check_args(args: argparse.Namespace) -> float | None:
    """Refuse bad option values and outputs before anything is loaded (DataError naming the
    option); returns the fixed ``--clock-offset`` in seconds, or None (estimate it)."""
    for name in ("iters",):
        v = getattr(args, name)
        if v is not None and v < 0:
            raise DataError(f"--{name}", f"must be >= 0, got {v}")
    if args.learning_rate is not None and not (math.isfinite(args.learning_rate)
                                                and args.learning_rate > 0):
        raise DataError("--learning-rate", f"must be a positive number, got {args.learning_rate}")
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol >= 0):
        raise DataError("--tol", f"must be >= 0, got {args.tol}")
    fixed_offset = _parse_clock_offset(args.clock_offset)
    check_camera_model_args(args)
    if args.with_camera and not args.synthetic:
        raise DataError("--with-camera", "applies to --synthetic only; give --cam FILE")
    if args.with_camera and args.cam is not None:
        raise DataError("--with-camera", "the synthetic rig renders its own camera; drop --cam")
    _check_outputs(args)
    return fixed_offset


def _base_report(inp: Inputs, res: EstimateResult, q0: np.ndarray) -> dict[str, Any]:
    """The report's first keys: the input, the method and its run, ``q0``, the calibration."""
    return {
        "input": inp.source,
        "method": res.method,
        "n_samples": len(inp.samples),
        "iterations": res.iterations,
        "final_cost": res.final_cost,
        "cost_history": res.cost_history,
        "term_history": res.term_history,
        "compile_seconds": res.compile_seconds,
        "optimize_seconds": res.optimize_seconds,
        "estimate_seconds": res.seconds,
        "method_info": res.info,
        "q0": q0,
        "calibration": inp.calibration,
        "yaw_note": YAW_NOTE,
    }


def _add_vicon_report(
    report: dict[str, Any], inp: Inputs, res: EstimateResult, integ: EstimateResult,
    imu_only: EstimateResult | None, fixed_offset: float | None,
) -> tuple[VsViconMetrics, VsViconMetrics]:
    """Add the metrics against VICON to ``report`` (the estimate, plain integration and, with a
    camera refinement, the IMU-only estimate ``imu_only``) at the clock offset given or
    estimated by rate correlation (0 if neither); returns the estimate's and integration's
    :class:`VsViconMetrics`."""
    from core import evaluation as ev
    from core.rates import trusted_gyro_samples

    try:
        est_off = ev.estimate_clock_offset(
            res.ts, inp.samples.gyro, inp.vicon,
            valid=trusted_gyro_samples(inp.samples.gyro_saturated, len(inp.samples)))
    except DataError:
        est_off = math.nan
    offset = est_off if fixed_offset is None else fixed_offset
    if not math.isfinite(offset):
        offset = 0.0
    vic_metrics = ev.evaluate_vicon(res.ts, res.quat, inp.vicon, clock_offset=offset)
    integ_metrics = ev.evaluate_vicon(integ.ts, integ.quat, inp.vicon, clock_offset=offset)
    report.update(
        mae_deg=vic_metrics.mae_deg,
        rmse_deg=vic_metrics.rmse_deg,
        geodesic_mean_deg=vic_metrics.geodesic_mean_deg,
        vicon=vic_metrics.to_dict() | {"source": inp.vicon.source,
                                       "n_dropped_at_load": inp.vicon.n_dropped},
        clock_offset_estimate_s=est_off,
        clock_offset_applied_s=offset,
        integration_vs_vicon=integ_metrics.to_dict(),
    )
    if imu_only is not None:
        report["imu_only_vs_vicon"] = ev.evaluate_vicon(
            imu_only.ts, imu_only.quat, inp.vicon, clock_offset=offset).to_dict()
    return vic_metrics, integ_metrics


def _add_broad_report(
    report: dict[str, Any], trial: BroadTrial, res: EstimateResult, integ: EstimateResult
) -> dict[str, Any]:
    """Add the errors against a BROAD trial's reference (estimate and plain integration) to
    ``report``; returns the estimate's."""
    from core import evaluation as ev

    broad = ev.broad_errors(res.quat, trial.ref_quat, trial.movement)
    broad_int = ev.broad_errors(integ.quat, trial.ref_quat, trial.movement)
    report.update(
        inclination_rmse_deg=broad["inclination_rmse_deg"],
        broad=broad | {"note": HEADING_NOTE, "rate_hz": trial.rate_hz},
        integration_broad=broad_int,
    )
    return broad


def _write_plots(args: argparse.Namespace, inp: Inputs, res: Any, integ: Any,
                 vic_metrics: Any, integ_metrics: Any) -> None:
    from core import evaluation as ev
    from core import plots
    from core import quaternion as Q

    series = []
    t0 = float(res.ts[0])
    if vic_metrics is not None:
        vq = Q.from_matrix(inp.vicon.rots)
        series.append(plots.Series("VICON", inp.vicon.ts - vic_metrics.clock_offset, vq, "k-"))
        est_q = ev.rotate_yaw(res.quat, math.radians(vic_metrics.yaw_offset_deg))
        int_q = ev.rotate_yaw(integ.quat, math.radians(integ_metrics.yaw_offset_deg))
    elif inp.broad is not None:
        series.append(plots.Series("OMC reference", res.ts, inp.broad.ref_quat, "k-"))
        est_q, int_q = res.quat, integ.quat
    else:
        est_q, int_q = res.quat, integ.quat
    if res.method != "integrate":
        series.append(plots.Series("integration", integ.ts, int_q, "--"))
    series.append(plots.Series(res.method, res.ts, est_q, "-"))
    fig = plots.plot_rpy(series, t0=t0, spans=inp.saturation_spans,
                         title=f"{Path(inp.source).name}: {res.method}")
    plots.save_figure(fig, args.plot, force=args.force)
    fig = plots.plot_cost(res.cost_history if len(res.cost_history) else [res.final_cost],
                          res.term_history, title=f"{res.method} cost",
                          iterations=res.info.get("cost_history_iterations"))
    plots.save_figure(fig, plots.cost_plot_path(args.plot), force=args.force)


def _summary(report: dict[str, Any], inp: Inputs, vic: Any, integ: Any, broad: Any,
             grav: Any, smooth: Any) -> str:
    lines = [
        f"{inp.source}: {report['n_samples']} samples, method {report['method']}, "
        f"{report['iterations']} iterations, final cost {report['final_cost']:.6g}, "
        f"{report['seconds']:.2f} s (compile {report['compile_seconds']:.2f} s, "
        f"iterations {report['optimize_seconds']:.2f} s)",
    ]
    if vic is not None:
        lines.append(f"{'vs VICON [deg]':<16}{'roll':>8}{'pitch':>8}{'yaw':>8}{'geodesic':>10}")
        for name, m in ((report["method"], vic), ("integration", integ)):
            lines.append(
                f"{name + ' MAE':<16}{m.mae_deg['roll']:8.2f}{m.mae_deg['pitch']:8.2f}"
                f"{m.mae_deg['yaw']:8.2f}{m.geodesic_mean_deg:10.2f}")
        lines.append(f"{'RMSE':<16}{vic.rmse_deg['roll']:8.2f}{vic.rmse_deg['pitch']:8.2f}"
                     f"{vic.rmse_deg['yaw']:8.2f}")
        lines.append(f"  {vic.n_matched} VICON frames matched; initial yaw aligned by "
                     f"{vic.yaw_offset_deg:+.2f} deg; clock offset applied "
                     f"{vic.clock_offset:+.3f} s (estimated "
                     f"{report.get('clock_offset_estimate_s', math.nan):+.3f} s)")
    if broad is not None:
        lines.append(f"BROAD RMSE [deg]: inclination {broad['inclination_rmse_deg']:.2f}, "
                     f"heading {broad['heading_rmse_deg']:.2f}, total "
                     f"{broad['total_rmse_deg']:.2f} ({broad['n_scored']} movement samples)")
        lines.append(f"  note: {HEADING_NOTE}")
    cr = report.get("camera_refinement")
    if cr is not None:
        lines.append(
            f"camera refinement: {'accepted' if cr['accepted'] else 'not applied'} "
            f"({cr['reason']}); {cr['frames_used']} frames used, {cr['frames_skipped']} "
            f"skipped, {cr['pairs']} pairs ({cr['loop_closures']} loop closures), time offset "
            f"{cr['time_offset_ms']:+.1f} ms, camera rotation {cr['camera_rotation_deg']:.2f} "
            f"deg, {cr['refine_seconds']:.1f} s")
        imu = report.get("imu_only_vs_vicon")
        if imu is not None:
            m = imu["mae_deg"]
            lines.append(f"{'IMU-only MAE':<16}{m['roll']:8.2f}{m['pitch']:8.2f}{m['yaw']:8.2f}"
                         f"{imu['geodesic_mean_deg']:10.2f}")
    lines.append(f"gravity consistency: mean {grav.mean_deg:.2f} deg, p95 {grav.p95_deg:.2f} deg "
                 f"over {grav.n_used} low-motion samples; smoothness: max jump "
                 f"{smooth.max_jump_deg:.2f} deg, {smooth.n_accel_outliers} angular-acceleration "
                 f"outliers")
    lines.extend(f"warning: {w}" for w in report["warnings"])
    lines.append(f"note: {YAW_NOTE}")
    return "\n".join(lines)


def _warnings(inp: Inputs, res: Any) -> list[str]:
    """Facts the user should not miss (saturation, no static start, divergence)."""
    out = []
    cal = inp.calibration
    runs = cal.get("saturation_runs") or []
    if runs:
        spans = ", ".join(f"{r['axis']} {r['t_start']:.2f}-{r['t_stop']:.2f} s" for r in runs[:4])
        out.append(f"gyro saturated in {len(runs)} run(s), "
                   f"{100 * float(cal.get('saturated_fraction', 0.0)):.1f} % of samples ({spans}"
                   f"{' ...' if len(runs) > 4 else ''}); every estimator's yaw is wrong there")
    if cal.get("static_samples", 1) == 0:
        out.append("no initial static period found: gyro bias from the calibration file and "
                   "q0 from the first samples")
    if res.info.get("diverged"):
        out.append(f"optimizer diverged: {res.info.get('status', '')}")
    return out
