"""Property / fuzz tests of the loaders: any input either loads into a valid container or raises
one of the project's own errors with a one-line message naming the file. Nothing else escapes,
and each example finishes within the hypothesis deadline (no hang)."""

from __future__ import annotations

import io as _stdio
import pickle
import tempfile
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from core import io
from core.data import Camera, RawImu, Trajectory, Vicon
from core.errors import ImuPanoramaError
from core.safe_pickle import load_pickle

FUZZ = settings(
    max_examples=150,
    deadline=timedelta(seconds=3),  # generous: 2 shared cores; a hang would exceed it by far
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

_DTYPES = ["<f8", ">f8", "<f4", "<i2", ">i4", "<i8", "|u1", "<u8", "|b1", "<c16", "<U3", "|S2"]
_SPECIAL = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1.3e9, -1.0]


@st.composite
def arrays(draw: st.DrawFn, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Small arrays of many dtypes and shapes, with special values sprinkled in."""
    if shape is None:
        ndim = draw(st.integers(0, 4))
        shape = tuple(draw(st.lists(st.integers(0, 9), min_size=ndim, max_size=ndim)))
    dtype = np.dtype(draw(st.sampled_from(_DTYPES)))
    size = int(np.prod(shape))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    base = rng.normal(scale=draw(st.sampled_from([1.0, 500.0, 1e12])), size=size)
    if size and draw(st.booleans()):
        idx = rng.integers(0, size, size=draw(st.integers(1, 3)))
        base[idx] = rng.choice(_SPECIAL, size=idx.size)
    if dtype.kind in "US":
        return np.array([str(v)[:3] for v in base], dtype=dtype).reshape(shape)
    with np.errstate(all="ignore"):
        if dtype.kind in "iu":
            base = np.nan_to_num(base, nan=0, posinf=0, neginf=0)
            info = np.iinfo(dtype)
            base = np.clip(base, info.min, info.max)
        return base.astype(dtype).reshape(shape)


@st.composite
def timestamps(draw: st.DrawFn, n: int) -> np.ndarray:
    """Mostly increasing times, sometimes with a duplicate, a step back or a huge offset."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    offset = draw(st.sampled_from([0.0, 1.3e9, -5e3, 1e17, -1e300]))
    ts = offset + np.cumsum(rng.uniform(0.006, 0.014, n))
    fault = draw(st.sampled_from(["none", "none", "dup", "back", "nan"]))
    if n >= 2 and fault != "none":
        i = int(rng.integers(1, n))
        ts[i] = {"dup": ts[i - 1], "back": ts[i - 1] - 1.0, "nan": np.nan}[fault]
    shape = draw(st.sampled_from([(1, n), (n,), (n, 1), (n, 2)]))
    return ts if shape == (n,) else np.resize(ts, shape)


def _good_ts(draw: st.DrawFn, n: int) -> np.ndarray:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return draw(st.sampled_from([0.0, 1.3e9, -20.0])) + np.cumsum(rng.uniform(0.006, 0.014, n))


@st.composite
def imu_objects(draw: st.DrawFn) -> Any:
    n = draw(st.integers(0, 12))
    kind = draw(st.sampled_from(["valid", "valid", "array", "dict", "random"]))
    if kind == "valid":  # well-formed (so the success path is exercised), faults come later
        n = max(n, 2)
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        counts = rng.integers(0, 1024, size=(6, n)).astype(
            draw(st.sampled_from([np.float64, np.float32, np.int16, np.uint16])))
        if draw(st.booleans()):
            return np.vstack([_good_ts(draw, n), counts])
        return {"vals": counts, "ts": _good_ts(draw, n)[None]}
    if kind == "array":
        arr = draw(st.one_of(arrays((7, n)), arrays()))
        if arr.shape == (7, n) and arr.dtype.kind == "f" and draw(st.booleans()):
            arr = arr.copy()
            with np.errstate(over="ignore"):  # 1e308 into a float32 row: inf, on purpose
                arr[0] = np.ravel(draw(timestamps(n)))[:n]
        return arr
    if kind == "dict":
        obj = {"vals": draw(st.one_of(arrays((6, n)), arrays())), "ts": draw(timestamps(n))}
        return _perturb_keys(draw, obj)
    return draw(_plain_values)


@st.composite
def vicon_objects(draw: st.DrawFn) -> Any:
    m = draw(st.integers(0, 10))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    q, _ = np.linalg.qr(rng.normal(size=(m, 3, 3)))
    rots = np.moveaxis(q, 0, 2).copy()
    if m and draw(st.booleans()):
        rots[..., rng.integers(0, m)] = draw(st.sampled_from([np.nan, np.inf, 2.0, 0.0]))
    rots = draw(st.sampled_from([rots, rots.astype(np.float32), np.moveaxis(rots, 2, 0)]))
    if draw(st.booleans()):
        rots = draw(arrays())
    return _perturb_keys(draw, {"rots": rots, "ts": draw(timestamps(m))})


@st.composite
def camera_objects(draw: st.DrawFn) -> Any:
    k = draw(st.integers(0, 5))
    if draw(st.booleans()):  # well-formed
        k = max(k, 1)
        shape = (draw(st.integers(1, 5)), draw(st.integers(1, 5)), 3, k)
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        cam = rng.integers(0, 256, size=shape).astype(np.uint8)
        return {"cam": cam if draw(st.integers(0, 4)) else draw(arrays(shape)),
                "ts": _good_ts(draw, k)[None]}
    h, w, c = draw(st.integers(0, 6)), draw(st.integers(0, 6)), draw(st.sampled_from([3, 3, 1, 4]))
    dtype = draw(st.sampled_from([np.uint8, np.uint8, np.float32, np.int16]))
    cam = np.zeros((h, w, c, k), dtype=dtype)
    if draw(st.booleans()):
        cam = cam.reshape(-1)[: max(cam.size - 1, 0)]
    return _perturb_keys(draw, {"cam": cam, "ts": draw(timestamps(draw(st.integers(0, 6))))})


_plain_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5),
              st.binary(max_size=8)),
    lambda children: st.one_of(st.lists(children, max_size=4),
                               st.dictionaries(st.text(max_size=4), children, max_size=4),
                               st.tuples(children, children)),
    max_leaves=10,
)


def _perturb_keys(draw: st.DrawFn, obj: dict[str, Any]) -> dict[Any, Any]:
    choice = draw(st.sampled_from(["keep", "keep", "drop", "extra", "rename"]))
    obj = dict(obj)
    if choice == "drop":
        obj.pop(draw(st.sampled_from(sorted(obj))))
    elif choice == "extra":
        obj[draw(st.sampled_from(["extra", "data", 3, ("t",)]))] = draw(_plain_values)
    elif choice == "rename":
        key = draw(st.sampled_from(sorted(obj)))
        obj[key.upper()] = obj.pop(key)
    return obj


def _encode(
    draw: st.DrawFn, obj: Any, formats: tuple[str, ...] = ("pickle", "npz", "npy")
) -> bytes:
    """Serialise as a pickle (any protocol), .npz or .npy, then maybe corrupt the bytes."""
    fmt = draw(st.sampled_from(formats))
    buf = _stdio.BytesIO()
    try:
        if fmt == "npz" and isinstance(obj, dict):
            np.savez(buf, **{str(k): np.asarray(v) for k, v in obj.items()})
        elif fmt == "npy" and isinstance(obj, np.ndarray):
            np.save(buf, obj)
        else:
            raise TypeError
        data = buf.getvalue()
    except (TypeError, ValueError):
        data = pickle.dumps(obj, protocol=draw(st.integers(0, pickle.HIGHEST_PROTOCOL)))
    corruption = draw(st.sampled_from(["none", "none", "none", "truncate", "flip", "append"]))
    if corruption == "truncate":
        data = data[: draw(st.integers(0, max(len(data) - 1, 0)))]
    elif corruption == "flip" and data:
        pos = draw(st.integers(0, len(data) - 1))
        data = data[:pos] + bytes([data[pos] ^ draw(st.integers(1, 255))]) + data[pos + 1 :]
    elif corruption == "append":
        data += draw(st.binary(min_size=1, max_size=16))
    return data


def _check_outcome(load: Callable[[Path], Any], path: Path) -> Any:
    """Run the loader; return the result or None if it raised a proper project error."""
    try:
        result = load(path)
    except ImuPanoramaError as err:
        msg = str(err)
        assert "\n" not in msg and msg.startswith(f"{path}: "), msg
        event(f"{load.__name__}: {type(err).__name__}")  # see --hypothesis-show-statistics
        return None
    event(f"{load.__name__}: loaded")
    return result
    # any other exception type propagates and fails the test


def _strictly_increasing_finite(ts: np.ndarray) -> None:
    assert ts.ndim == 1 and ts.dtype == np.float64
    assert np.isfinite(ts).all() and np.all(np.diff(ts) > 0)


@pytest.fixture(scope="module")
def work() -> Any:
    with tempfile.TemporaryDirectory(prefix="io-fuzz-") as d:
        yield Path(d)


@FUZZ
@given(data=st.data())
def test_fuzz_load_imu(work: Path, data: st.DataObject) -> None:
    path = work / "imu.p"
    path.write_bytes(_encode(data.draw, data.draw(imu_objects())))
    raw = _check_outcome(io.load_imu, path)
    if raw is not None:
        assert isinstance(raw, RawImu)
        _strictly_increasing_finite(raw.ts)
        assert raw.counts.shape == (len(raw.ts), 6) and len(raw.ts) >= 2
        assert np.isfinite(raw.counts).all() and raw.counts.dtype == np.float64


@FUZZ
@given(data=st.data())
def test_fuzz_load_vicon(work: Path, data: st.DataObject) -> None:
    path = work / "vicon.p"
    path.write_bytes(_encode(data.draw, data.draw(vicon_objects())))
    vicon = _check_outcome(io.load_vicon, path)
    if vicon is not None:
        assert isinstance(vicon, Vicon)
        _strictly_increasing_finite(vicon.ts)
        r = vicon.rots
        assert r.shape == (len(vicon.ts), 3, 3) and np.isfinite(r).all() and vicon.n_dropped >= 0
        np.testing.assert_allclose(np.einsum("mji,mjk->mik", r, r), np.broadcast_to(np.eye(3),
                                   r.shape), atol=2e-3)
        assert (np.linalg.det(r) > 0).all()


@FUZZ
@given(data=st.data())
def test_fuzz_load_camera(work: Path, data: st.DataObject) -> None:
    path = work / "cam.p"
    path.write_bytes(_encode(data.draw, data.draw(camera_objects())))
    cam = _check_outcome(io.load_camera, path)
    if cam is not None:
        assert isinstance(cam, Camera)
        _strictly_increasing_finite(cam.ts)
        k, h, w, c = cam.frames.shape
        assert k == len(cam.ts) >= 1 and h >= 1 and w >= 1 and c == 3
        assert cam.frames.dtype == np.uint8


@FUZZ
@given(data=st.data())
def test_fuzz_load_trajectory(work: Path, data: st.DataObject) -> None:
    n = data.draw(st.integers(0, 8))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    quat = rng.normal(size=(n, 4))
    if data.draw(st.booleans()):
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    obj: dict[str, Any] = {"ts": np.ravel(data.draw(timestamps(n)))[:n],
                           "quat": data.draw(st.sampled_from([quat, quat[:, :3], quat.T]))}
    if data.draw(st.booleans()):
        obj["quat"] = data.draw(arrays())
    formats: tuple[str, ...] = ("pickle", "npz", "npy")
    if data.draw(st.booleans()):  # well-formed, in the format save_trajectory writes
        obj = {"ts": _good_ts(data.draw, max(n, 1)), "quat": _unit(rng, max(n, 1))}
        formats = ("npz",)
    else:
        obj = _perturb_keys(data.draw, obj)
    path = work / "traj.npz"
    path.write_bytes(_encode(data.draw, obj, formats))
    traj = _check_outcome(io.load_trajectory, path)
    if traj is not None:
        assert isinstance(traj, Trajectory)
        _strictly_increasing_finite(traj.ts)
        assert traj.quat.shape == (len(traj.ts), 4)
        np.testing.assert_allclose(np.linalg.norm(traj.quat, axis=1), 1.0, atol=1e-12)


@FUZZ
@given(blob=st.binary(max_size=300))
def test_fuzz_random_bytes_everywhere(work: Path, blob: bytes) -> None:
    path = work / "blob.bin"
    path.write_bytes(blob)
    for load in (load_pickle, io.load_imu, io.load_vicon, io.load_camera, io.load_trajectory,
                 io.load_broad, io.load_imu_any):
        _check_outcome(load, path)


_VALID_PICKLES = [
    pickle.dumps({"vals": np.arange(60.0).reshape(6, 10), "ts": np.arange(10.0)[None]}, p)
    for p in range(pickle.HIGHEST_PROTOCOL + 1)
]


@FUZZ
@given(
    which=st.integers(0, len(_VALID_PICKLES) - 1),
    edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=1,
                   max_size=4),
)
def test_fuzz_mutated_pickle_streams(work: Path, which: int, edits: list[tuple[int, int]]) -> None:
    """Byte-level mutations of a valid IMU pickle: opcode soup must never escape as a crash."""
    data = bytearray(_VALID_PICKLES[which])
    for pos, value in edits:
        data[pos % len(data)] = value
    path = work / "mut.p"
    path.write_bytes(bytes(data))
    obj = _check_outcome(load_pickle, path)
    if obj is not None:
        _check_outcome(io.load_imu, path)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_fuzz_load_broad(work: Path, data: st.DataObject) -> None:
    n = data.draw(st.integers(0, 6))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    good: dict[str, Any] = {
        "imu_gyr": rng.normal(size=(n, 3)),
        "imu_acc": rng.normal(size=(n, 3)),
        "opt_quat": _unit(rng, n),
        "movement": np.ones((n, 1), np.uint8),
        "sampling_rate": np.array([[285.7]]),
    }
    fields: dict[str, Any] = {
        "imu_gyr": data.draw(st.one_of(arrays((n, 3)), arrays())),
        "imu_acc": data.draw(st.one_of(arrays((n, 3)), arrays())),
        "opt_quat": data.draw(st.one_of(arrays((n, 4)), arrays())),
        "movement": data.draw(st.one_of(arrays((n, 1)), arrays())),
        "sampling_rate": data.draw(st.one_of(st.just(np.array([[285.7]])), arrays())),
    }
    if data.draw(st.booleans()):  # well-formed except (sometimes) one field
        key = data.draw(st.sampled_from(sorted(good)))
        fields = {**good, key: fields[key]} if data.draw(st.booleans()) else good
    fields = {k: v for k, v in fields.items()
              if data.draw(st.integers(0, 9)) > 0 and v.dtype.kind not in "US" and v.ndim <= 2}
    buf = _stdio.BytesIO()
    try:
        scipy.io.savemat(buf, fields)
    except Exception:  # noqa: BLE001 - savemat cannot write every generated array
        return
    path = work / "trial.mat"
    path.write_bytes(buf.getvalue())
    trial = _check_outcome(io.load_broad, path)
    if trial is not None:
        s = trial.samples
        _strictly_increasing_finite(s.ts)
        assert s.gyro.shape == s.acc.shape == (len(s.ts), 3)
        assert np.isfinite(s.gyro).all() and np.isfinite(s.acc).all()
        assert trial.ref_quat.shape == (len(s.ts), 4) and trial.movement.dtype == bool


_numeric_arrays = arrays().filter(lambda a: a.dtype.kind in "biufcSU")
_round_trip_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
              st.text(max_size=5), st.binary(max_size=8), _numeric_arrays),
    lambda children: st.one_of(st.lists(children, max_size=4),
                               st.dictionaries(st.text(max_size=4), children, max_size=4),
                               st.tuples(children, children)),
    max_leaves=8,
)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, dict):
        return type(b) is dict and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@FUZZ
@given(value=_round_trip_values, protocol=st.integers(0, pickle.HIGHEST_PROTOCOL))
def test_allowed_values_round_trip(work: Path, value: Any, protocol: int) -> None:
    """load_pickle(dump(v)) == v for every value built from the allowed types."""
    path = work / "rt.p"
    path.write_bytes(pickle.dumps(value, protocol=protocol))
    assert _same(value, load_pickle(path))
