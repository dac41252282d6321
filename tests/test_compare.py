"""End-to-end tests of ``imu-panorama compare`` on small synthetic folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from motion_fixtures import make_motion

from app.cli.main import main
from core import quaternion as quat

METHODS = ["smoother", "vqf_offline", "madgwick"]


@pytest.fixture(scope="module")
def course_dir(tmp_path_factory) -> Path:
    from core.synthetic import make_rig, write_rig

    d = tmp_path_factory.mktemp("course")
    rig = make_rig(seed=3, duration_s=15.0, with_camera=False)
    write_rig(rig, d, name="1")
    rig.calibration.to_json(d / "calib.json")
    return d


@pytest.fixture(scope="module")
def broad_like_dir(tmp_path_factory) -> Path:
    """Two trials in BROAD's .mat format (m/s^2, rad/s, opt_quat with NaN dropouts)."""
    d = tmp_path_factory.mktemp("broad")
    for k, translation in enumerate((0.0, 0.4)):
        m = make_motion(duration=12.0, rate_hz=285.714, seed=20 + k, translation=translation,
                        gyro_noise=0.005, acc_noise=0.005)
        ref = m.truth.copy()
        ref[500:520] = np.nan
        movement = np.zeros((len(ref), 1), np.uint8)
        movement[m.samples.static_end:] = 1
        scipy.io.savemat(d / f"{k:02d}_synthetic_trial.mat", {
            "imu_gyr": m.samples.gyro, "imu_acc": m.samples.acc * 9.81,
            "imu_mag": np.zeros_like(m.samples.gyro), "opt_quat": ref,
            "opt_pos": np.zeros((len(ref), 3)), "movement": movement,
            "sampling_rate": np.array([[285.714]]), "info": "synthetic"})
    return d


@pytest.mark.skipif(not all(__import__("importlib").util.find_spec(p) for p in ("vqf", "ahrs")),
                    reason="pip install 'imu-panorama[baselines]'")
def test_compare_end_to_end(course_dir: Path, broad_like_dir: Path, tmp_path: Path) -> None:
    out, js, png = tmp_path / "r.md", tmp_path / "r.json", tmp_path / "chart.png"
    args = ["compare", "--data", str(course_dir), "--data", str(broad_like_dir),
            "--calib", str(course_dir / "calib.json"), "--methods", *METHODS,
            "--out", str(out), "--json", str(js), "--plot", str(png), "--quiet"]
    assert main(args) == 0
    md = out.read_text()
    assert "mean over 1 sets with VICON" in md and "mean over 2 BROAD trials" in md
    assert "heading" in md and "not meaningful" in md
    for m in METHODS:
        assert f"| {m} |" in md
    doc = json.loads(js.read_text())
    rows = doc["rows"]
    assert len(rows) == 3 * len(METHODS)
    vic = {r["method"]: r["metrics"] for r in rows if r["kind"] == "vicon"}
    for m in METHODS:
        assert {"roll_mae", "pitch_rmse", "geodesic_mean", "inclination_rmse",
                "seconds"} <= set(vic[m])
    # the smoother tracks the synthetic rig's tilt
    assert vic["smoother"]["roll_mae"] < 1.5 and vic["smoother"]["pitch_mae"] < 1.5
    br = [r["metrics"] for r in rows if r["kind"] == "broad" and r["method"] == "smoother"]
    assert all(b["inclination_rmse"] < 1.0 for b in br)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # refuses to overwrite without --force (before doing any work), exit status 2
    before = out.read_text()
    assert main(args) == 2
    assert out.read_text() == before
    assert main([*args, "--force", "--methods", "smoother", "--sets", "1"]) == 0
    assert "| madgwick |" not in out.read_text()


def test_compare_bad_input_is_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["compare", "--data", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["compare", "--data", str(tmp_path / "empty"), "--quiet",
                 "--methods", "smoother"]) == 2
    assert "no data set found" in capsys.readouterr().err
    assert main(["compare", "--data", str(tmp_path / "empty"), "--methods", "nope"]) == 2


def test_markdown_and_means_from_rows() -> None:
    from app.cli.compare import Row, markdown, means, to_json

    rows = [Row("d", "broad", "t1", "a", {"inclination_rmse": 1.0, "heading_rmse": 5.0,
                                          "total_rmse": 5.1, "seconds": 0.1}),
            Row("d", "broad", "t2", "a", {"inclination_rmse": 3.0, "heading_rmse": 5.0,
                                          "total_rmse": 5.1, "seconds": 0.3})]
    mm = means(rows)[("d", "broad")]["a"]
    assert mm["inclination_rmse"] == pytest.approx(2.0) and mm["n_sets"] == 2
    md = markdown(rows, [])
    assert "| a | 2.000 |" in md
    assert json.loads(to_json(rows, []))["means"][0]["metrics"]["inclination_rmse"] == 2.0
    q = quat.identity((3,))
    assert q.shape == (3, 4)
