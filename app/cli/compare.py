"""``imu-panorama compare``: every estimator on every data set found, one table.

For each ``--data DIR`` the sets are found with :func:`core.io.find_course_sets` (course layout
``imu/imuRawN.p`` + ``vicon/viconRotN.p``, or a folder of BROAD ``.mat`` trials). Each
estimator of :data:`core.estimators.ESTIMATORS` (or ``--methods``) runs on each set, with a
progress bar per estimator and set, from the same initial orientation
(:func:`core.initial.initial_orientation`: tilt from the accelerometer over the static start).

Metrics (all math in :mod:`core.evaluation`):

* VICON sets: roll / pitch / yaw MAE and RMSE (ZYX, degrees, initial yaw aligned), mean
  geodesic error, and the inclination (tilt) RMSE of the error rotation (BROAD's definition,
  heading-free). The course files' IMU and VICON clocks differ by 4-25 ms; with
  ``--clock-offset auto`` (default) the offset is estimated for each estimate from its own
  angular rates against VICON's (a pure time shift: it cannot improve a tilt), so no method
  gains or loses by its timing convention; or give seconds, used for every method.
* BROAD trials: the official metrics (RMSE over the movement phases, NaN references skipped):
  inclination, heading and total. The estimators here are 6-D (no magnetometer), so heading
  and total errors have no reference and are not meaningful; only inclination is.
* wall time of the estimate, seconds.

Sets with a camera file (``cam/camN.p``) also get a ``smoother + camera`` row
(:func:`core.vision.camera_aided_estimate`: the smoother refined by the frames; its time
includes the smoother's), with the refinement's report block in the JSON; ``--no-camera``
leaves it out.

Outputs: a markdown table per set and a table of means per data source (``--out``), the same
numbers as JSON (``--json``) and a PNG bar chart (``--plot``). Existing outputs are never
overwritten without ``--force`` (checked before any work starts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.cli.help_format import DefaultsHelpFormatter
from core.errors import DataError, OutputExistsError

HEADING_NOTE = ("BROAD: 6-D estimators (gyro + accelerometer) have no heading reference, so "
                "heading and total errors are not meaningful; inclination is the score.")
YAW_NOTE = ("VICON sets: yaw is unobservable from gravity (it is integrated gyro, aligned to "
            "VICON over the first second); roll/pitch near pitch +-90 deg mix in yaw error "
            "(ZYX gimbal lock), inclination RMSE does not.")

#: metric keys per data kind, in table order: (key, column header)
VICON_COLUMNS: tuple[tuple[str, str], ...] = (
    ("roll_mae", "roll MAE"), ("pitch_mae", "pitch MAE"), ("yaw_mae", "yaw MAE"),
    ("roll_rmse", "roll RMSE"), ("pitch_rmse", "pitch RMSE"), ("yaw_rmse", "yaw RMSE"),
    ("geodesic_mean", "geodesic mean"), ("inclination_rmse", "inclination RMSE"),
    ("clock_offset_ms", "clock offset [ms]"), ("seconds", "time [s]"),
)
BROAD_COLUMNS: tuple[tuple[str, str], ...] = (
    ("inclination_rmse", "inclination RMSE"), ("heading_rmse", "heading RMSE*"),
    ("total_rmse", "total RMSE*"), ("seconds", "time [s]"),
)


def add_parser(subparsers: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    """Register the ``compare`` subcommand."""
    p = subparsers.add_parser(
        name, help=help_text, description=help_text + ". " + HEADING_NOTE,
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--data", type=Path, action="append", required=True,
                   help="data folder (course layout or BROAD .mat trials); repeatable")
    p.add_argument("--methods", nargs="+", default=None,
                   help="estimators to run (default: all registered; comparators whose "
                        "optional package is missing are skipped with a note)")
    p.add_argument("--sets", nargs="+", default=None,
                   help="only these set names (e.g. 1 2 or 10_undisturbed_slow_translation_A)")
    p.add_argument("--calib", type=Path, help="calibration JSON for course sets "
                   "(default: the shipped one)")
    p.add_argument("--clock-offset", default="auto",
                   help="VICON clock minus IMU clock in seconds, or 'auto': estimated for "
                        "each estimate from its angular rates against VICON's (a time shift "
                        "only)")
    p.add_argument("--no-camera", action="store_true",
                   help="no camera-aided rows (by default a set with a camera file, camN.p, "
                   "also gets a 'smoother + camera' row)")
    p.add_argument("--out", type=Path, help="write the markdown tables here")
    p.add_argument("--json", type=Path, help="write the results as JSON here")
    p.add_argument("--plot", type=Path, help="write a PNG bar chart of the means here")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------------------
# data


@dataclass
class LoadedSet:
    """One data set ready to estimate."""

    name: str
    kind: str  # "vicon" (course set with VICON), "broad", or "none" (no reference)
    samples: Any
    vicon: Any = None
    broad: Any = None
    source: str = ""
    camera_path: Path | None = None  # the set's camera file: adds a camera-aided row


def _load_sets(data_dir: Path, calib_path: Path | None, only: list[str] | None
               ) -> list[LoadedSet]:
    from core.calibration import Calibration, calibrate, default_calibration
    from core.io import find_course_sets, load_broad, load_imu, load_vicon

    sets = find_course_sets(data_dir)
    if not sets:
        raise DataError(data_dir, "no data set found (expected imu/imuRawN.p files or BROAD "
                        ".mat trials)")
    if only:
        sets = [s for s in sets if s.name in only]
    calib = Calibration.from_json(calib_path) if calib_path else None
    out: list[LoadedSet] = []
    for cs in sets:
        if cs.is_broad:
            trial = load_broad(cs.imu)
            out.append(LoadedSet(cs.name, "broad", trial.samples, broad=trial,
                                 source=str(cs.imu)))
            continue
        samples, _ = calibrate(load_imu(cs.imu), calib or default_calibration())
        vicon = load_vicon(cs.vicon) if cs.vicon is not None else None
        out.append(LoadedSet(cs.name, "vicon" if vicon is not None else "none", samples,
                             vicon=vicon, source=str(cs.imu), camera_path=cs.cam))
    return out


def _clock_offset(ts: np.ndarray, quat: np.ndarray, vicon: Any, spec: str,
                  valid: np.ndarray | None = None) -> float:
    """VICON clock minus estimate clock, seconds: ``"auto"`` estimates it from the estimate's
    own angular rates against VICON's (:func:`core.evaluation.estimate_clock_offset`, a pure
    time shift, it cannot change a tilt), so no method gains or loses by its timing
    convention or the files' clock offset; a number is used as given for every method."""
    if spec != "auto":
        try:
            return float(spec)
        except ValueError:
            raise DataError("--clock-offset", f"expected 'auto' or seconds, got {spec!r}"
                            ) from None
    from core.evaluation import estimate_clock_offset

    return float(estimate_clock_offset(ts, quat, vicon, valid=valid))


# --------------------------------------------------------------------------------------------
# metrics


def vicon_metrics(ts: np.ndarray, quat: np.ndarray, vicon: Any, clock_offset: float = 0.0
                  ) -> dict[str, float]:
    """Roll/pitch/yaw MAE and RMSE, geodesic mean and inclination RMSE (degrees) vs VICON."""
    from core.evaluation import broad_error_angles, evaluate_vicon, match_vicon

    m = evaluate_vicon(ts, quat, vicon, clock_offset=clock_offset)
    matched = match_vicon(ts, quat, vicon, clock_offset=clock_offset)
    _, _, incl = broad_error_angles(matched.est, matched.ref)
    out = {f"{a}_mae": float(m.mae_deg[a]) for a in ("roll", "pitch", "yaw")}
    out.update({f"{a}_rmse": float(m.rmse_deg[a]) for a in ("roll", "pitch", "yaw")})
    out["geodesic_mean"] = float(m.geodesic_mean_deg)
    out["inclination_rmse"] = float(np.degrees(np.sqrt(np.mean(incl**2))))
    return out


def broad_metrics(quat: np.ndarray, trial: Any) -> dict[str, float]:
    """BROAD's official RMSEs (degrees) over the movement phases."""
    from core.evaluation import broad_errors

    e = broad_errors(quat, trial.ref_quat, trial.movement)
    return {"inclination_rmse": float(e["inclination_rmse_deg"]),
            "heading_rmse": float(e["heading_rmse_deg"]),
            "total_rmse": float(e["total_rmse_deg"])}


# --------------------------------------------------------------------------------------------
# running


@dataclass
class Row:
    """One (set, method) result."""

    source: str  # the --data folder
    kind: str
    set: str
    method: str
    metrics: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    camera_refinement: dict[str, Any] | None = None  # camera-aided rows only


def _resolve_methods(requested: list[str] | None) -> tuple[list[str], list[str]]:
    """(methods to run, notes about skipped ones)."""
    from core.baselines import BASELINES
    from core.estimators import ESTIMATORS

    notes: list[str] = []
    if requested:
        unknown = [m for m in requested if m not in ESTIMATORS]
        if unknown:
            raise DataError("--methods", f"unknown method(s) {', '.join(unknown)}; choose from "
                            f"{', '.join(ESTIMATORS)}")
        for m in requested:
            if m in BASELINES and not BASELINES[m].available():
                from core.baselines import MissingBaselineError

                raise MissingBaselineError(BASELINES[m].package, m)
        return list(requested), notes
    methods = []
    for m in ESTIMATORS:
        if m in BASELINES and not BASELINES[m].available():
            notes.append(f"skipped {m}: package '{BASELINES[m].package}' missing "
                         "(pip install 'imu-panorama[baselines]')")
            continue
        methods.append(m)
    return methods, notes


def _run_one(ls: LoadedSet, method: str, quiet: bool, clock_offset: str = "auto"
             ) -> tuple[Row, Any]:
    """One estimator on one set: (its row, its EstimateResult)."""
    from tqdm import tqdm

    from core.estimators import ESTIMATORS, estimate
    from core.initial import initial_orientation

    spec = ESTIMATORS[method]
    bar = tqdm(total=1, desc=f"{ls.name}: {method}", leave=False, disable=quiet,
               file=sys.stderr, unit="it")

    def progress(done: int, total: int, cost: float) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = done
        bar.set_postfix(cost=f"{cost:.4g}")
        bar.refresh()

    t = time.perf_counter()
    try:
        res = estimate(ls.samples, method, q0=initial_orientation(ls.samples),
                       progress=progress if spec.iterative else None)
    finally:
        bar.n = bar.total
        bar.close()
    seconds = time.perf_counter() - t
    return _row(ls, method, res, seconds, clock_offset), res


def _row(ls: LoadedSet, method: str, res: Any, seconds: float, clock_offset: str) -> Row:
    row = Row(source="", kind=ls.kind, set=ls.name, method=method)
    if ls.kind == "vicon":
        from core.rates import trusted_gyro_samples

        offset = _clock_offset(res.ts, res.quat, ls.vicon, clock_offset,
                               trusted_gyro_samples(ls.samples.gyro_saturated, len(ls.samples)))
        row.metrics = vicon_metrics(res.ts, res.quat, ls.vicon, offset)
        row.metrics["clock_offset_ms"] = 1000.0 * offset
    elif ls.kind == "broad":
        row.metrics = broad_metrics(res.quat, ls.broad)
    row.metrics["seconds"] = float(seconds)
    return row


def _run_camera(ls: LoadedSet, base: Any, quiet: bool, clock_offset: str) -> Row:
    """The camera-aided row ("smoother + camera", :func:`core.vision.camera_aided_estimate`)
    of a set with a camera; ``base`` is its smoother result when already computed. Its time
    covers the smoother and the refinement."""
    from core.initial import initial_orientation
    from core.io import load_camera
    from core.vision import CAMERA_METHOD, camera_aided_estimate

    assert ls.camera_path is not None
    camera = load_camera(ls.camera_path)
    if not quiet:
        print(f"{ls.name}: {CAMERA_METHOD} ({len(camera.ts)} frames)", file=sys.stderr)
    t = time.perf_counter()
    cae = camera_aided_estimate(ls.samples, camera, q0=initial_orientation(ls.samples),
                                imu_only=base)
    seconds = time.perf_counter() - t + (base.seconds if base is not None else 0.0)
    row = _row(ls, CAMERA_METHOD, cae.result, seconds, clock_offset)
    row.camera_refinement = {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                             for k, v in cae.refinement.report().items()}
    return row


def compare(data_dirs: list[Path], methods: list[str] | None = None, *,
            sets: list[str] | None = None, calib: Path | None = None,
            clock_offset: str = "auto", quiet: bool = False, camera: bool = True
            ) -> tuple[list[Row], list[str]]:
    """Run ``methods`` on every set of every folder; returns (rows, notes). With ``camera``,
    sets that have a camera file also get a "smoother + camera" row."""
    run_methods, notes = _resolve_methods(methods)
    rows: list[Row] = []
    for d in data_dirs:
        for ls in _load_sets(Path(d), calib, sets):
            results = {}
            for m in run_methods:
                row, results[m] = _run_one(ls, m, quiet, clock_offset)
                row.source = str(d)
                rows.append(row)
            if camera and ls.camera_path is not None:
                row = _run_camera(ls, results.get("smoother"), quiet, clock_offset)
                row.source = str(d)
                rows.append(row)
    if not rows:
        raise DataError("--sets", f"none of {sets} found in {', '.join(map(str, data_dirs))}")
    return rows, notes


# --------------------------------------------------------------------------------------------
# tables, JSON, chart


def _columns(kind: str) -> tuple[tuple[str, str], ...]:
    return BROAD_COLUMNS if kind == "broad" else VICON_COLUMNS


def _fmt(v: float | None, key: str) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    if key == "clock_offset_ms":
        return f"{v:+.1f}"
    return f"{v:.2f}" if key == "seconds" else f"{v:.3f}"


def means(rows: list[Row]) -> dict[tuple[str, str], dict[str, dict[str, float]]]:
    """(source, kind) -> method -> mean of each metric over the sets."""
    out: dict[tuple[str, str], dict[str, dict[str, float]]] = {}
    for r in rows:
        if not r.metrics:
            continue
        out.setdefault((r.source, r.kind), {}).setdefault(r.method, {})
    for (source, kind), per in out.items():
        for method in per:
            sel = [r for r in rows if r.source == source and r.kind == kind
                   and r.method == method and r.metrics]
            keys = sel[0].metrics.keys()
            per[method] = {k: float(np.mean([r.metrics[k] for r in sel])) for k in keys}
            per[method]["n_sets"] = float(len(sel))
    return out


def markdown(rows: list[Row], notes: list[str]) -> str:
    """The markdown report: per source a means table, then one table per set."""
    lines = ["# imu-panorama compare", "",
             "All angles in degrees; time is the wall time of the estimate in seconds.", "",
             f"- {YAW_NOTE}", f"- {HEADING_NOTE} (* = not meaningful for 6-D)"]
    lines += [f"- {n}" for n in notes]
    lines.append("")
    for (source, kind), per in means(rows).items():
        cols = _columns(kind)
        n = int(next(iter(per.values()))["n_sets"])
        what = "BROAD trials" if kind == "broad" else "sets with VICON"
        label = Path(source).name or source
        lines += [f"## {label}: mean over {n} {what}", ""]
        lines += _table(cols, [(m, v) for m, v in per.items()])
        set_names = list(dict.fromkeys(r.set for r in rows if r.source == source
                                       and r.kind == kind))
        for s in set_names:
            sel = [(r.method, r.metrics) for r in rows
                   if r.source == source and r.kind == kind and r.set == s]
            lines += [f"### {label}: set {s}", ""]
            lines += _table(cols, sel)
    no_ref = sorted({r.set for r in rows if r.kind == "none"})
    if no_ref:
        lines += [f"Sets without a reference (only timed): {', '.join(no_ref)}", ""]
    return "\n".join(lines) + "\n"


def _table(cols: tuple[tuple[str, str], ...], rows: list[tuple[str, dict[str, float]]]
           ) -> list[str]:
    head = "| method | " + " | ".join(h for _, h in cols) + " |"
    sep = "|---|" + "---:|" * len(cols)
    body = ["| " + m + " | " + " | ".join(_fmt(v.get(k), k) for k, _ in cols) + " |"
            for m, v in rows]
    return [head, sep, *body, ""]


def to_json(rows: list[Row], notes: list[str]) -> str:
    """Rows and means as JSON text."""
    doc = {
        "notes": [YAW_NOTE, HEADING_NOTE, *notes],
        "units": "degrees; seconds for 'seconds'",
        "rows": [{"source": r.source, "kind": r.kind, "set": r.set, "method": r.method,
                  "metrics": r.metrics}
                 | ({"camera_refinement": r.camera_refinement} if r.camera_refinement else {})
                 for r in rows],
        "means": [{"source": s, "kind": k, "method": m, "metrics": v}
                  for (s, k), per in means(rows).items() for m, v in per.items()],
    }
    return json.dumps(doc, indent=2, allow_nan=False, default=float) + "\n"


def rows_from_json(text: str) -> tuple[list[Row], list[str]]:
    """Inverse of :func:`to_json` (rows and the extra notes), to rebuild tables / charts."""
    doc = json.loads(text)
    rows = [Row(r["source"], r["kind"], r["set"], r["method"], dict(r["metrics"]))
            for r in doc["rows"]]
    return rows, [n for n in doc.get("notes", []) if n not in (YAW_NOTE, HEADING_NOTE)]


def bar_chart(rows: list[Row]) -> bytes:
    """PNG bar chart of the means: roll/pitch MAE (VICON sets), inclination RMSE (BROAD)."""
    import io as _io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = means(rows)
    panels = list(groups.items()) or [(("", "none"), {})]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2), squeeze=False)
    for ax, ((source, kind), per) in zip(axes[0], panels, strict=True):
        methods = list(per)
        x = np.arange(len(methods))
        if kind == "broad":
            keys = [("inclination_rmse", "inclination RMSE")]
        else:
            keys = [("roll_mae", "roll MAE"), ("pitch_mae", "pitch MAE"),
                    ("inclination_rmse", "inclination RMSE")]
        width = 0.8 / max(len(keys), 1)
        for i, (k, label) in enumerate(keys):
            vals = [per[m].get(k, math.nan) for m in methods]
            ax.bar(x + (i - (len(keys) - 1) / 2) * width, vals, width, label=label)
        ax.set_xticks(x, methods, rotation=30, ha="right")
        ax.set_ylabel("degrees (mean over sets)")
        name = Path(source).name or source
        ax.set_title(f"{name} ({'BROAD, 6-D' if kind == 'broad' else 'vs VICON'})")
        finite = [per[m].get(k, math.nan) for m in methods for k, _ in keys]
        finite = [v for v in finite if math.isfinite(v)]
        if finite and max(finite) > 8 * np.median(finite):
            ax.set_yscale("log")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# CLI


def run(args: argparse.Namespace) -> int:
    """Entry point of ``imu-panorama compare``."""
    from core.io import atomic_write_bytes

    outputs = [p for p in (args.out, args.json, args.plot) if p is not None]
    if not args.force:
        for p in outputs:
            if Path(p).exists():
                raise OutputExistsError(p)
    for d in args.data:
        if not Path(d).is_dir():
            raise DataError(d, "not a directory")
    rows, notes = compare(list(args.data), args.methods, sets=args.sets, calib=args.calib,
                          clock_offset=args.clock_offset, quiet=args.quiet,
                          camera=not args.no_camera)
    md = markdown(rows, notes)
    if args.out is not None:
        atomic_write_bytes(args.out, md.encode(), force=args.force)
    if args.json is not None:
        atomic_write_bytes(args.json, to_json(rows, notes).encode(), force=args.force)
    if args.plot is not None:
        atomic_write_bytes(args.plot, bar_chart(rows), force=args.force)
    if args.out is None or not args.quiet:
        print(md)
    return 0
