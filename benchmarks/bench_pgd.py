"""Speed of the PGD seed estimator: ms per iteration, compile time, scaling in T.

    PYTHONPATH=. python benchmarks/bench_pgd.py            # full: T = 5645 (set 1) + 5k/50k/500k
    PYTHONPATH=. python benchmarks/bench_pgd.py --quick    # T = 5645 and 5k/50k only
    PYTHONPATH=. python benchmarks/bench_pgd.py --outside  # only the "from outside" section

Prints, for both gradient paths (``analytic`` closed form, the default; ``autodiff`` JAX
reverse mode, the reference), the compile time and the time per iteration after compilation
(best and median of several timed runs of fused chunks), the speed ratio measured in the same
run, the machine load (``os.getloadavg``) before and after, and the peak resident memory.
The time per iteration is a wall-clock figure on a shared machine: compare ratios within one
run, and read it together with the load. CPU time (``time.process_time``, all threads of this
process) is printed beside it: it is much less sensitive to other processes' load.

The first section measures PGD *from outside*: ``imu-panorama estimate --method pgd --tol 0``
run in this process through the CLI's own entry point (``app.cli.main.main``, progress bar
on, JSON report written) with 20,200 and with 200 iterations; the difference of the two wall
times over 20,000 is the per-iteration cost a user pays (loading, compilation, evaluation and
the report cancel out). Beside it: the optimizer's own figure (the report's
``optimize_seconds / iterations``) and a reference, a fused ``jit(value_and_grad)`` step
(autodiff gradient and the projected update in one jitted call, one call per iteration) on
the same recording, 1,500 iterations before and after the CLI runs (seconds each, so it sees
the machine's load as the long run does); the ratio reference / outside is the figure of
merit (issue 12: >= 5), in wall and in CPU time (the steadier one on a shared machine).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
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


def _cli_estimate(imu: Path | None, iters: int, work: Path) -> tuple[float, float, dict]:
    """Wall and CPU time of one ``imu-panorama estimate --method pgd --tol 0``, its report."""
    from app.cli.main import main as cli_main

    report = work / f"report-{iters}-{time.perf_counter_ns()}.json"
    src = ["--imu", str(imu)] if imu is not None else ["--synthetic"]
    argv = ["estimate", *src, "--method", "pgd", "--tol", "0", "--iters", str(iters),
            "--report", str(report)]
    sink = io.StringIO()
    t0, c0 = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        code = cli_main(argv)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    if code != 0:
        raise SystemExit(f"estimate failed ({code}): {sink.getvalue()[-500:]}")
    return seconds, cpu, json.loads(report.read_text())


def reference_ms(samples: ImuSamples, q0: np.ndarray, iters: int = 300) -> tuple[float, float]:
    """(wall, CPU) ms per iteration of a fused ``jit(value_and_grad)`` PGD step (autodiff),
    one call per iteration, float32, on ``samples``."""
    from core.cost import SeedCost, pack, prepare_inputs

    cost = SeedCost()
    inputs = prepare_inputs(samples, q0)
    n = inputs.n
    Q = jnp.asarray(pack(integrate(samples, q0)), jnp.float32)

    @jax.jit
    def step(Q: jax.Array, lr: jax.Array) -> tuple[jax.Array, jax.Array]:
        vals, g = cost.value_and_grad(Q, inputs, gradient="autodiff")
        un = [Q[k, 1:n] - lr * g[k] for k in range(4)]
        inv = jax.lax.rsqrt(un[0] * un[0] + un[1] * un[1] + un[2] * un[2] + un[3] * un[3])
        for k in range(4):
            Q = Q.at[k, 1:n].set(un[k] * inv)
        return Q, vals

    lr = jnp.float32(0.02)
    jax.block_until_ready(step(Q, lr))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(iters):
        Q, _vals = step(Q, lr)
    jax.block_until_ready(Q)
    return (1e3 * (time.perf_counter() - t0) / iters, 1e3 * (time.process_time() - c0) / iters)


def outside_section(samples: ImuSamples, q0: np.ndarray, imu: Path | None,
                    long_iters: int = 20_200, short_iters: int = 200) -> dict[str, float]:
    """PGD through the CLI: (long - short run) / (long - short iterations), the report's own
    figure and the reference, in the same run."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="bench-pgd-") as d:
        work = Path(d)
        _cli_estimate(imu, short_iters, work)  # warm-up: imports, compilation
        ref_before, ref_cpu_before = reference_ms(samples, q0, iters=1500)
        short_s, short_cpu, _ = _cli_estimate(imu, short_iters, work)
        long_s, long_cpu, rep = _cli_estimate(imu, long_iters, work)
        ref_after, ref_cpu_after = reference_ms(samples, q0, iters=1500)
    d_iters = long_iters - short_iters
    outside = 1e3 * (long_s - short_s) / d_iters
    outside_cpu = 1e3 * (long_cpu - short_cpu) / d_iters
    own = 1e3 * rep["optimize_seconds"] / max(rep["iterations"], 1)
    ref = 0.5 * (ref_before + ref_after)
    ref_cpu = 0.5 * (ref_cpu_before + ref_cpu_after)
    print(f"outside (estimate --method pgd --tol 0, {long_iters} vs {short_iters} iterations): "
          f"{outside:.3f} ms/iteration wall ({long_s:.2f} s vs {short_s:.2f} s), "
          f"{outside_cpu:.3f} ms CPU")
    print(f"optimizer's own figure (report optimize_seconds / iterations): {own:.3f} ms/iteration")
    print(f"reference fused jit(value_and_grad) step: {ref:.3f} ms/iteration wall "
          f"(before {ref_before:.3f}, after {ref_after:.3f}), {ref_cpu:.3f} ms CPU")
    print(f"ratio reference / outside: x{ref / outside:.1f} wall, x{ref_cpu / outside_cpu:.1f} "
          f"CPU (target >= 5); outside / own: x{outside / own:.2f}; chunk used by the "
          f"command: {rep['method_info']['config']['chunk']}")
    return {"outside_ms": outside, "outside_cpu_ms": outside_cpu, "own_ms": own,
            "reference_ms": ref, "reference_cpu_ms": ref_cpu}


def fmt_load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip T = 500k")
    ap.add_argument("--iters", type=int, default=200, help="iterations per timed run (T ~ 5k)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--outside", action="store_true", help="only the from-outside section")
    args = ap.parse_args()

    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {fmt_load()}")
    real = course_set1()
    if real is not None:
        samples, q0 = real
        label = f"course set 1 (T = {len(samples)})"
    else:
        samples, q0 = synthetic(5645)
        label = "synthetic (T = 5645; set 1 not found)"
    imu = SET1 / "imu" / "imuRaw1.p" if real is not None else None
    print(f"\n== PGD from outside on {label if imu else 'the synthetic rig'} ==")
    if imu is None:
        from core.calibration import calibrate
        from core.initial import initial_orientation
        from core.synthetic import make_rig

        rig = make_rig(seed=0, with_camera=False)
        samples, _ = calibrate(rig.raw_imu, rig.calibration)
        q0 = initial_orientation(samples)
    outside_section(samples, q0, imu)
    if args.outside:
        print(f"after: {fmt_load()}")
        return 0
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
