"""Tests of core.safe_pickle: what loads, what is refused, and that refusal has no side effect."""

from __future__ import annotations

import builtins
import collections
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.errors import DataError, SizeLimitError
from core.safe_pickle import MAX_FILE_BYTES_ENV, MAX_NESTING, load_pickle


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _one_line_naming(err: pytest.ExceptionInfo[BaseException], path: Path) -> str:
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(str(path) + ": ")
    return msg


# ----------------------------------------------------------------------------- what loads


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_round_trip_of_allowed_values(tmp_path: Path, protocol: int) -> None:
    rng = np.random.default_rng(protocol)
    values = {
        "f8": rng.normal(size=(7, 13)),
        "big_endian_i4": np.arange(5, dtype=">i4"),
        "u1_4d": rng.integers(0, 255, size=(4, 5, 3, 2), dtype=np.uint8),
        "fortran": np.asfortranarray(rng.normal(size=(3, 4))),
        "strided": rng.normal(size=(4, 6))[:, ::2],
        "empty": np.zeros((2, 0)),
        "zero_d": np.array(3.5),
        "bool": np.array([True, False]),
        "c16": np.array([1 + 2j]),
        "str": np.array(["ab", "c"]),
        "bytes_arr": np.array([b"xy"]),
        "scalar": np.float32(1.25),
        "int_scalar": np.int64(-7),
        "dtype": np.dtype("<u2"),
        "nested": [(1, 2.5, None, True), {"k": b"raw", "e": b""}, "text"],
        "set": {1, 2},
        "frozenset": frozenset({"a"}),
        "complex": 3 - 1j,
        "bytearray": bytearray(b"\x00\xff"),
        "odict": collections.OrderedDict(a=1, b=np.ones(2)),
    }
    path = _write(tmp_path / "v.p", pickle.dumps(values, protocol=protocol))
    out = load_pickle(path)
    assert isinstance(out, dict) and out.keys() == values.keys()
    for key, want in values.items():
        got = out[key]
        if isinstance(want, (np.ndarray, np.generic)):
            assert type(got) is type(want), key
            assert got.dtype == want.dtype and np.shape(got) == np.shape(want), key
            assert np.array_equal(got, want), key
            if isinstance(got, np.ndarray):
                assert got.flags.writeable, key
        elif isinstance(want, dict):
            assert type(got) is type(want) and list(got) == list(want)
        else:
            assert got == want and type(got) is type(want), key


def test_python2_style_text_pickle(tmp_path: Path) -> None:
    """A protocol-0 pickle as Python 2 / numpy 1 wrote the course files (STRING data)."""
    data = np.array([1.5, -2.0, 1e300]).tobytes()
    escaped = "".join(f"\\x{b:02x}" for b in data)
    text = (
        "cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I0\ntS'b'\ntR"
        "(I1\n(L3L\ntcnumpy\ndtype\n(S'f8'\nI0\nI1\ntR(I3\nS'<'\nNNNI-1\nI-1\nI0\ntb"
        f"I00\nS'{escaped}'\ntb."
    )
    path = _write(tmp_path / "py2.p", ("(dp0\nS'vals'\np1\n" + text[:-1] + "s.").encode())
    out = load_pickle(path)
    assert list(out) == ["vals"]
    np.testing.assert_array_equal(out["vals"], [1.5, -2.0, 1e300])


def test_shared_references_and_cycles(tmp_path: Path) -> None:
    arr = np.arange(3.0)
    loop: list[object] = [arr, arr]
    loop.append(loop)
    path = _write(tmp_path / "c.p", pickle.dumps(loop, protocol=4))
    out = load_pickle(path)
    assert out[0] is out[1] and isinstance(out[0], np.ndarray)
    assert out[2] is out


def test_real_course_pickles_match_plain_pickle(ece276a_dir: Path) -> None:
    for path in sorted((ece276a_dir / "imu").glob("*.p"))[:2]:
        with open(path, "rb") as fh:
            want = pickle.load(fh, encoding="latin1")  # trusted shared file
        got = load_pickle(path)
        assert got.dtype == want.dtype and np.array_equal(got, want)


# ----------------------------------------------------------------------------- hostile files


class _Reduce:
    """Pickles as ``fn(*args)``."""

    def __init__(self, fn: object, *args: object) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        return self.fn, self.args


def _hostile_payloads(marker: Path) -> dict[str, object]:
    m = str(marker)
    touch_py = f"open({m!r}, 'w').write('x')"
    return {
        "os.system": _Reduce(os.system, f"touch {m}"),
        "builtins.eval": _Reduce(builtins.eval, touch_py),
        "builtins.exec": _Reduce(builtins.exec, touch_py),
        "subprocess.Popen": _Reduce(subprocess.Popen, ["touch", m]),
        "subprocess.run": _Reduce(subprocess.run, [sys.executable, "-c", touch_py]),
        "in_dict": {"vals": np.zeros((6, 2)), "ts": _Reduce(os.system, f"touch {m}")},
        "in_list": [1, [2, (3, _Reduce(builtins.eval, touch_py))]],
        "in_tuple": (np.zeros(2), (_Reduce(subprocess.Popen, ["touch", m]),)),
        "dict_key": {("k", _Reduce(os.system, f"touch {m}")): 1},
        "numpy.load": _Reduce(np.load, m, "r", True),
        "numpy.testing": _Reduce(np.testing.assert_equal, 1, 1),
        "numpy.fromfile": _Reduce(np.fromfile, "/etc/hostname"),
        "builtins.getattr": _Reduce(getattr, _Reduce(builtins.__import__, "os"), "system"),
        "builtins.open": _Reduce(open, m, "w"),
        "object_array": np.array([1, "x", None], dtype=object),
    }


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_hostile_pickles_are_refused_without_side_effect(tmp_path: Path, protocol: int) -> None:
    marker = tmp_path / "marker"
    for name, payload in _hostile_payloads(marker).items():
        path = _write(tmp_path / f"{name}.p", pickle.dumps(payload, protocol=protocol))
        with pytest.raises(DataError) as err:
            load_pickle(path)
        msg = _one_line_naming(err, path)
        if name == "object_array":
            assert "object arrays are not allowed" in msg
        else:
            assert "refused global" in msg, name
        assert not marker.exists(), f"{name} ran code"


@pytest.mark.parametrize("name", ["os.system", "builtins.eval", "subprocess.Popen", "in_dict"])
def test_hostile_payloads_are_real(tmp_path: Path, name: str) -> None:
    """Control: plain pickle.loads of the same payload does create the marker."""
    marker = tmp_path / "marker"
    data = pickle.dumps(_hostile_payloads(marker)[name], protocol=2)
    result = pickle.loads(data)  # noqa: S301 - deliberate, on our own payload
    if isinstance(result, subprocess.Popen):
        result.wait(timeout=10)
    assert marker.exists()


def test_refusal_names_the_global(tmp_path: Path) -> None:
    path = _write(tmp_path / "sys.p", pickle.dumps(_Reduce(os.system, "true")))
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert f"refused global {os.system.__module__}.system" in str(err.value)


def _stack_global(module: str, name: str) -> bytes:
    """A protocol-4 stream naming ``module``/``name`` via STACK_GLOBAL (dotted names allowed)."""
    out = b"\x80\x04"
    for text in (module, name):
        out += b"\x8c" + bytes([len(text)]) + text.encode()
    return out + b"\x93."


@pytest.mark.parametrize(
    "raw, problem",
    [
        (b"cos\nsystem\n(S'touch MARKER'\ntR.", "refused global os.system"),
        (b"cposix\nsystem\n(S'touch MARKER'\ntR.", "refused global posix.system"),
        (b"c__builtin__\neval\n(S'open(\"MARKER\",\"w\")'\ntR.", "refused global __builtin__.eval"),
        (b"(dp0\nS'a'\n(lp1\ncos\nsystem\n(S'touch MARKER'\ntRas.", "refused global os.system"),
        # dotted names (protocol 4 would resolve them with getattr) and near-miss names
        (_stack_global("numpy._core.multiarray", "_reconstruct.__globals__"), "refused global"),
        (_stack_global("numpy", "ndarray.dump"), "refused global numpy.ndarray.dump"),
        (_stack_global("numpy", "load"), "refused global numpy.load"),
        (_stack_global("numpy.testing", "assert_equal"), "refused global numpy.testing"),
        (_stack_global("copyreg", "_reconstructor"), "refused global copyreg._reconstructor"),
        (_stack_global("builtins", "__import__"), "refused global builtins.__import__"),
        # BUILD on an allowed global: setting attributes of the callable is refused
        (b"cnumpy\ndtype\n}S'__defaults__'\n(tsb.", "refused to modify global numpy.dtype"),
        (b"cnumpy\ndtype\n(N}S'__defaults__'\n(tstb.", "refused to modify global numpy.dtype"),
        # NEWOBJ on an allowed global (it is not a class)
        (b"\x80\x02cnumpy\nndarray\n(K\x05tq\x00\x81.", "must be a type"),
        # _reconstruct with another subtype
        (
            b"cnumpy.core.multiarray\n_reconstruct\n(c__builtin__\nset\n(I0\ntS'b'\ntR.",
            "allowed only for numpy.ndarray",
        ),
        # bytearray(int) / bytes(int) would allocate; refused
        (b"c__builtin__\nbytearray\n(I999999999999\ntR.", "allowed only from bytes"),
        (b"c__builtin__\nbytes\n(I999999999999\ntR.", "allowed only from bytes"),
        (b"c_codecs\nencode\n(S'x'\nS'rot13'\ntR.", "latin1"),
        # persistent ids / out-of-band buffers
        (b"\x80\x02Pfoo\n.", "persistent id"),
        (b"\x80\x05\x97.", "out-of-band"),
    ],
)
def test_crafted_streams_are_refused(
    tmp_path: Path, raw: bytes, problem: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    marker = tmp_path / "MARKER"
    monkeypatch.chdir(tmp_path)  # relative MARKER paths land here
    path = _write(tmp_path / "crafted.p", raw.replace(b"MARKER", str(marker).encode()))
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert problem in _one_line_naming(err, path)
    assert not marker.exists()


def test_extension_codes_go_through_the_allowlist(tmp_path: Path) -> None:
    """EXT opcodes (copyreg extension registry) are resolved by find_class too."""
    import copyreg

    code = 0x7FF1
    copyreg.add_extension(os.system.__module__, "system", code)
    try:
        data = pickle.dumps(os.system, protocol=2)
        assert b"system" not in data  # really an EXT opcode
        path = _write(tmp_path / "ext.p", data)
        with pytest.raises(DataError) as err:
            load_pickle(path)
    finally:
        copyreg.remove_extension(os.system.__module__, "system", code)
    assert "refused global" in _one_line_naming(err, path)


def test_allowed_global_is_not_modified_by_a_refused_file(tmp_path: Path) -> None:
    attack = _write(tmp_path / "a.p", b"c_codecs\nencode\n(N}S'_fn'\nNstb.")
    with pytest.raises(DataError):
        load_pickle(attack)
    ok = _write(tmp_path / "ok.p", pickle.dumps(b"\x01\x02", protocol=2))
    assert load_pickle(ok) == b"\x01\x02"


@pytest.mark.parametrize(
    "dtype_state, problem",
    [
        ("(S'O8'\nI0\nI1\ntR(I3\nS'|'\nNNNI-1\nI-1\nI63\ntb", "object arrays"),
        ("(S'V8'\nI0\nI1\ntR(I3\nS'|'\nNNNI-1\nI-1\nI0\ntb", "not allowed"),
        ("(S'f8'\nI0\nI1\ntR(I3\nS'<'\nN(S'a'\ntNI-1\nI-1\nI0\ntb", "structured"),
        ("(S'U0'\nI0\nI1\ntR(I3\nS'<'\nNNNI0\nI4\nI8\ntb", "item size"),
        ("(S'f8'\nI0\nI1\ntR(I3\nS'?'\nNNNI-1\nI-1\nI0\ntb", "byte order"),
        ("(S'zz'\nI0\nI1\ntR(I3\nS'<'\nNNNI-1\nI-1\nI0\ntb", "unknown dtype"),
    ],
)
def test_bad_dtypes_are_refused(tmp_path: Path, dtype_state: str, problem: str) -> None:
    raw = (
        "cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I0\ntS'b'\ntR"
        f"(I1\n(I2\ntcnumpy\ndtype\n{dtype_state}I00\nS'{'x' * 16}'\ntb."
    )
    path = _write(tmp_path / "d.p", raw.encode())
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert problem in _one_line_naming(err, path)


def test_array_data_must_match_shape(tmp_path: Path) -> None:
    good = pickle.dumps(np.zeros(4), protocol=2)
    # claim 400 elements while providing 32 bytes: an array is never larger than its data
    path = _write(tmp_path / "s.p", good.replace(b"K\x04\x85", b"M\x90\x01\x85"))
    assert path.read_bytes() != good
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "needs" in _one_line_naming(err, path)


def test_nesting_limit(tmp_path: Path) -> None:
    deep: list[object] = []
    for _ in range(MAX_NESTING + 5):
        deep = [deep]
    path = _write(tmp_path / "deep.p", pickle.dumps(deep))
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "nested" in _one_line_naming(err, path)
    shallow: list[object] = []
    for _ in range(MAX_NESTING - 2):
        shallow = [shallow]
    assert isinstance(load_pickle(_write(tmp_path / "ok.p", pickle.dumps(shallow))), list)


# ----------------------------------------------------------------------------- broken files


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.p"
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "not found" in _one_line_naming(err, path)


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(DataError) as err:
        load_pickle(tmp_path)
    assert "directory" in _one_line_naming(err, tmp_path)


def test_fifo_does_not_block(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.p"
    os.mkfifo(fifo)
    with pytest.raises(DataError) as err:
        load_pickle(fifo)
    assert "not a regular file" in _one_line_naming(err, fifo)


def test_empty_file(tmp_path: Path) -> None:
    path = _write(tmp_path / "e.p", b"")
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "empty" in _one_line_naming(err, path)


def test_truncated_files(tmp_path: Path) -> None:
    full = pickle.dumps({"vals": np.arange(60.0).reshape(6, 10), "ts": np.arange(10.0)}, 2)
    for cut in (1, 2, 10, len(full) // 2, len(full) - 1):
        path = _write(tmp_path / f"t{cut}.p", full[:cut])
        with pytest.raises(DataError) as err:
            load_pickle(path)
        msg = _one_line_naming(err, path)
        assert "truncated" in msg or "not a valid pickle" in msg


def test_random_bytes(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for i in range(20):
        path = _write(tmp_path / f"r{i}.p", rng.bytes(int(rng.integers(1, 300))))
        try:
            load_pickle(path)  # a few random streams are valid pickles of plain values
        except DataError as err:
            assert "\n" not in str(err) and str(err).startswith(str(path))


def test_size_limit_argument(tmp_path: Path) -> None:
    path = _write(tmp_path / "big.p", pickle.dumps(np.zeros(100)))
    with pytest.raises(SizeLimitError) as err:
        load_pickle(path, max_bytes=100)
    msg = _one_line_naming(err, path)
    assert "limit of 100 bytes" in msg and MAX_FILE_BYTES_ENV in msg
    assert load_pickle(path, max_bytes=10_000).shape == (100,)


def test_size_limit_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _write(tmp_path / "big.p", pickle.dumps(np.zeros(100)))
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "500")
    with pytest.raises(SizeLimitError):
        load_pickle(path)
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "lots")
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert MAX_FILE_BYTES_ENV in str(err.value) and "positive integer" in str(err.value)
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "1_000_000")
    assert load_pickle(path).shape == (100,)


# ----------------------------------------------------------------- large payloads, read late


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_large_payloads_round_trip(tmp_path: Path, protocol: int) -> None:
    """Arrays, bytes and text above the lazy threshold load exactly as plain pickle does."""
    from core.safe_pickle import LAZY_PAYLOAD_BYTES

    rng = np.random.default_rng(protocol)
    n = LAZY_PAYLOAD_BYTES // 8 + 1000
    big = rng.normal(size=(7, n))
    cam = np.asfortranarray(rng.integers(0, 256, size=(40, 60, 3, 200), dtype=np.uint8))
    blob = rng.integers(0, 256, LAZY_PAYLOAD_BYTES + 5, dtype=np.uint8).tobytes()
    text = "x\u00e9\u20ac" * (LAZY_PAYLOAD_BYTES // 3)
    obj = {"big": big, "again": big, "cam": cam, "blob": blob, "text": text,
           "buf": bytearray(blob[:LAZY_PAYLOAD_BYTES + 1]), "small": np.arange(3)}
    path = _write(tmp_path / "big.p", pickle.dumps(obj, protocol=protocol))
    got = load_pickle(path)
    want = pickle.loads(path.read_bytes())
    assert set(got) == set(want)
    for key in ("big", "cam", "small"):
        assert got[key].dtype == want[key].dtype and np.array_equal(got[key], want[key]), key
        assert got[key].flags.writeable
    assert got["again"] is got["big"]  # shared references stay shared
    assert got["blob"] == blob and type(got["blob"]) is bytes
    assert got["text"] == text and got["buf"] == obj["buf"]


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_check_array_sees_key_and_shape_before_the_data(tmp_path: Path, protocol: int) -> None:
    cam = np.zeros((120, 160, 3, 40), dtype=np.uint8)  # 2.3 MB: read lazily
    ts = np.arange(40.0)[None, :]
    path = _write(tmp_path / "c.p", pickle.dumps({"cam": cam, "ts": ts}, protocol=protocol))
    seen: list[tuple[object, tuple[int, ...], str]] = []
    load_pickle(path, check_array=lambda key, shape, dtype: seen.append((key, shape, dtype.str)))
    assert ("cam", (120, 160, 3, 40), "|u1") in seen and ("ts", (1, 40), "<f8") in seen

    def refuse(key: str | None, shape: tuple[int, ...], dtype: np.dtype) -> None:
        if key == "cam":
            raise SizeLimitError(str(path), f"{shape[3]} frames, above the limit of 10")

    with pytest.raises(SizeLimitError) as err:
        load_pickle(path, check_array=refuse)
    assert _one_line_naming(err, path).endswith("40 frames, above the limit of 10")
    bare = _write(tmp_path / "bare.p", pickle.dumps(cam, protocol=protocol))
    seen.clear()
    load_pickle(bare, check_array=lambda key, shape, dtype: seen.append((key, shape, dtype.str)))
    assert seen == [(None, cam.shape, "|u1")]


def test_large_payload_truncated_or_mismatched(tmp_path: Path) -> None:
    a = np.arange(300_000, dtype=np.float64)  # 2.4 MB
    full = pickle.dumps(a, protocol=4)
    path = _write(tmp_path / "cut.p", full[: len(full) - 100_000])
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "truncated" in _one_line_naming(err, path)
    # a shape that does not match the payload: refused before the payload is read
    raw = pickle.dumps(np.zeros((2, 150_000)), protocol=4)
    bad = raw.replace((150_000).to_bytes(4, "little"), (150_001).to_bytes(4, "little"), 1)
    assert bad != raw
    path = _write(tmp_path / "mismatch.p", bad)
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "needs 2400016" in _one_line_naming(err, path)


def test_opcode_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import core.safe_pickle._unpickler as unpickler  # the opcode loop reads its own global

    monkeypatch.setattr(unpickler, "MAX_OPCODES", 500)
    path = _write(tmp_path / "many.p", pickle.dumps(list(range(1000)), protocol=0))
    with pytest.raises(DataError) as err:
        load_pickle(path)
    assert "more than 500 pickle opcodes" in _one_line_naming(err, path)
    assert load_pickle(_write(tmp_path / "few.p", pickle.dumps(list(range(10))))) == list(range(10))


class _TextStateArray:
    """Pickles like a uint8 ndarray whose state holds its data as a latin-1 ``str``."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __reduce__(self) -> tuple[object, ...]:
        from numpy._core.multiarray import _reconstruct

        state = (1, (len(self.data),), np.dtype(np.uint8), False, self.data.decode("latin1"))
        return (_reconstruct, (np.ndarray, (0,), b"b"), state)


@pytest.mark.parametrize("protocol", [2, 4])
def test_large_text_array_data(tmp_path: Path, protocol: int) -> None:
    """Array data given as text (UTF-8 in the file, 1 or 2 bytes per latin-1 char) is checked
    on its decoded length, not its file length."""
    data = bytes(np.random.default_rng(1).integers(0, 256, 3 << 19, dtype=np.uint8))
    path = _write(tmp_path / "t.p", pickle.dumps(_TextStateArray(data), protocol=protocol))
    got = load_pickle(path)
    assert isinstance(got, np.ndarray) and got.tobytes() == data
