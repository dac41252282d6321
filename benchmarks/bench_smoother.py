"""Speed of the Gauss-Newton smoother against offline VQF, measured in the same run.

    PYTHONPATH=. python benchmarks/bench_smoother.py                 # BROAD 01 + course set 1
    PYTHONPATH=. python benchmarks/bench_smoother.py --reference     # + the old solver, and
                                                                     #   the max difference to it
    PYTHONPATH=. python benchmarks/bench_smoother.py --repeats 5 --broad 06 24

For each recording it prints the whole ``estimate(samples, "smoother")`` time (what the CLI
reports as ``estimate_seconds``: problem set-up, initial integration and the Gauss-Newton
iterations), offline VQF's time on the same samples (``core.baselines.vqf_offline``, the C++
``vqf.offlineVQF``), their ratio, and the smoother's per-step breakdown (assembly of the
banded normal equations / banded Cholesky factorisation + solve / line search: retraction,
residuals and cost of the trial steps; on the compiled path without priors the factorisation
and forward substitution run inside the assembly, "solve" is the back substitution, and the
first step's assembly is part of the set-up). Figures are the best of ``--repeats`` runs, wall clock
and CPU time (``time.process_time``, less sensitive to other processes on a shared machine);
the load average before and after is printed: compare ratios within one run.

The first smoother call in the process is timed on its own (not in the best-of): with numba
installed it includes loading the compiled code from ``core/__pycache__`` (what every CLI run
pays), or compiling it when that cache is empty (``--cold`` deletes it first); the numba
import itself is timed in a fresh interpreter. ``--numpy`` also times the numpy fallback.

``--reference`` also runs the pre-rewrite solver (``tests/smoother_reference.py``: per-term
block assembly + LAPACK banded Cholesky of bandwidth 17) and prints the largest orientation
difference between the two trajectories (issue 12 requires < 1e-6 rad).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from core import quaternion as quat  # noqa: E402
from core.data import ImuSamples  # noqa: E402
from core.estimators import estimate  # noqa: E402
from core.initial import initial_orientation  # noqa: E402
from core.smoother import Smoother  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"


def _best(fn, repeats: int) -> tuple[float, float, object]:
    """(best wall s, best CPU s, last result) of ``repeats`` calls of ``fn()``."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        cpus.append(time.process_time() - c)
        walls.append(time.perf_counter() - w)
    return min(walls), min(cpus), out


def _recordings(args: argparse.Namespace) -> list[tuple[str, ImuSamples]]:
    out: list[tuple[str, ImuSamples]] = []
    broad = Path(args.shared) / "broad"
    for key in args.broad:
        paths = sorted(broad.glob(f"{key}_*.mat"))
        if not paths:
            print(f"BROAD trial {key} not found under {broad}; skipped")
            continue
        from core.io import load_broad

        out.append((f"BROAD {paths[0].stem}", load_broad(paths[0]).samples))
    for key in args.course:
        imu = Path(args.shared) / "ece276a" / "imu" / f"imuRaw{key}.p"
        if not imu.exists():
            print(f"course set {key} not found ({imu}); skipped")
            continue
        from core.calibration import calibrate, default_calibration
        from core.io import load_imu

        samples, _ = calibrate(load_imu(imu), default_calibration())
        out.append((f"ECE276A set {key}", samples))
    return out


def _first_call(samples: ImuSamples, q0: np.ndarray) -> None:
    """Time the process's first smoother call (numba cache load or compile)."""
    from core.smoother import JIT_MIN_SAMPLES, _jit_module

    if _jit_module() is None or len(samples) < JIT_MIN_SAMPLES:
        print("  numpy path (numba not installed or fewer than JIT_MIN_SAMPLES samples)")
        return
    w, c = time.perf_counter(), time.process_time()
    estimate(samples, "smoother", q0=q0)
    w, c = time.perf_counter() - w, time.process_time() - c
    print(f"  first call in this process (numba code load or compile + the solve): "
          f"{w:.3f} s wall ({c:.3f} s CPU)")


def _numba_import_seconds() -> float:
    import subprocess

    code = "import time; t = time.perf_counter(); import numba; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    return float(out.stdout.strip() or "nan")


def run_one(name: str, samples: ImuSamples, repeats: int, reference: bool,
            numpy_path: bool = False, first: bool = False) -> None:
    q0 = initial_orientation(samples)
    print(f"\n{name}: T = {len(samples)}")
    if first:
        _first_call(samples, q0)
    try:
        from core.baselines import run_baseline

        v_wall, v_cpu, _ = _best(lambda: run_baseline("vqf_offline", samples, q0), repeats)
    except Exception as err:  # noqa: BLE001 - vqf is an optional extra
        v_wall = v_cpu = float("nan")
        print(f"  offline VQF unavailable ({err})")
    s_wall, s_cpu, res = _best(lambda: estimate(samples, "smoother", q0=q0), repeats)
    print(f"  smoother, whole estimate: {s_wall:.3f} s wall ({s_cpu:.3f} s CPU), "
          f"{res.iterations} Gauss-Newton steps")
    print(f"  offline VQF:              {v_wall:.3f} s wall ({v_cpu:.3f} s CPU)")
    print(f"  ratio smoother / VQF:     {s_wall / v_wall:.1f}x wall ({s_cpu / v_cpu:.1f}x CPU)")

    if numpy_path:
        def numpy_run() -> object:
            return Smoother(samples, q0, use_jit=False).run()

        n_wall, n_cpu, _ = _best(numpy_run, repeats)
        print(f"  numpy fallback (Smoother.run): {n_wall:.3f} s wall ({n_cpu:.3f} s CPU)")

    # per-step breakdown of one more run (best-of is not meaningful per part)
    t0 = time.perf_counter()
    sm = Smoother(samples, q0)
    t_init = time.perf_counter() - t0
    sm.run()
    k = max(sm.iterations, 1)
    parts = ", ".join(f"{key} {1e3 * v / k:.1f}" for key, v in sm.timings.items())
    print(f"  per step (ms): {parts}; set-up (problem + integration + first cost) "
          f"{1e3 * t_init:.1f} ms")
    if reference:
        import smoother_reference

        r_wall, r_cpu, q_ref = _best(lambda: smoother_reference.reference_smooth(samples, q0), 1)
        rel = quat.multiply(quat.conjugate(q_ref), res.quat)  # 2 asin|vec|: exact near 0
        diff = float(np.max(2 * np.arcsin(np.minimum(np.linalg.norm(rel[:, 1:], axis=1), 1))))
        print(f"  old solver (tests/smoother_reference.py): {r_wall:.3f} s wall "
              f"({r_cpu:.3f} s CPU): {r_wall / s_wall:.1f}x slower; max orientation "
              f"difference {diff:.2e} rad")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", default=str(SHARED), help="shared data folder")
    parser.add_argument("--broad", nargs="*", default=["01"], help="BROAD trial numbers")
    parser.add_argument("--course", nargs="*", default=["1"], help="ECE276A set numbers")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--reference", action="store_true",
                        help="also run the old solver and compare the trajectories")
    parser.add_argument("--numpy", action="store_true", help="also time the numpy fallback")
    parser.add_argument("--cold", action="store_true",
                        help="delete numba's cache of core.smoother_jit first (compile time)")
    args = parser.parse_args()
    if args.cold:
        for f in (ROOT / "core" / "__pycache__").glob("smoother_jit.*.nb[ic]"):
            f.unlink()
    print(f"numba import in a fresh interpreter: {_numba_import_seconds():.3f} s")
    print(f"load average before: {os.getloadavg()[0]:.2f} (2-core machine: "
          "figures are reliable below ~1.5)")
    recs = _recordings(args)
    if not recs:
        print("no recordings found")
        return 1
    for i, (name, samples) in enumerate(recs):
        run_one(name, samples, args.repeats, args.reference, args.numpy, first=i == 0)
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
