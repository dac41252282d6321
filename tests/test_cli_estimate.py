"""End-to-end tests of ``imu-panorama estimate`` (synthetic rig; shared sets when present)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from core import plots
from core.plots import saturation_spans

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(["estimate", *args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    """One PGD run on the synthetic rig writing every output (shared by several tests)."""
    d = tmp_path_factory.mktemp("synthetic")
    paths = {"out": d / "est.npz", "report": d / "report.json", "plot": d / "rpy.png"}
    code = main(["estimate", "--synthetic", "--method", "pgd", "--quiet",
                 "--out", str(paths["out"]),
                 "--report", str(paths["report"]), "--plot", str(paths["plot"])])
    return code, paths


def test_synthetic_run_writes_trajectory_report_and_plots(synthetic_run):
    code, paths = synthetic_run
    assert code == 0
    with np.load(paths["out"]) as z:
        ts, quat = z["ts"], z["quat"]
    assert ts.ndim == 1 and quat.shape == (ts.shape[0], 4)
    assert np.all(np.diff(ts) > 0) and ts[0] > 1e8  # the input's own (unix-like) timestamps
    assert np.allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-9)
    rpy_png = paths["plot"].read_bytes()
    cost_png = (paths["plot"].parent / "rpy_cost.png").read_bytes()
    assert rpy_png.startswith(PNG_MAGIC) and cost_png.startswith(PNG_MAGIC)


def test_report_has_the_required_keys(synthetic_run):
    _, paths = synthetic_run
    rep = json.loads(paths["report"].read_text())
    for key in ("method", "iterations", "final_cost", "cost_history", "seconds",
                "compile_seconds", "optimize_seconds", "mae_deg", "rmse_deg",
                "geodesic_mean_deg", "calibration", "checks"):
        assert key in rep, key
    assert rep["method"] == "pgd"
    assert set(rep["mae_deg"]) == {"roll", "pitch", "yaw"} == set(rep["rmse_deg"])
    assert rep["iterations"] == len(rep["cost_history"]) - 1 > 0
    assert rep["seconds"] >= rep["optimize_seconds"] > 0
    assert rep["final_cost"] <= rep["cost_history"][0]
    assert set(rep["term_history"]) == {"motion", "gravity"}
    # the synthetic rig has a calibrated, bias-free gyro: PGD stays within a couple degrees
    assert rep["mae_deg"]["roll"] < 2.0 and rep["mae_deg"]["pitch"] < 2.0
    integ = rep["integration_vs_vicon"]["mae_deg"]
    assert set(integ) == {"roll", "pitch", "yaw"} and all(math.isfinite(v) for v in integ.values())
    assert rep["vicon"]["n_matched"] > 1000 and rep["vicon"]["n_dropped_at_load"] > 0
    cal = rep["calibration"]
    assert cal["static_samples"] > 0 and "yaw" in cal["yaw_note"].lower()
    assert "gyro_bias_counts" in cal and "saturation_runs" in cal
    g = rep["checks"]["gravity_consistency"]
    assert g["n_used"] > 0 and g["median_deg"] < 5.0
    assert rep["checks"]["smoothness"]["max_jump_deg"] < 5.0


def test_refuses_to_overwrite_without_force(synthetic_run, capsys):
    _, paths = synthetic_run
    before = paths["out"].read_bytes()
    code, _, err = run_cli(["--synthetic", "--method", "integrate", "--quiet",
                            "--out", str(paths["out"])], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "exists" in err and str(paths["out"]) in err
    assert paths["out"].read_bytes() == before


def test_force_overwrites_and_integrate_method(tmp_path, capsys):
    out, rep = tmp_path / "est.npz", tmp_path / "r.json"
    out.write_bytes(b"old")
    code, stdout, _ = run_cli(["--synthetic", "--method", "integrate", "--out", str(out),
                               "--report", str(rep), "--force"], capsys)
    assert code == 0
    assert out.read_bytes() != b"old"
    r = json.loads(rep.read_text())
    assert r["method"] == "integrate" and r["iterations"] == 0
    assert "roll" in stdout and "VICON" in stdout  # human summary table


def test_bad_file_exits_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "imuRaw9.p"
    bad.write_bytes(b"this is not a pickle")
    code, _, err = run_cli(["--imu", str(bad), "--quiet"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and str(bad) in err and "Traceback" not in err
    code, _, err = run_cli(["--imu", str(tmp_path / "missing.p"), "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1 and "missing.p" in err


def test_bad_options_exit_2(tmp_path, capsys):
    for args in (["--lr", "-1"], ["--learning-rate", "0"], ["--tol", "nan"], ["--iters", "-3"],
                 ["--clock-offset", "soon"]):
        code, _, err = run_cli(["--synthetic", "--quiet", *args], capsys)
        assert code == 2 and err.count("\n") == 1, args
    code, _, err = run_cli(["--synthetic", "--quiet", "--out", str(tmp_path / "no" / "e.npz")],
                           capsys)
    assert code == 2 and "does not exist" in err


def test_console_script_bad_file_has_no_traceback(tmp_path):
    bad = tmp_path / "imu.npz"
    bad.write_bytes(b"PK\x03\x04 truncated zip")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "app.cli.main", "estimate", "--imu", str(bad)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_course_files_from_the_synthetic_rig_with_saturation(tmp_path, capsys):
    """The rig written in the course layout (pickles, unix times), with a saturating spin."""
    from core.synthetic import make_rig, write_rig

    rig = make_rig(seed=2, saturation=True, with_camera=False, duration_s=20.0)
    paths = write_rig(rig, tmp_path / "data")
    rep, png = tmp_path / "r.json", tmp_path / "rpy.png"
    code, stdout, err = run_cli(["--imu", str(paths["imu"]), "--vicon", str(paths["vicon"]),
                                 "--method", "integrate", "--report", str(rep),
                                 "--plot", str(png)], capsys)
    assert code == 0, err
    r = json.loads(rep.read_text())
    assert r["calibration"]["saturation_runs"]
    assert any("saturated" in w for w in r["warnings"]) and "warning: gyro saturated" in stdout
    assert r["vicon"]["n_matched"] > 0 and set(r["mae_deg"]) == {"roll", "pitch", "yaw"}
    assert png.read_bytes().startswith(PNG_MAGIC)
    assert (tmp_path / "rpy_cost.png").read_bytes().startswith(PNG_MAGIC)


def test_clock_offset_estimated_applied_by_default_and_overridable(tmp_path, capsys):
    from core.synthetic import make_rig, write_rig

    rig = make_rig(seed=4, vicon_clock_offset_s=0.06, with_camera=False, duration_s=20.0)
    paths = write_rig(rig, tmp_path / "data")
    common = ["--imu", str(paths["imu"]), "--vicon", str(paths["vicon"]), "--method",
              "integrate", "--quiet"]
    code, _, err = run_cli([*common, "--clock-offset", "0", "--report",
                            str(tmp_path / "a.json")], capsys)
    assert code == 0, err
    default = json.loads((tmp_path / "a.json").read_text())
    assert default["clock_offset_estimate_s"] == pytest.approx(0.06, abs=0.01)
    assert default["clock_offset_applied_s"] == 0.0
    code, _, err = run_cli([*common, "--report", str(tmp_path / "b.json")], capsys)
    assert code == 0, err
    auto = json.loads((tmp_path / "b.json").read_text())
    assert auto["clock_offset_applied_s"] == pytest.approx(0.06, abs=0.01)
    assert auto["geodesic_mean_deg"] < default["geodesic_mean_deg"]


def write_synthetic_broad(path: Path, *, tilt_deg: float = 20.0, rate: float = 2000.0 / 7.0,
                          seconds: float = 12.0) -> np.ndarray:
    """A BROAD-format .mat: tilted static start (3 s), then rotation; exact gyro and
    accelerometer (m/s^2); opt_quat with a NaN dropout. Returns the true quaternions."""
    import scipy.io

    from core import quaternion as Q

    n = int(seconds * rate)
    t = np.arange(n) / rate
    s = np.clip(t - 3.0, 0.0, None)
    rpy = np.stack([math.radians(tilt_deg) + 0.5 * np.sin(0.9 * s) * (1 - np.exp(-s)),
                    0.3 * np.sin(0.6 * s) * (1 - np.exp(-s)), 0.8 * s], axis=-1)
    q = Q.from_euler_zyx(rpy)
    rel = Q.multiply(Q.conjugate(q[:-1]), q[1:])
    gyro = np.vstack([Q.to_rotvec(rel) * rate, np.zeros((1, 3))])
    acc = 9.81 * Q.rotate(Q.conjugate(q), np.array([0.0, 0.0, 1.0]))
    ref = q.copy()
    ref[n // 2: n // 2 + 50] = np.nan
    movement = (t > 3.0).astype(np.uint8)[:, None]
    scipy.io.savemat(path, {"imu_gyr": gyro, "imu_acc": acc, "imu_mag": np.zeros((n, 3)),
                            "opt_quat": ref, "movement": movement,
                            "sampling_rate": np.array([[rate]]), "info": "synthetic"})
    return q


def test_broad_format_synthetic_trial(tmp_path, capsys):
    """BROAD .mat recognised by content; q0 tilt from the accelerometer; inclination scored."""
    trial = tmp_path / "trial_without_suffix"
    q_true = write_synthetic_broad(trial)
    rep, out = tmp_path / "b.json", tmp_path / "b.npz"
    code, stdout, err = run_cli(["--imu", str(trial), "--method", "integrate", "--report",
                                 str(rep), "--out", str(out)], capsys)
    assert code == 0, err
    r = json.loads(rep.read_text())
    # exact gyro + tilt-initialised q0 reproduce the truth (q0 = identity would be 20 deg off)
    assert r["inclination_rmse_deg"] < 0.05
    assert r["broad"]["n_scored"] == int(np.sum(np.arange(len(q_true)) / (2000 / 7) > 3.0)) - 50
    assert "meaningless" in r["broad"]["note"] and "inclination" in stdout
    with np.load(out) as z:
        assert z["quat"].shape == q_true.shape
        assert np.allclose(z["ts"], np.arange(len(q_true)) / (2000 / 7))
    code, _, err = run_cli(["--imu", str(trial), "--calib", str(tmp_path / "c.json"),
                            "--quiet"], capsys)
    assert code == 2 and "--calib" in err


# ---------------------------------------------------------------------------- plot helpers


def test_saturation_spans():
    ts = np.arange(10.0)
    sat = np.zeros((10, 3), bool)
    sat[2:4, 0] = True
    sat[3:5, 2] = True
    sat[9, 1] = True
    assert saturation_spans(ts, sat) == [(2.0, 4.0), (9.0, 9.0)]
    assert saturation_spans(ts, None) == []
    assert saturation_spans(ts, np.zeros(10, bool)) == []


def test_save_figure_refuses_overwrite(tmp_path):
    t = np.linspace(0, 5, 50)
    q = np.tile([1.0, 0, 0, 0], (50, 1))
    fig = plots.plot_rpy([plots.Series("a", t, q)], spans=[(1.0, 2.0)])
    p = plots.save_figure(fig, tmp_path / "f.png")
    assert p.read_bytes().startswith(PNG_MAGIC)
    from core.errors import OutputExistsError

    with pytest.raises(OutputExistsError):
        plots.save_figure(plots.plot_cost([3.0, 2.0, 1.0], {"motion": [1, 0.5, 0.2]}), p)
    assert plots.cost_plot_path(tmp_path / "rpy.png").name == "rpy_cost.png"


# --------------------------------------------------------------------------- shared data


@pytest.mark.shared_data
def test_shared_set_1_roll_pitch_mae(ece276a_dir, tmp_path, capsys):
    rep = tmp_path / "r1.json"
    code, out, err = run_cli(["--imu", str(ece276a_dir / "imu" / "imuRaw1.p"),
                              "--vicon", str(ece276a_dir / "vicon" / "viconRot1.p"),
                              "--method", "pgd", "--quiet", "--report", str(rep)], capsys)
    assert code == 0, err
    r = json.loads(rep.read_text())
    assert r["mae_deg"]["roll"] <= 2.0 and r["mae_deg"]["pitch"] <= 2.0
    integ = r["integration_vs_vicon"]["mae_deg"]
    assert r["mae_deg"]["roll"] < integ["roll"] and r["mae_deg"]["pitch"] < integ["pitch"]
    assert r["calibration"]["static_samples"] > 0


@pytest.mark.shared_data
@pytest.mark.slow
def test_broad_trial_report(broad_dir, tmp_path, capsys):
    trial = sorted(broad_dir.glob("01_*.mat"))[0]
    out, rep = tmp_path / "b.npz", tmp_path / "b.json"
    code, stdout, err = run_cli(["--imu", str(trial), "--out", str(out), "--report", str(rep)],
                                capsys)
    assert code == 0, err
    r = json.loads(rep.read_text())
    assert math.isfinite(r["inclination_rmse_deg"]) and r["inclination_rmse_deg"] < 10.0
    assert "heading" in r["broad"]["note"] and "meaningless" in r["broad"]["note"]
    with np.load(out) as z:
        assert z["quat"].shape[0] == r["n_samples"]
    assert "inclination" in stdout
