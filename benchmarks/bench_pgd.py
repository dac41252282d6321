"""Speed of the PGD seed estimator: ms per iteration, compile time, scaling in T.

    PYTHONPATH=. python benchmarks/bench_pgd.py            # full: T = 5645 (set 1) + 5k/50k/500k
    PYTHONPATH=. python benchmarks/bench_pgd.py --quick    # T = 5645 and 5k/50k only

Prints, for both gradient paths (``analytic`` closed form, the default; ``autodiff`` JAX
reverse mode, the reference), the compile time and the time per iteration after compilation
(best and median of several timed runs of fused chunks), the speed ratio measured in the same
run, the machine load (``os.getloadavg``) before and after, and the peak resident memory.
The time per iteration is a wall-clock figure on a shared machine: compare ratios within one
run, and read it together with the load. CPU time (``time.process_time``, all threads of this
process) is printed beside it: it is much less sensitive to other processes' load.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import quaternion as quat  # noqa: E402
from core.data import ImuSamples  # noqa: E402
from core.integration import integrate  # noqa: E402
from core.optimizer import PGDConfig, PGDOptimizer  # noqa: E402

SET1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "ece276a"


def synthetic(n: int, seed: int = 0) -> tuple[ImuSamples, np.ndarray]:
    """A rotating-rig-like recording of ``n`` samples (6-14 ms steps, noisy biased IMU)."""
    rng = np.random.default_rng(seed)
    ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.006, 0.014, n - 1))])
    rate = np.stack([0.6 * np.sin(0.7 * ts), 0.5 * np.sin(0.45 * ts + 1.0),
                     0.9 + 0.5 * np.sin(0.2 * ts)], axis=1)
    q = integrate(ImuSamples("truth", ts, rate, np.zeros((n, 3))), quat.identity())
    gyro = rate + 0.02 + 0.01 * rng.normal(size=(n, 3))
    acc = quat.rotate(quat.conjugate(q), np.array([0.0, 0.0, 1.0])) + 0.03 * rng.normal(size=(n, 3))
    return ImuSamples(f"synthetic T={n}", ts, gyro, acc), q[0]


def course_set1() -> tuple[ImuSamples, np.ndarray] | None:
    """Set 1 through the project's loader and shipped calibration, if the data is present."""
    imu = SET1 / "imu" / "imuRaw1.p"
    if not imu.exists():
        return None
    from core.calibration import calibrate, default_calibration
    from core.initial import initial_orientation
    from core.io import load_imu

    samples, _ = calibrate(load_imu(imu), default_calibration())
    return samples, initial_orientation(samples)


def time_path(samples: ImuSamples, q0: np.ndarray, gradient: str, iters: int, repeats: int,
              chunk: int = 10) -> dict[str, float]:
    """Compile once, then time ``repeats`` runs of ``iters`` iterations (fresh state each)."""
    cfg = PGDConfig(learning_rate=0.02, gradient=gradient, chunk=chunk)
    first = PGDOptimizer(samples, q0, cfg)
    c0 = time.process_time()
    first.compile()
    compile_cpu = time.process_time() - c0
    compile_s = first.compile_seconds
    per_iter, cpu_iter = [], []
    for _ in range(repeats):
        opt = PGDOptimizer(samples, q0, cfg)  # compiled chunk is cached: no recompilation
        opt.compile()
        c0 = time.process_time()
        opt.run(iters)
        cpu_iter.append((time.process_time() - c0) / max(opt.iteration, 1))
        per_iter.append(opt.optimize_seconds / max(opt.iteration, 1))
        assert opt.trace_count == 1
    return {"compile_s": compile_s, "compile_cpu_s": compile_cpu,
            "best_ms": 1e3 * min(per_iter), "median_ms": 1e3 * statistics.median(per_iter),
            "cpu_ms": 1e3 * statistics.median(cpu_iter), "final_cost": opt.cost_history[-1].total}


def fmt_load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip T = 500k")
    ap.add_argument("--iters", type=int, default=200, help="iterations per timed run (T ~ 5k)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {fmt_load()}")
    real = course_set1()
    if real is not None:
        samples, q0 = real
        label = f"course set 1 (T = {len(samples)})"
    else:
        samples, q0 = synthetic(5645)
        label = "synthetic (T = 5645; set 1 not found)"
    print(f"\n== one PGD iteration on {label}, float32, chunk = 10 ==")
    res = {}
    for gradient in ("analytic", "autodiff"):
        r = time_path(samples, q0, gradient, args.iters, args.repeats)
        res[gradient] = r
        print(f"{gradient:9s}: {r['best_ms']:.3f} ms/iteration wall (median {r['median_ms']:.3f}; "
              f"CPU {r['cpu_ms']:.3f} ms), compile {r['compile_s']:.2f} s wall "
              f"({r['compile_cpu_s']:.2f} s CPU), final cost {r['final_cost']:.4f}")
    print(f"speed-up analytic vs autodiff (same run): "
          f"x{res['autodiff']['median_ms'] / res['analytic']['median_ms']:.1f}")

    sizes = [5_000, 50_000] + ([] if args.quick else [500_000])
    print("\n== scaling in T (synthetic), analytic path ==")
    print(f"{'T':>8} {'ms/iter':>9} {'CPU ms/iter':>12} {'ns/sample/iter':>15} {'compile s':>10}")
    rows = []
    for n in sizes:
        s, q0n = synthetic(n)
        iters = max(20, int(args.iters * 5_000 / n))
        r = time_path(s, q0n, "analytic", iters, max(2, args.repeats // 2))
        rows.append((n, r))
        print(f"{n:8d} {r['best_ms']:9.3f} {r['cpu_ms']:12.3f} {1e6 * r['best_ms'] / n:15.1f} "
              f"{r['compile_s']:10.2f}")
    if len(rows) > 1:
        (n0, r0), (n1, r1) = rows[0], rows[-1]
        print(f"time ratio T={n1}/T={n0}: x{r1['best_ms'] / r0['best_ms']:.1f} "
              f"for x{n1 / n0:.0f} samples (linear = x{n1 / n0:.0f})")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak resident memory of this process: {peak_mb:.0f} MB")
    print(f"after: {fmt_load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
