"""Reliability of the estimator entry points on hostile inputs (issue 6).

The loaders have their own fuzz suite (``tests/test_io_fuzz.py``) and hostile-pickle suite
(``tests/test_safe_pickle.py``); this file goes one step further down the data flow. The
containers in :mod:`core.data` do not validate, so the entry points behind the loaders --
``calibrate``, ``estimate``, ``evaluate_vicon`` and ``Stitcher.add`` -- are fed directly with
random shapes, NaN / inf, huge / negative / duplicate / decreasing timestamps, IMU and VICON
that do not overlap in time, camera frames of the wrong size or dtype, non-rotation matrices
and empty arrays. Each call either works -- and then its result satisfies the documented
invariants (shapes, finite values, unit quaternions, metrics in range) -- or raises one of
the project's own errors (:class:`core.errors.ImuPanoramaError`) with a one-line message.
No other exception escapes, and every example finishes within the hypothesis deadline.

The end-to-end checks go through files (loader -> calibrate -> estimate -> evaluate /
stitch) and through the app's upload handler (a hostile pickle is refused, runs nothing and
leaves the current dataset in place).
"""

from __future__ import annotations

import math
import os
import pickle
import time
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from core import quaternion as Q
from core.data import ImuSamples, RawImu, Vicon
from core.errors import DataError, ImuPanoramaError

FUZZ = settings(
    max_examples=80,
    deadline=timedelta(seconds=5),  # 2 shared cores; a hang would exceed it by far
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                           HealthCheck.data_too_large],
)

_SPECIAL = [np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, 5e-324]
#: timestamp offsets: course unix time, negative, beyond the loaders' 1e11 s limit, absurd
_OFFSETS = [0.0, 1.3e9, -5e3, 1e17, -1e300]
#: every call of an entry point must end within this many seconds (besides the deadline)
CASE_SECONDS = 5.0


def outcome(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[str, Any]:
    """Run ``fn``; return ``("ok", result)`` or ``("error", err)`` for an ImuPanoramaError.

    Any other exception propagates (and fails the test), as does a call slower than
    :data:`CASE_SECONDS`. The message of a project error must be one non-empty line.
    """
    t = time.perf_counter()
    try:
        with np.errstate(all="ignore"):
            result = fn(*args, **kwargs)
        kind = "ok"
    except ImuPanoramaError as err:
        msg = str(err)
        assert msg and "\n" not in msg and "Traceback" not in msg, repr(msg)
        result, kind = err, "error"
    elapsed = time.perf_counter() - t
    assert elapsed < CASE_SECONDS, f"{getattr(fn, '__name__', fn)} took {elapsed:.1f} s"
    if currently_in_test_context():
        event(f"{getattr(fn, '__name__', 'call')}: {kind}")
    return kind, result


# -------------------------------------------------------------------------------------------
# strategies


def _rng(draw: st.DrawFn) -> np.random.Generator:
    return np.random.default_rng(draw(st.integers(0, 2**32 - 1)))


TS_FAULTS = ("dup", "back", "nan", "inf", "huge", "constant", "reversed", "shape")


@st.composite
def timestamps(draw: st.DrawFn, n: int, fault: str | None = None) -> np.ndarray:
    """Increasing times at ~100 Hz from a course-like offset; with ``fault`` (drawn when None,
    "none" half of the time): a duplicate, a step back, NaN, inf, an offset beyond 1e11 s
    (ns clock) or -1e300, constant, reversed, or a wrong shape."""
    rng = _rng(draw)
    ts = draw(st.sampled_from([0.0, 1.3e9, -5e3])) + np.cumsum(rng.uniform(0.006, 0.014, n))
    if fault is None:
        fault = draw(st.sampled_from(("none",) * len(TS_FAULTS) + TS_FAULTS))
    if n >= 2 and fault in ("dup", "back", "nan", "inf"):
        i = int(rng.integers(1, n))
        ts[i] = {"dup": ts[i - 1], "back": ts[i - 1] - 1.0, "nan": np.nan, "inf": np.inf}[fault]
    elif fault == "huge":
        ts = ts + draw(st.sampled_from([1e17, -1e300]))
    elif fault == "constant":
        ts[:] = ts[0] if n else 0.0
    elif fault == "reversed":
        ts = ts[::-1].copy()
    elif fault == "shape":
        ts = draw(st.sampled_from([ts[:, None], ts[: max(n - 1, 0)], np.append(ts, ts[-1:] + 1)
                                   if n else ts]))
    return ts


@st.composite
def raw_imus(draw: st.DrawFn) -> RawImu:
    """Raw recordings; at most one fault per example (timestamps, counts shape or values)."""
    n = draw(st.sampled_from([0, 1, 2, 3, 7, 40, 150, 400]))
    rng = _rng(draw)
    fault = draw(st.sampled_from(["none"] * 4 + ["ts", "shape", "special", "scale"]))
    shape = (n, 6)
    if fault == "shape":
        shape = draw(st.sampled_from([(n, 5), (n, 7), (n,), (6, n), (n, 6, 1)]))
    scale = draw(st.sampled_from([200.0, 1e6])) if fault == "scale" else 2.0
    counts = 512.0 + rng.normal(scale=scale, size=shape)
    if n > 100 and fault == "none":
        counts[n // 3:, 3:] += rng.normal(scale=40.0, size=(n - n // 3, 3))  # motion after rest
    if fault == "special" and n:
        counts.flat[rng.integers(0, counts.size, 3)] = rng.choice(_SPECIAL, 3)
    ts = draw(timestamps(n, None if fault == "ts" else "none"))
    return RawImu("fuzz-imu", ts, counts)


@st.composite
def imu_samples(draw: st.DrawFn) -> ImuSamples:
    """Calibrated samples; at most one fault per example."""
    n = draw(st.sampled_from([0, 1, 2, 3, 7, 40, 150, 400]))
    rng = _rng(draw)
    fault = draw(st.sampled_from(["none"] * 6 + ["ts", "gyro_shape", "acc_shape", "special",
                                                 "fast", "no_gravity", "static_end"]))
    gyro = rng.normal(scale=0.5, size=(n, 3))
    acc = rng.normal(scale=0.02, size=(n, 3)) + (draw(st.sampled_from([[0, 0, 1.0],
                                                                       [0.5, 0, 0.8]])))
    if fault == "gyro_shape":
        gyro = draw(st.sampled_from([gyro[:, :2], gyro[:, 0], gyro[: max(n - 1, 0)],
                                     gyro[..., None]]))
    elif fault == "acc_shape":
        acc = draw(st.sampled_from([acc[:, :2], acc[1:], acc.T.copy()]))
    elif fault == "special" and n:
        target = draw(st.sampled_from([gyro, acc]))
        target.flat[rng.integers(0, target.size, 2)] = rng.choice(_SPECIAL, 2)
    elif fault == "fast":
        gyro *= draw(st.sampled_from([1e3, 1e8, 1e300]))
    elif fault == "no_gravity":
        acc[:] = 0.0
    sat = draw(st.sampled_from([None, np.zeros((n, 3), bool), rng.random((n, 3)) < 0.1]))
    static_end = draw(st.sampled_from([0, 1, n // 2, n, n + 5, -3])) \
        if fault == "static_end" else draw(st.sampled_from([0, min(n, 20)]))
    ts = draw(timestamps(n, None if fault == "ts" else "none"))
    return ImuSamples("fuzz-samples", ts, gyro, acc, sat, static_end)


def _unit(rng: np.random.Generator, m: int) -> np.ndarray:
    q = rng.normal(size=(m, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


R_FAULTS = ("zero", "reflect", "scale", "nan", "some_bad", "shape")


@st.composite
def rotation_stacks(draw: st.DrawFn, m: int, fault: str | None = None) -> np.ndarray:
    """(m, 3, 3) rotations; with ``fault`` (drawn when None, "none" half of the time): not
    rotations (zero, reflection, scaled, NaN, a third of them bad) or a wrong shape."""
    rng = _rng(draw)
    R = Q.to_matrix(_unit(rng, m)) if m else np.zeros((0, 3, 3))
    if fault is None:
        fault = draw(st.sampled_from(("none",) * len(R_FAULTS) + R_FAULTS))
    if fault == "zero":
        R = np.zeros_like(R)
    elif fault == "reflect":
        R = R * np.array([1.0, 1.0, -1.0])
    elif fault == "scale":
        R = R * draw(st.sampled_from([2.0, 1e300, 1e-300]))
    elif fault == "nan":
        R = R * np.nan
    elif fault == "some_bad" and m:
        R[rng.integers(0, m, size=max(1, m // 3))] = draw(st.sampled_from([0.0, np.nan, 7.0]))
    elif fault == "shape":
        R = draw(st.sampled_from([R[:, :2], R[: max(m - 1, 0)], R.reshape(m, 9)]))
    return R


@st.composite
def estimates(draw: st.DrawFn, ts_fault: str, quat_fault: str
              ) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.sampled_from([0, 1, 2, 5, 60, 300]))
    rng = _rng(draw)
    quat = _unit(rng, n)
    if quat_fault == "nan" and n:
        quat[rng.integers(0, n)] = np.nan
    elif quat_fault == "zero":
        quat = np.zeros_like(quat)
    elif quat_fault == "huge":
        quat = quat * 1e300
    elif quat_fault == "shape":
        quat = draw(st.sampled_from([quat[:, :3], quat[: max(n - 1, 0)], quat.ravel()]))
    return draw(timestamps(n, ts_fault)), quat


# -------------------------------------------------------------------------------------------
# invariants of successful results


def _check_samples(samples: ImuSamples, n: int) -> None:
    assert isinstance(samples, ImuSamples)
    assert len(samples) == n >= 2
    assert samples.gyro.shape == (n, 3) and samples.acc.shape == (n, 3)
    assert 0 <= samples.static_end <= n
    if samples.gyro_saturated is not None:
        assert samples.gyro_saturated.shape == (n, 3) and samples.gyro_saturated.dtype == bool


def _check_estimate(res: Any, samples: ImuSamples) -> None:
    n = len(samples)
    assert res.quat.shape == (n, 4) and res.ts.shape == (n,)
    assert np.all(np.isfinite(res.quat))
    np.testing.assert_allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-6)
    ts = np.asarray(samples.ts, dtype=np.float64)
    # a result is only acceptable for timestamps an estimator can use
    assert np.all(np.isfinite(ts)) and np.all(np.diff(ts) > 0), "estimated on broken times"
    assert np.all(np.isfinite(np.asarray(samples.gyro, dtype=np.float64)))


# -------------------------------------------------------------------------------------------
# calibrate


@FUZZ
@given(raw=raw_imus(), static=st.sampled_from(["auto", "auto", 0, "none", 5, -1, 10**9, "x"]))
def test_fuzz_calibrate(raw: RawImu, static: Any) -> None:
    from core.calibration import calibrate, default_calibration

    kind, res = outcome(calibrate, raw, default_calibration(), static=static)
    if kind == "ok":
        samples, report = res
        _check_samples(samples, np.asarray(raw.ts).shape[0])
        assert report.static_samples == samples.static_end
        assert 0.0 <= report.saturated_fraction <= 1.0


# -------------------------------------------------------------------------------------------
# estimate


@FUZZ
@given(samples=imu_samples(), q0=st.sampled_from([None, None, "identity", "zero", "nan",
                                                   "short", "unnormalised"]))
def test_fuzz_estimate_integrate(samples: ImuSamples, q0: str | None) -> None:
    from core.estimators import estimate

    q = {None: None, "identity": np.array([1.0, 0, 0, 0]), "zero": np.zeros(4),
         "nan": np.full(4, np.nan), "short": np.ones(3),
         "unnormalised": np.array([3.0, 0.1, -0.2, 0.4])}[q0]
    kind, res = outcome(estimate, samples, "integrate", q0=q)
    if kind == "ok":
        _check_estimate(res, samples)
    elif q0 in ("zero", "nan", "short") and len(samples) >= 2:
        assert isinstance(res, DataError)


@settings(FUZZ, max_examples=10, deadline=timedelta(seconds=30))
@given(samples=imu_samples(), lr=st.sampled_from([None, 1e-3, 0.1, 10.0, 1e6]))
def test_fuzz_estimate_pgd(samples: ImuSamples, lr: float | None) -> None:
    """PGD (a few iterations; the JIT compiles per length, so lengths come from a small set)."""
    pytest.importorskip("core.optimizer")
    from core.estimators import estimate

    kind, res = outcome_slow(estimate, samples, "pgd", iters=3, learning_rate=lr)
    if kind == "ok":
        _check_estimate(res, samples)
        assert res.iterations <= 3
        hist = res.cost_history
        assert hist.ndim == 1 and 1 <= hist.size <= 4


def outcome_slow(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[str, Any]:
    """:func:`outcome` with room for one JIT compilation (<= 25 s on the shared cores)."""
    global CASE_SECONDS
    saved, CASE_SECONDS = CASE_SECONDS, 25.0
    try:
        return outcome(fn, *args, **kwargs)
    finally:
        CASE_SECONDS = saved


def test_estimate_rejects_unusable_timestamps_and_shapes() -> None:
    """Deterministic versions of the fuzzed faults: each is a DataError naming the source."""
    from core.estimators import estimate

    n = 50
    ts = 1.3e9 + np.arange(n) * 0.01
    gyro = np.zeros((n, 3))
    acc = np.tile([0.0, 0.0, 1.0], (n, 1))
    bad_ts = {
        "duplicate": np.r_[ts[:10], ts[9], ts[11:]],
        "decreasing": ts[::-1].copy(),
        "nan": np.r_[ts[:5], np.nan, ts[6:]],
        "huge offset (ns clock)": ts * 1e9,
        "wrong length": ts[:-1],
    }
    for why, t in bad_ts.items():
        err = estimate_error(ImuSamples("set-x", t, gyro, acc), why)
        assert "set-x" in str(err), (why, str(err))
    for why, (g, a) in {"gyro (N, 2)": (gyro[:, :2], acc), "acc (N-1, 3)": (gyro, acc[1:]),
                        "gyro inf": (np.where(np.arange(n)[:, None] == 7, np.inf, gyro), acc),
                        "empty": (gyro[:0], acc[:0])}.items():
        t = ts[: g.shape[0]] if why == "empty" else ts
        estimate_error(ImuSamples("set-x", t, g, a), why)
    # the well-formed set works
    res = estimate(ImuSamples("set-x", ts, gyro, acc), "integrate")
    np.testing.assert_allclose(res.quat, np.tile(res.quat[0], (n, 1)), atol=1e-12)


def estimate_error(samples: ImuSamples, why: str) -> ImuPanoramaError:
    from core.estimators import estimate

    kind, res = outcome(estimate, samples, "integrate")
    assert kind == "error", f"{why}: estimate accepted it"
    return res


# -------------------------------------------------------------------------------------------
# evaluate_vicon


EVAL_FAULTS = ("est_ts", "est_quat", "vicon_ts", "vicon_rots", "other_clock", "partial",
               "clock_offset", "align_seconds")


@FUZZ
@given(fault=st.sampled_from(("none",) * 4 + EVAL_FAULTS), data=st.data())
def test_fuzz_evaluate_vicon(fault: str, data: st.DataObject) -> None:
    from core.evaluation import evaluate_vicon

    draw = data.draw
    ts, quat = draw(estimates("none" if fault != "est_ts" else None,
                              "none" if fault != "est_quat"
                              else draw(st.sampled_from(["nan", "zero", "huge", "shape"]))))
    m = draw(st.sampled_from([0, 1, 2, 30, 120]))
    vts = draw(timestamps(m, None if fault == "vicon_ts" else "none"))
    if fault == "other_clock":  # VICON from another session: no overlap at all
        vts = vts + draw(st.sampled_from([1e4, -1e4, 1.3e9]))
        fin_e = ts[np.isfinite(ts)] if ts.ndim == 1 else np.array([])
        fin_v = vts[np.isfinite(vts)]
        if fin_e.size and fin_v.size and fin_v.max() >= fin_e.min() and \
                fin_v.min() <= fin_e.max():  # the shift landed on the estimate's own clock
            vts = vts - fin_v.min() + fin_e.max() + 1e4
    elif ts.ndim == 1 and ts.size and np.all(np.isfinite(ts)) and m and np.isfinite(vts[0]):
        # on the estimate's clock; "partial": starting before or ending after the estimate
        shift = draw(st.sampled_from([-0.5, 0.3, 2.0])) if fault == "partial" else 0.0
        vts = ts[0] + (vts - vts[0]) + shift
    rots = draw(rotation_stacks(m, None if fault == "vicon_rots" else "none"))
    clock = draw(st.sampled_from([0.02, -1e4, np.nan, np.inf])) \
        if fault == "clock_offset" else 0.0
    align = draw(st.sampled_from([0.0, -1.0, np.nan, 1e9])) \
        if fault == "align_seconds" else 1.0
    vicon = Vicon("fuzz-vicon", vts, rots)
    kind, res = outcome(evaluate_vicon, ts, quat, vicon, clock_offset=clock,
                        align_seconds=align)
    if kind == "ok":
        for name in ("mae_deg", "rmse_deg"):
            values = getattr(res, name)
            assert set(values) == {"roll", "pitch", "yaw"}
            assert all(math.isfinite(v) and 0.0 <= v <= 180.0 for v in values.values()), values
        for a in values:
            assert res.mae_deg[a] <= res.rmse_deg[a] + 1e-9
        assert 0.0 <= res.geodesic_mean_deg <= 180.0 + 1e-9
        assert 1 <= res.n_matched <= m and res.n_matched + res.n_skipped == m
        assert res.t_start <= res.t_end and math.isfinite(res.yaw_offset_deg)
        # the matched frames are real rotations inside the estimate's time range
        assert fault not in ("other_clock",), "metrics from VICON that does not overlap"


def test_evaluate_vicon_without_time_overlap_says_so() -> None:
    """IMU and VICON on clocks 1e4 s apart: a DataError naming the VICON source and both
    time ranges (not a metric computed from nothing)."""
    from core.evaluation import evaluate_vicon

    rng = np.random.default_rng(1)
    ts = 1.3e9 + np.arange(200) * 0.01
    vicon = Vicon("viconRot9.p", ts + 1e4, Q.to_matrix(_unit(rng, 200)))
    kind, err = outcome(evaluate_vicon, ts, _unit(rng, 200), vicon)
    assert kind == "error" and isinstance(err, DataError)
    assert "viconRot9.p" in str(err) and "time range" in str(err)


def test_evaluate_vicon_skips_frames_that_are_not_rotations() -> None:
    """Zero / scaled / reflected matrices in a hand-built Vicon are skipped like NaN frames
    (the loader drops them; an in-memory Vicon must not turn them into metrics)."""
    from core.evaluation import evaluate_vicon

    rng = np.random.default_rng(2)
    ts = np.arange(100) * 0.01
    quat = _unit(rng, 100)
    rots = Q.to_matrix(quat)
    rots[10:20] = 0.0
    rots[30] *= 3.0
    rots[40] *= np.array([1.0, 1.0, -1.0])
    res = evaluate_vicon(ts, quat, Vicon("v", ts, rots), align_yaw=False)
    assert res.n_matched == 100 - 12 and res.n_skipped == 12
    assert res.geodesic_mean_deg < 1e-5
    kind, err = outcome(evaluate_vicon, ts, quat, Vicon("v", ts, np.zeros((100, 3, 3))))
    assert kind == "error"


# -------------------------------------------------------------------------------------------
# Stitcher.add


@pytest.fixture(scope="module")
def stitchers() -> dict[str, Any]:
    from core.panorama.projection import Cylindrical, Equirectangular
    from core.panorama.stitcher import Stitcher

    return {"spherical-last": Stitcher(Equirectangular(160, 80)),
            "cylindrical-mean": Stitcher(Cylindrical(160), blend="mean")}


@st.composite
def frames(draw: st.DrawFn) -> np.ndarray:
    h, w = 240, 320  # the default PinholeCamera
    rng = _rng(draw)
    kind = draw(st.sampled_from(["good"] * 9 + ["hw-swapped", "small", "empty", "rgba", "gray",
                                                "float", "int16", "non-contiguous", "4d"]))
    shape = {"hw-swapped": (w, h, 3), "small": (h // 2, w // 2, 3), "empty": (0, 0, 3),
             "rgba": (h, w, 4), "gray": (h, w), "4d": (1, h, w, 3)}.get(kind, (h, w, 3))
    f = rng.integers(0, 256, size=shape, dtype=np.uint8)
    if kind == "float":
        return f.astype(np.float32) / 255
    if kind == "int16":
        return f.astype(np.int16)
    if kind == "non-contiguous":
        return np.ascontiguousarray(np.concatenate([f, f], axis=1))[:, ::2]
    return f


@FUZZ
@given(frame=frames(), R=st.sampled_from(["none"] * 6 + list(R_FAULTS)).flatmap(
    lambda f: rotation_stacks(1, f)), which=st.sampled_from(["spherical-last",
                                                                      "cylindrical-mean"]))
def test_fuzz_stitcher_add(stitchers: dict[str, Any], frame: np.ndarray, R: np.ndarray,
                           which: str) -> None:
    st_ = stitchers[which]
    R1 = R[0] if R.ndim == 3 and R.shape[0] == 1 else R
    before = st_.image().copy()
    counts = st_.frames_added + st_.frames_outside
    kind, res = outcome(st_.add, frame, R1)
    after = st_.image()
    assert after.shape == (st_.height, st_.width, 4) and after.dtype == np.uint8
    assert 0.0 <= st_.coverage <= 1.0 + 1e-9
    if kind == "ok":
        assert isinstance(res, bool)
        assert st_.frames_added + st_.frames_outside == counts + 1
        # only a real rotation may be placed on the panorama
        R1 = np.asarray(R1, dtype=np.float64)
        assert np.allclose(R1.T @ R1, np.eye(3), atol=1e-3) and np.linalg.det(R1) > 0
    else:
        # a refused frame leaves the panorama as it was
        assert st_.frames_added + st_.frames_outside == counts
        np.testing.assert_array_equal(after, before)


# -------------------------------------------------------------------------------------------
# end to end through files


@pytest.fixture(scope="module")
def rig() -> Any:
    from core.synthetic import make_rig

    return make_rig(seed=3, duration_s=12.0, with_camera=False)


def _pickle(path: Path, obj: Any) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=2))
    return path


def test_files_without_time_overlap_end_in_one_line_error(tmp_path: Path, rig: Any) -> None:
    """IMU and VICON files from different sessions (VICON clock 1 h later): loading,
    calibration and estimation work; evaluation is a one-line DataError naming the file."""
    from core import io
    from core.calibration import calibrate
    from core.estimators import estimate
    from core.evaluation import evaluate_vicon

    raw, vic = rig.raw_imu, rig.vicon
    imu_p = _pickle(tmp_path / "imuRaw1.p", np.vstack([raw.ts[None], raw.counts.T]))
    vic_p = _pickle(tmp_path / "viconRot1.p",
                    {"rots": np.moveaxis(vic.rots, 0, -1), "ts": (vic.ts + 3600.0)[None]})
    samples, _ = calibrate(io.load_imu(imu_p), rig.calibration)
    res = estimate(samples, "integrate")
    kind, err = outcome(evaluate_vicon, res.ts, res.quat, io.load_vicon(vic_p))
    assert kind == "error" and "viconRot1.p" in str(err)
    # with the right clock the same files give a metric
    _pickle(tmp_path / "viconRot2.p", {"rots": np.moveaxis(vic.rots, 0, -1), "ts": vic.ts[None]})
    ok = evaluate_vicon(res.ts, res.quat, io.load_vicon(tmp_path / "viconRot2.p"))
    assert ok.n_matched > 100


def test_camera_frames_of_the_wrong_size_are_refused_by_the_stitch(tmp_path: Path,
                                                                   rig: Any) -> None:
    """A camera file whose frames are not the camera model's size loads (the loader does not
    know the model) but stitching it is a one-line DataError, and the panorama stays empty."""
    from core import io
    from core.data import Trajectory
    from core.panorama.pipeline import stitch_trajectory
    from core.panorama.projection import Equirectangular
    from core.panorama.stitcher import Stitcher

    k = 5
    cam_ts = rig.raw_imu.ts[100:100 + k]
    cam = {"cam": np.zeros((120, 160, 3, k), np.uint8), "ts": cam_ts[None]}
    camera = io.load_camera(_pickle(tmp_path / "cam1.p", cam))
    traj = Trajectory(rig.truth.ts, rig.truth.quat)
    stitcher = Stitcher(Equirectangular(160, 80))
    kind, err = outcome(stitch_trajectory, camera, traj, stitcher)
    assert kind == "error" and "(240, 320, 3)" in str(err)
    assert stitcher.frames_added == 0 and stitcher.coverage == 0.0


# -------------------------------------------------------------------------------------------
# the app's upload path


def _hostile_pickles(marker: Path) -> dict[str, bytes]:
    """Pickles whose loading would create ``marker`` (through os.system, eval, Popen, and a
    global hidden inside a dict of arrays)."""
    import subprocess

    cmd = f"touch {marker}"

    class System:
        def __reduce__(self) -> Any:
            return (os.system, (cmd,))

    class Eval:
        def __reduce__(self) -> Any:
            return (eval, (f"open({str(marker)!r}, 'w').close()",))

    class Popen:
        def __reduce__(self) -> Any:
            return (subprocess.Popen, (["touch", str(marker)],))

    ts = np.arange(10.0)[None]
    out: dict[str, bytes] = {}
    for proto in (0, 2, 4, 5):
        out[f"os.system p{proto}"] = pickle.dumps(System(), protocol=proto)
        out[f"eval p{proto}"] = pickle.dumps(Eval(), protocol=proto)
        out[f"Popen p{proto}"] = pickle.dumps(Popen(), protocol=proto)
        out[f"nested p{proto}"] = pickle.dumps(
            {"vals": np.zeros((6, 10)), "ts": ts, "x": [(1, {"y": System()})]}, protocol=proto)
    return out


def test_hostile_upload_is_refused_and_runs_nothing(tmp_path: Path) -> None:
    """Every hostile pickle through :func:`app.dataset.load_uploaded` (each kind) is a
    DataError naming the uploaded file; the marker file is never created. Control: plain
    ``pickle.loads`` of one payload does create it."""
    from app.dataset import load_uploaded

    marker = tmp_path / "pwned"
    payloads = _hostile_pickles(marker)
    for (why, blob) in payloads.items():
        for kind in ("imu", "vicon", "camera"):
            with pytest.raises(DataError) as ei:
                load_uploaded(kind, "imuRaw1.p", blob)
            msg = str(ei.value)
            assert msg.startswith("imuRaw1.p:") and "\n" not in msg, (why, msg)
            assert "refused global" in msg or "unknown key" in msg or "not" in msg, (why, msg)
            assert not marker.exists(), f"{why} ran code through the {kind} upload"
    pickle.loads(payloads["os.system p2"])  # control: the payload is live
    assert marker.exists()


def test_hostile_and_broken_uploads_leave_the_current_dataset(tmp_path: Path) -> None:
    """Through :class:`app.state.AppState`: after a good IMU upload, hostile, oversized,
    empty, truncated and wrong-suffix uploads each raise a DataError; the current dataset
    (same object, same samples) and the dataset list are unchanged, and no marker appears."""
    pytest.importorskip("core.optimizer")
    from app.dataset import build_dataset
    from app.state import AppState
    from core.synthetic import make_rig

    rig = make_rig(seed=4, duration_s=6.0, with_camera=False)
    ds = build_dataset("base", rig.raw_imu, rig.vicon, calibration=rig.calibration)
    state = AppState({"base": lambda: ds}, upload_limit=200_000)
    try:
        state.start()
        good = pickle.dumps(np.vstack([rig.raw_imu.ts[None], rig.raw_imu.counts.T]), protocol=2)
        assert len(good) < 200_000
        state.upload("imu", "imuRaw7.p", good)
        current = state.dataset
        assert current is not None and current.name == "upload: imuRaw7.p"
        names = list(state.dataset_names)
        marker = tmp_path / "pwned"
        bad = {f"hostile {k}": v for k, v in _hostile_pickles(marker).items() if "p2" in k}
        bad |= {"oversized": b"\x80\x02" + b"x" * 200_001, "empty": b"",
                "truncated": good[: len(good) // 2], "random": os.urandom(5000)}
        for why, blob in bad.items():
            for kind in ("imu", "vicon", "camera"):
                with pytest.raises(DataError) as ei:
                    state.upload(kind, "evil.p", blob)
                assert "\n" not in str(ei.value) and str(ei.value).startswith("evil.p"), why
                if why == "oversized":
                    assert "limit" in str(ei.value)
                assert state.dataset is current, f"{why} ({kind}) replaced the dataset"
                assert state.dataset_names == names
        with pytest.raises(DataError, match="unsupported file type"):
            state.upload("imu", "imuRaw1.exe", good)
        assert not marker.exists()
        assert state.dataset is current and np.shares_memory(state.dataset.samples.ts,
                                                              current.samples.ts)
    finally:
        state.close()
