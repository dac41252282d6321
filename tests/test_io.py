"""Tests of core.io: each input format, each validation error, limits, outputs, discovery."""

from __future__ import annotations

import errno
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from core import io
from core.data import BroadTrial, RawImu, Trajectory
from core.errors import DataError, OutputExistsError, SizeLimitError
from core.safe_pickle import load_pickle


def _pickle(path: Path, obj: object, protocol: int = 2) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def _imu_array(n: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ts = 1.3e9 + np.cumsum(rng.uniform(0.006, 0.014, n))
    counts = rng.integers(300, 700, size=(6, n)).astype(np.float64)
    return np.vstack([ts, counts])


def _rotations(m: int, seed: int = 0) -> np.ndarray:
    """(3, 3, m) random rotation matrices body -> world (course layout)."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(m, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]
    return np.moveaxis(q, 0, 2)


def _error(fn, path: Path, *fragments: str, kind: type[Exception] = DataError) -> str:  # noqa: ANN001
    """Call fn(path); assert a one-line error of ``kind`` naming the file and the fragments."""
    with pytest.raises(kind) as err:
        fn(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: "), msg
    for fragment in fragments:
        assert fragment in msg, msg
    return msg


# ----------------------------------------------------------------------------- IMU formats


def test_imu_7xn_array(tmp_path: Path) -> None:
    data = _imu_array()
    raw = io.load_imu(_pickle(tmp_path / "imuRaw1.p", data))
    assert isinstance(raw, RawImu) and raw.source == str(tmp_path / "imuRaw1.p")
    np.testing.assert_array_equal(raw.ts, data[0])
    np.testing.assert_array_equal(raw.counts, data[1:].T)
    assert raw.counts.shape == (50, 6) and raw.counts.dtype == np.float64


@pytest.mark.parametrize("ts_shape", [(1, -1), (-1,), (-1, 1)])
def test_imu_vals_ts_dict(tmp_path: Path, ts_shape: tuple[int, ...]) -> None:
    data = _imu_array(30)
    obj = {"vals": data[1:].astype(np.int16), "ts": data[0].reshape(ts_shape)}
    raw = io.load_imu(_pickle(tmp_path / "imu.p", obj, protocol=4))
    np.testing.assert_array_equal(raw.ts, data[0])
    np.testing.assert_array_equal(raw.counts, data[1:].T)


def test_imu_npz_and_npy(tmp_path: Path) -> None:
    data = _imu_array(20)
    np.savez(tmp_path / "a.npz", vals=data[1:], ts=data[0][None])
    np.savez_compressed(tmp_path / "b.npz", data=data)
    np.save(tmp_path / "c.npy", data)
    for name in ("a.npz", "b.npz", "c.npy"):
        raw = io.load_imu(tmp_path / name)
        np.testing.assert_array_equal(raw.ts, data[0])
        np.testing.assert_array_equal(raw.counts, data[1:].T)


def test_file_type_is_decided_by_content(tmp_path: Path) -> None:
    data = _imu_array(20)
    np.savez(tmp_path / "x.npz", data=data)
    disguised = tmp_path / "imuRaw9.p"
    disguised.write_bytes((tmp_path / "x.npz").read_bytes())
    np.testing.assert_array_equal(io.load_imu(disguised).ts, data[0])
    assert io.file_kind(disguised) == "npz"


# ----------------------------------------------------------------------------- IMU errors


def test_imu_missing_empty_directory_truncated(tmp_path: Path) -> None:
    _error(io.load_imu, tmp_path / "none.p", "not found")
    _error(io.load_imu, tmp_path, "directory")
    (tmp_path / "e.p").write_bytes(b"")
    _error(io.load_imu, tmp_path / "e.p", "empty")
    full = pickle.dumps(_imu_array(), protocol=2)
    (tmp_path / "t.p").write_bytes(full[: len(full) // 2])
    _error(io.load_imu, tmp_path / "t.p", "pickle")
    np.savez(tmp_path / "z.npz", data=_imu_array())
    (tmp_path / "tz.npz").write_bytes((tmp_path / "z.npz").read_bytes()[:300])
    _error(io.load_imu, tmp_path / "tz.npz", "not a valid .npz")


def test_imu_refused_pickle(tmp_path: Path) -> None:
    path = tmp_path / "evil.p"
    path.write_bytes(b"cos\nsystem\n(S'true'\ntR.")
    _error(io.load_imu, path, "refused global os.system")


@pytest.mark.parametrize(
    "obj, fragments",
    [
        ({"vals": np.zeros((6, 3)), "ts": np.arange(3.0), "extra": 1, "more": 2},
         ("unknown key(s) 'extra', 'more'",)),
        ({"vals": np.zeros((6, 3))}, ("missing key(s) 'ts'",)),
        ({"vals": np.zeros((5, 3)), "ts": np.arange(3.0)}, ("'vals' has shape (5, 3)", "(6, N)")),
        ({"vals": np.zeros((6, 3)), "ts": np.arange(4.0)}, ("'ts' has shape (4,)",)),
        ({"vals": np.zeros((6, 3)), "ts": np.zeros((2, 3))}, ("'ts' has shape (2, 3)",)),
        ({"vals": np.zeros((6, 3)).tolist(), "ts": np.arange(3.0)}, ("'vals' is a list",)),
        ({"vals": np.zeros((6, 3), bool), "ts": np.arange(3.0)}, ("dtype bool",)),
        ({"vals": np.full((6, 3), "a"), "ts": np.arange(3.0)}, ("dtype <U1",)),
        ({"vals": np.zeros((6, 3), complex), "ts": np.arange(3.0)}, ("dtype complex128",)),
        (np.zeros((6, 40)), ("shape (6, 40)", "(7, N)")),
        (np.zeros((40, 7)), ("transposed",)),
        (np.zeros(7), ("shape (7,)",)),
        (np.zeros((7, 0)), ("empty",)),
        (np.zeros((7, 1)), ("only 1 sample",)),
        ([1, 2, 3], ("IMU data is a list",)),
        ("text", ("IMU data is a str",)),
    ],
)
def test_imu_structure_errors(tmp_path: Path, obj: object, fragments: tuple[str, ...]) -> None:
    _error(io.load_imu, _pickle(tmp_path / "bad.p", obj), *fragments)


def test_imu_nonfinite_rows_name_first_index(tmp_path: Path) -> None:
    data = _imu_array()
    data[3, 17] = np.nan
    data[5, 30] = np.inf
    _error(io.load_imu, _pickle(tmp_path / "n.p", data), "not finite", "sample 17")
    data = _imu_array()
    data[0, 9] = -np.inf
    _error(io.load_imu, _pickle(tmp_path / "t.p", data), "not finite", "sample 9")


def test_imu_timestamps_strictly_increasing(tmp_path: Path) -> None:
    data = _imu_array()
    data[0, 12] = data[0, 11]
    _error(io.load_imu, _pickle(tmp_path / "d.p", data), "sample 12", "duplicate")
    data = _imu_array()
    data[0, 20] = data[0, 19] - 1.0
    _error(io.load_imu, _pickle(tmp_path / "r.p", data), "sample 20", "decreasing")
    data = _imu_array()
    data[0] = -1e10 + np.arange(data.shape[1]) * 0.5  # negative and large, but increasing: fine
    assert len(io.load_imu(_pickle(tmp_path / "ok.p", data)).ts) == data.shape[1]
    data[0] = 1.3e18 + np.arange(data.shape[1]) * 1e7  # nanoseconds
    _error(io.load_imu, _pickle(tmp_path / "ns.p", data), "1.3e+18 s at sample 0", "seconds")


def test_mat_is_pointed_to_load_broad(tmp_path: Path) -> None:
    path = _broad_file(tmp_path / "trial.mat")
    _error(io.load_imu, path, "MATLAB", "load_broad")
    _error(io.load_vicon, path, "MATLAB")


def test_npz_with_object_array_is_refused(tmp_path: Path) -> None:
    np.savez(tmp_path / "o.npz", vals=np.array([None, 1], dtype=object), ts=np.arange(2.0))
    _error(io.load_imu, tmp_path / "o.npz", "object arrays")


def test_imu_sample_limit_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _pickle(tmp_path / "imu.p", _imu_array(50))
    monkeypatch.setenv(io.MAX_IMU_SAMPLES_ENV, "49")
    _error(io.load_imu, path, "50 samples", "limit of 49", io.MAX_IMU_SAMPLES_ENV,
           kind=SizeLimitError)
    monkeypatch.setenv(io.MAX_IMU_SAMPLES_ENV, "50")
    assert len(io.load_imu(path).ts) == 50


def test_file_size_limit_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _pickle(tmp_path / "imu.p", _imu_array(50))
    np.savez_compressed(tmp_path / "z.npz", data=np.zeros((7, 100_000)))  # compresses well
    monkeypatch.setenv(io.MAX_FILE_BYTES_ENV, str(path.stat().st_size - 1))
    _error(io.load_imu, path, "above the limit", kind=SizeLimitError)
    monkeypatch.setenv(io.MAX_FILE_BYTES_ENV, str(100_000))
    assert (tmp_path / "z.npz").stat().st_size < 100_000  # small on disk, 5.6 MB inside
    _error(io.load_imu, tmp_path / "z.npz", "uncompressed bytes", kind=SizeLimitError)


def test_bad_limit_variable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _pickle(tmp_path / "imu.p", _imu_array(5))
    monkeypatch.setenv(io.MAX_IMU_SAMPLES_ENV, "-3")
    with pytest.raises(DataError, match=io.MAX_IMU_SAMPLES_ENV):
        io.load_imu(path)


def test_limits_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in (io.MAX_FILE_BYTES_ENV, io.MAX_IMU_SAMPLES_ENV, io.MAX_CAMERA_FRAMES_ENV):
        monkeypatch.delenv(var, raising=False)
    assert io.Limits.from_env() == io.Limits(2 * 1024**3, 5_000_000, 20_000)
    monkeypatch.setenv(io.MAX_CAMERA_FRAMES_ENV, "7")
    assert io.Limits.from_env().max_camera_frames == 7


# ----------------------------------------------------------------------------- VICON


def test_vicon_valid_and_dropped_frames(tmp_path: Path) -> None:
    m = 40
    rots = _rotations(m)
    ts = 100.0 + np.arange(m) * 0.01
    rots[:, :, 3] = np.nan
    rots[0, 0, 7] = np.inf
    rots[:, :, 11] *= 1.01  # not orthonormal
    rots[:, 0, 12] *= -1.0  # reflection: det -1
    ts[20] = np.nan  # a frame without a valid time
    vicon = io.load_vicon(_pickle(tmp_path / "v.p", {"rots": rots, "ts": ts[None]}))
    keep = [i for i in range(m) if i not in (3, 7, 11, 12, 20)]
    assert vicon.n_dropped == 5 and len(vicon) == m - 5
    np.testing.assert_array_equal(vicon.ts, ts[keep])
    np.testing.assert_array_equal(vicon.rots, np.moveaxis(rots, 2, 0)[keep])
    assert vicon.rots.shape == (m - 5, 3, 3) and np.isfinite(vicon.rots).all()


def test_vicon_npz(tmp_path: Path) -> None:
    rots = _rotations(5)
    np.savez(tmp_path / "v.npz", rots=rots, ts=np.arange(5.0)[None])
    assert io.load_vicon(tmp_path / "v.npz").n_dropped == 0


@pytest.mark.parametrize(
    "obj, fragments",
    [
        (
            {"rots": np.full((3, 3, 4), np.nan), "ts": np.arange(4.0)},
            ("only 0 valid frame(s) of 4",),
        ),
        ({"rots": _rotations(5), "ts": np.array([0.0, 1, 1, 2, 3])}, ("sample 2", "duplicate")),
        ({"rots": _rotations(5), "ts": np.array([0.0, 1, 2, 1.5, 3])}, ("sample 3", "decreasing")),
        ({"rots": np.moveaxis(_rotations(5), 2, 0), "ts": np.arange(5.0)}, ("(3, 3, M)",)),
        ({"rots": _rotations(5), "ts": np.arange(6.0)}, ("'ts' has shape (6,)",)),
        ({"rots": _rotations(5)}, ("missing key(s) 'ts'",)),
        ({"rots": _rotations(5), "ts": np.arange(5.0), "T": 0}, ("unknown key(s) 'T'",)),
        ({"rots": np.zeros((3, 3, 0)), "ts": np.zeros((1, 0))}, ("empty",)),
        (_rotations(5), ("VICON data is a ndarray",)),
    ],
)
def test_vicon_errors(tmp_path: Path, obj: object, fragments: tuple[str, ...]) -> None:
    _error(io.load_vicon, _pickle(tmp_path / "v.p", obj), *fragments)


def test_vicon_duplicate_index_refers_to_file_frames(tmp_path: Path) -> None:
    rots = _rotations(6)
    rots[:, :, 2] = np.nan  # dropped; the duplicate is between file frames 3 and 4
    ts = np.array([0.0, 1, 2, 3, 3, 4])
    _error(io.load_vicon, _pickle(tmp_path / "v.p", {"rots": rots, "ts": ts}), "sample 4 ",
           "after sample 3 ")


# ----------------------------------------------------------------------------- camera


def _camera(k: int = 4, h: int = 6, w: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    cam = rng.integers(0, 256, size=(h, w, 3, k), dtype=np.uint8)
    return {"cam": cam, "ts": (5.0 + 0.05 * np.arange(k))[None]}


def test_camera_frames(tmp_path: Path) -> None:
    obj = _camera()
    cam = io.load_camera(_pickle(tmp_path / "cam1.p", obj, protocol=5))
    assert cam.frames.shape == (4, 6, 8, 3) and cam.frames.dtype == np.uint8
    for k in range(4):
        np.testing.assert_array_equal(cam.frames[k], obj["cam"][..., k])
    np.testing.assert_array_equal(cam.ts, obj["ts"][0])
    assert not cam.frames.flags.owndata and cam.frames.base is not None  # a view


def test_camera_frames_are_a_zero_copy_view() -> None:
    obj = _camera()
    cam = io._camera_from_object("mem", obj, io.Limits())
    assert np.shares_memory(cam.frames, obj["cam"])


@pytest.mark.parametrize(
    "change, fragments",
    [
        ({"cam": np.zeros((6, 8, 3, 4), np.float32)}, ("dtype float32", "uint8")),
        ({"cam": np.zeros((6, 8, 4, 4), np.uint8)}, ("(H, W, 3, K)",)),
        ({"cam": np.zeros((6, 8, 3), np.uint8)}, ("(H, W, 3, K)",)),
        ({"cam": np.zeros((0, 8, 3, 4), np.uint8)}, ("(H, W, 3, K)",)),
        ({"cam": np.zeros((6, 8, 3, 0), np.uint8), "ts": np.zeros((1, 0))}, ("no frames",)),
        ({"ts": np.arange(5.0)[None]}, ("'ts' has shape (1, 5)", "4 samples")),
        ({"ts": np.array([[0.0, 1, 1, 2]])}, ("duplicate",)),
        ({"ts": np.array([[0.0, 1, np.nan, 2]])}, ("not finite", "sample 2")),
        ({"cam": [1, 2]}, ("'cam' is a list",)),
        ({"extra": 0}, ("unknown key(s) 'extra'",)),
    ],
)
def test_camera_errors(
    tmp_path: Path, change: dict[str, object], fragments: tuple[str, ...]
) -> None:
    obj: dict[str, object] = {**_camera(), **change}
    _error(io.load_camera, _pickle(tmp_path / "c.p", obj), *fragments)


def test_camera_frame_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _pickle(tmp_path / "c.p", _camera(k=4))
    monkeypatch.setenv(io.MAX_CAMERA_FRAMES_ENV, "3")
    _error(io.load_camera, path, "4 camera frames", kind=SizeLimitError)


# ----------------------------------------------------------------------------- BROAD


def _broad_file(path: Path, n: int = 400, rate: float = 285.714, **override: object) -> Path:
    rng = np.random.default_rng(2)
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat[10:15] = np.nan
    fields: dict[str, object] = {
        "imu_gyr": rng.normal(size=(n, 3)),
        "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.01 * rng.normal(size=(n, 3)),
        "imu_mag": rng.normal(size=(n, 3)),
        "opt_quat": quat,
        "movement": (np.arange(n) > n // 4).astype(np.uint8)[:, None],
        "sampling_rate": np.array([[rate]]),
        "info": "synthetic trial",
    }
    fields.update(override)
    fields = {k: v for k, v in fields.items() if v is not None}
    scipy.io.savemat(path, fields, do_compression=True)
    return path


def test_broad_synthetic_trial(tmp_path: Path) -> None:
    path = _broad_file(tmp_path / "01_test.mat")
    mat = scipy.io.loadmat(path)
    trial = io.load_broad(path)
    assert isinstance(trial, BroadTrial) and trial.rate_hz == pytest.approx(285.714)
    s = trial.samples
    np.testing.assert_allclose(s.ts, np.arange(400) / 285.714)
    np.testing.assert_array_equal(s.gyro, mat["imu_gyr"])
    np.testing.assert_allclose(s.acc * io.BROAD_GRAVITY, mat["imu_acc"])
    assert np.median(np.linalg.norm(s.acc, axis=1)) == pytest.approx(1.0, abs=0.01)
    assert np.isnan(trial.ref_quat[10:15]).all() and np.isfinite(trial.ref_quat[15:]).all()
    np.testing.assert_allclose(np.linalg.norm(trial.ref_quat[15:], axis=1), 1.0)
    assert trial.movement.dtype == bool and trial.movement.shape == (400,)
    assert trial.movement.sum() == 400 - 101
    assert trial.info == "synthetic trial"
    assert io.is_broad(path) and io.load_imu_any(path).rate_hz == trial.rate_hz


@pytest.mark.parametrize(
    "override, fragments",
    [
        ({"opt_quat": None}, ("missing field(s) opt_quat",)),
        ({"imu_gyr": np.zeros((400, 2))}, ("imu_gyr has shape (400, 2)",)),
        ({"imu_acc": np.zeros((399, 3))}, ("imu_acc has shape (399, 3)",)),
        ({"sampling_rate": np.array([[0.0]])}, ("sampling_rate",)),
        ({"sampling_rate": np.array([[1.0, 2.0]])}, ("sampling_rate",)),
        ({"opt_quat": np.ones((400, 4))}, ("opt_quat row 0", "norm 2")),
        ({"movement": np.ones((3, 1))}, ("movement has shape (3, 1)",)),
    ],
)
def test_broad_errors(
    tmp_path: Path, override: dict[str, object], fragments: tuple[str, ...]
) -> None:
    _error(io.load_broad, _broad_file(tmp_path / "b.mat", **override), *fragments)


def test_broad_nonfinite_imu(tmp_path: Path) -> None:
    gyr = np.zeros((400, 3))
    gyr[123, 1] = np.nan
    _error(io.load_broad, _broad_file(tmp_path / "b.mat", imu_gyr=gyr), "imu_gyr", "sample 123")


def test_broad_not_a_mat_file(tmp_path: Path) -> None:
    path = _pickle(tmp_path / "x.mat", _imu_array())
    _error(io.load_broad, path, "not a MATLAB")
    fake73 = tmp_path / "v73.mat"
    fake73.write_bytes(b"MATLAB 7.3 MAT-file".ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    _error(io.load_broad, fake73, "v7.3")
    garbage = tmp_path / "g.mat"
    garbage.write_bytes(b"MATLAB 5.0 MAT-file".ljust(128, b" ") + os.urandom(200))
    _error(io.load_broad, garbage, "not a readable .mat")


def test_is_broad_and_load_imu_any(tmp_path: Path) -> None:
    imu = _pickle(tmp_path / "imuRaw1.p", _imu_array())
    assert not io.is_broad(imu) and not io.is_broad(tmp_path / "missing.p")
    assert isinstance(io.load_imu_any(imu), RawImu)
    hidden = tmp_path / "trial.bin"
    hidden.write_bytes(_broad_file(tmp_path / "t.mat").read_bytes())
    assert io.is_broad(hidden) and isinstance(io.load_imu_any(hidden), BroadTrial)


# ----------------------------------------------------------------------------- outputs


def _traj(n: int = 10) -> Trajectory:
    rng = np.random.default_rng(3)
    q = rng.normal(size=(n, 4))
    return Trajectory(ts=1.3e9 + np.arange(n) * 0.01, quat=q / np.linalg.norm(q, axis=1)[:, None])


def test_trajectory_round_trip_and_no_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "est.npz"
    traj = _traj()
    assert io.save_trajectory(path, traj) == path
    with np.load(path) as z:
        assert sorted(z.files) == ["quat", "ts"]
        assert z["ts"].shape == (10,) and z["quat"].shape == (10, 4)
    back = io.load_trajectory(path)
    np.testing.assert_allclose(back.ts, traj.ts)
    np.testing.assert_allclose(back.quat, traj.quat, atol=1e-15)
    before = path.read_bytes()
    with pytest.raises(OutputExistsError):
        io.save_trajectory(path, _traj(5))
    assert path.read_bytes() == before
    io.save_trajectory(path, _traj(5), force=True)
    assert len(io.load_trajectory(path)) == 5
    no_suffix = tmp_path / "est"
    io.save_trajectory(no_suffix, traj)  # written exactly where asked
    assert no_suffix.exists() and not (tmp_path / "est.npz.npz").exists()


def test_save_trajectory_validates(tmp_path: Path) -> None:
    bad = Trajectory(ts=np.arange(3.0), quat=np.ones((3, 4)))
    with pytest.raises(DataError, match="norm"):
        io.save_trajectory(tmp_path / "t.npz", bad)
    assert not (tmp_path / "t.npz").exists()
    with pytest.raises(DataError, match="expected \\(3, 4\\)"):
        io.save_trajectory(tmp_path / "t.npz", Trajectory(np.arange(3.0), np.ones((3, 3))))


@pytest.mark.parametrize(
    "arrays, fragments",
    [
        ({"ts": np.arange(3.0)}, ("missing array(s) 'quat'",)),
        ({"ts": np.arange(3.0), "quat": np.tile([2.0, 0, 0, 0], (3, 1))}, ("row 0", "norm 2")),
        ({"ts": np.array([0.0, 2, 1]), "quat": np.tile([1.0, 0, 0, 0], (3, 1))}, ("decreasing",)),
        ({"ts": np.arange(3.0), "quat": np.full((3, 4), np.nan)}, ("not finite",)),
        ({"ts": np.zeros(0), "quat": np.zeros((0, 4))}, ("empty",)),
        ({"ts": np.arange(3.0)[None], "quat": np.zeros((3, 4))}, ("expected (N,)",)),
    ],
)
def test_load_trajectory_errors(tmp_path: Path, arrays: dict[str, np.ndarray],
                                fragments: tuple[str, ...]) -> None:
    path = tmp_path / "t.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    _error(io.load_trajectory, path, *fragments)


def test_load_trajectory_not_npz(tmp_path: Path) -> None:
    _error(io.load_trajectory, _pickle(tmp_path / "t.npz", {"ts": 1}), "not an .npz")


def test_atomic_write_basics(tmp_path: Path) -> None:
    path = tmp_path / "out.png"
    io.atomic_write_bytes(path, b"first")
    assert path.read_bytes() == b"first"
    with pytest.raises(OutputExistsError) as err:
        io.atomic_write_bytes(path, b"second")
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert path.read_bytes() == b"first"
    io.atomic_write_bytes(path, b"second", force=True)
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]  # no temp files left
    with pytest.raises(DataError, match="does not exist"):
        io.atomic_write_bytes(tmp_path / "nodir" / "x.png", b"x")
    with pytest.raises(DataError, match="is a directory"):
        io.atomic_write_bytes(tmp_path, b"x", force=True)


def test_atomic_write_disk_full_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(fd: int, data: bytes) -> None:
        os.write(fd, bytes(data)[:3])  # a partial write, then the disk is full
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io._outputs, "_write_all", full)
    path = tmp_path / "out.npz"
    with pytest.raises(DataError) as err:
        io.atomic_write_bytes(path, b"0123456789")
    assert str(err.value) == f"{path}: cannot write: no space left on device"
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "old.npz").write_bytes(b"old")
    with pytest.raises(DataError):
        io.atomic_write_bytes(tmp_path / "old.npz", b"new", force=True)
    assert (tmp_path / "old.npz").read_bytes() == b"old"  # the previous file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["old.npz"]


def test_atomic_write_read_only_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions: simulate the refusal
            def refuse(*_a: object, **_k: object) -> None:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

            monkeypatch.setattr(io._outputs.tempfile, "mkstemp", refuse)
        with pytest.raises(DataError) as err:
            io.atomic_write_bytes(ro / "x.png", b"data")
        assert str(err.value).startswith(f"{ro / 'x.png'}: cannot write: ")
        assert "ermission denied" in str(err.value)
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_atomic_write_no_overwrite_is_race_free(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "out.bin"
    real = io._outputs._write_all

    def racing(fd: int, data: bytes) -> None:
        path.write_bytes(b"other writer")  # appears after the existence check
        real(fd, data)

    monkeypatch.setattr(io._outputs, "_write_all", racing)
    with pytest.raises(OutputExistsError):
        io.atomic_write_bytes(path, b"mine")
    assert path.read_bytes() == b"other writer"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_atomic_write_without_hard_links(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def no_link(*_a: object) -> None:
        raise OSError(errno.EPERM, "links not supported")

    monkeypatch.setattr(io._outputs.os, "link", no_link)
    io.atomic_write_bytes(tmp_path / "a", b"x")
    assert (tmp_path / "a").read_bytes() == b"x"
    with pytest.raises(OutputExistsError):
        io.atomic_write_bytes(tmp_path / "a", b"y")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]


def test_written_file_mode_follows_umask(tmp_path: Path) -> None:
    io.atomic_write_bytes(tmp_path / "m", b"x")
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "m").stat().st_mode & 0o777 == 0o666 & ~mask


# ----------------------------------------------------------------------------- discovery


def test_find_course_sets(tmp_path: Path) -> None:
    for d in ("imu", "vicon", "cam"):
        (tmp_path / d).mkdir()
    data = _imu_array(5)
    for n in (1, 2, 10):
        _pickle(tmp_path / "imu" / f"imuRaw{n}.p", data)
    np.savez(tmp_path / "imu" / "imuRaw3.npz", data=data)
    _pickle(tmp_path / "vicon" / "viconRot1.p", {})
    _pickle(tmp_path / "vicon" / "viconRot10.p", {})
    _pickle(tmp_path / "vicon" / "viconRot7.p", {})  # no IMU: not a set
    _pickle(tmp_path / "cam" / "cam10.p", {})
    (tmp_path / "imu" / "notes.txt").write_text("x")
    _broad_file(tmp_path / "b_trial.mat")
    _broad_file(tmp_path / "a_trial.mat")
    sets = io.find_course_sets(tmp_path)
    assert [s.name for s in sets] == ["1", "2", "3", "10", "a_trial", "b_trial"]
    by = {s.name: s for s in sets}
    assert by["1"].vicon == tmp_path / "vicon" / "viconRot1.p" and by["1"].cam is None
    assert by["2"].vicon is None
    assert by["3"].imu.suffix == ".npz"
    assert by["10"].cam == tmp_path / "cam" / "cam10.p"
    assert by["a_trial"].is_broad and not by["1"].is_broad
    assert by["a_trial"].imu == tmp_path / "a_trial.mat" and by["a_trial"].vicon is None
    assert io.find_course_sets(tmp_path / "imu")[0].name == "1"  # flat folder works too
    with pytest.raises(DataError, match="not a directory"):
        io.find_course_sets(tmp_path / "missing")


# ----------------------------------------------------------------------------- shared data


@pytest.mark.shared_data
def test_shared_course_sets_load(ece276a_dir: Path) -> None:
    sets = io.find_course_sets(ece276a_dir)
    assert [s.name for s in sets] == ["1", "2", "3", "4", "5", "6"]
    for s in sets:
        raw = io.load_imu(s.imu)
        assert raw.counts.shape[1] == 6 and len(raw.ts) > 3000
        assert np.all(np.diff(raw.ts) > 0)
        assert s.vicon is not None
        vicon = io.load_vicon(s.vicon)
        assert np.isfinite(vicon.rots).all() and len(vicon) > 2900
        file_rots = load_pickle(s.vicon)["rots"]
        n_nan = int(np.isnan(file_rots).any(axis=(0, 1)).sum())
        assert vicon.n_dropped == n_nan and len(vicon) + n_nan == file_rots.shape[2]
        if s.name == "6":
            assert vicon.n_dropped > 0


@pytest.mark.shared_data
def test_shared_broad_trials_load(broad_dir: Path) -> None:
    sets = [s for s in io.find_course_sets(broad_dir) if s.is_broad]
    assert len(sets) >= 1
    for s in sets:
        trial = io.load_broad(s.imu)
        n = len(trial.samples)
        assert n > 40_000 and trial.ref_quat.shape == (n, 4) and trial.movement.shape == (n,)
        assert trial.rate_hz == pytest.approx(285.714, rel=1e-4)
        np.testing.assert_allclose(np.diff(trial.samples.ts), 1 / trial.rate_hz)
        norm = np.linalg.norm(trial.samples.acc[~trial.movement], axis=1)
        assert np.median(norm) == pytest.approx(1.0, abs=0.03)
        assert trial.movement.any() and "BROAD" in trial.info


# ------------------------------------------------------------------ limits before the data


def _py2_camera_pickle(path: Path, cam: np.ndarray, ts: np.ndarray) -> Path:
    """A camera pickle as Python 2 wrote the course files: array data in BINSTRING."""
    import pickletools  # noqa: F401 (documentation: opcodes below are pickle protocol 2)

    def array(a: np.ndarray) -> bytes:
        shape = b"".join(b"J" + int(s).to_bytes(4, "little", signed=True) for s in a.shape)
        tup = {1: b"\x85", 2: b"\x86", 3: b"\x87"}.get(a.ndim, b"t")
        shape = (b"(" + shape + b"t") if a.ndim > 3 else (shape + tup)
        data = a.tobytes(order="F" if a.ndim == 4 else "C")
        return (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85U\x01b\x87R"
                b"(K\x01" + shape + b"cnumpy\ndtype\nU\x02" + a.dtype.str[1:].encode()
                + b"K\x00K\x01\x87R(K\x03U\x01" + (b"|" if a.dtype.itemsize == 1 else b"<")
                + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb"
                + (b"\x88" if a.ndim == 4 else b"\x89")
                + b"T" + len(data).to_bytes(4, "little") + data + b"tb")

    raw = b"\x80\x02}(U\x03cam" + array(cam) + b"U\x02ts" + array(ts) + b"u."
    path.write_bytes(raw)
    return path


@pytest.mark.parametrize("writer", ["py2", "protocol2", "protocol4", "protocol5", "npz"])
def test_camera_frame_limit_is_checked_before_the_frames_are_read(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, writer: str) -> None:
    import tracemalloc

    k = 40  # 40 frames of 240 x 320 x 3: 9.2 MB of frame data
    cam = np.asfortranarray(np.random.default_rng(0).integers(0, 256, (240, 320, 3, k),
                                                              dtype=np.uint8))
    ts = (1.3e9 + np.arange(k) / 17.0)[None, :]
    path = tmp_path / "cam1.p"
    if writer == "py2":
        _py2_camera_pickle(path, cam, ts)
    elif writer == "npz":
        path = tmp_path / "cam1.npz"
        np.savez(path, cam=cam, ts=ts)
    else:
        _pickle(path, {"cam": cam, "ts": ts}, protocol=int(writer[-1]))
    assert len(io.load_camera(path)) == k  # the file itself is fine
    monkeypatch.setenv(io.MAX_CAMERA_FRAMES_ENV, "20")
    tracemalloc.start()
    try:
        message = _error(io.load_camera, path, "40 camera frames", "limit of 20",
                         io.MAX_CAMERA_FRAMES_ENV, kind=SizeLimitError)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "\n" not in message
    # nothing of the frames is read: the peak is the 1 MiB read buffer and small objects
    assert peak < cam.nbytes / 5, f"refusing peaked at {peak} bytes"


def test_imu_sample_limit_is_checked_before_the_samples_are_read(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import tracemalloc

    data = _imu_array(200_000)  # 11 MB
    for name, obj in (("bare.p", data), ("dict.p", {"vals": data[1:], "ts": data[:1]})):
        path = _pickle(tmp_path / name, obj, protocol=4)
        monkeypatch.setenv(io.MAX_IMU_SAMPLES_ENV, "100000")
        tracemalloc.start()
        try:
            _error(io.load_imu, path, "200000 samples", "limit of 100000", kind=SizeLimitError)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < data.nbytes / 5, (name, peak)
        monkeypatch.setenv(io.MAX_IMU_SAMPLES_ENV, "200000")
        assert len(io.load_imu(path).ts) == 200_000
