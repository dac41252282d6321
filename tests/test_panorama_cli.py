"""End-to-end tests of ``imu-panorama panorama``."""

from __future__ import annotations

import json
import math
import pickle

import cv2
import numpy as np
import pytest

from app.cli.main import main
from core import quaternion as Q
from core.data import Trajectory
from core.io import save_trajectory
from core.panorama import render_camera_frames
from core.synthetic import load_world_image

REPORT_KEYS = {"frames_used", "frames_skipped", "coverage", "stitch_seconds",
               "frames_per_second", "overlap_error"}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A course-format camera pickle (H, W, 3, K), a trajectory npz covering frames 4..45 of
    50 and a VICON pickle (3, 3, M)."""
    d = tmp_path_factory.mktemp("pano")
    ts = 1000.0 + np.arange(0.0, 10.0, 0.01)
    yaw = np.radians(200.0) * (ts - ts[0]) / 10.0
    q = Q.from_euler_zyx(np.stack([0 * yaw, np.radians(10) * np.sin(yaw), yaw], -1))
    cam_ts = 1000.0 + np.arange(50) * 0.2
    R = Q.to_matrix(Q.slerp(ts, q, cam_ts))
    frames = render_camera_frames(load_world_image(), R, rng=1)
    with open(d / "cam1.p", "wb") as fh:
        pickle.dump({"cam": np.ascontiguousarray(np.moveaxis(frames, 0, -1)),
                     "ts": cam_ts[None, :]}, fh, protocol=2)
    inside = (ts >= cam_ts[4]) & (ts <= cam_ts[45])
    save_trajectory(d / "est.npz", Trajectory(ts=ts[inside], quat=q[inside]))
    with open(d / "vicon1.p", "wb") as fh:
        pickle.dump({"rots": np.moveaxis(Q.to_matrix(q), 0, -1), "ts": ts[None, :]}, fh,
                    protocol=2)
    return d


def _run(args, capsys):
    code = main(["panorama", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_panorama_from_trajectory_writes_png_and_report(files, capsys, tmp_path):
    out, rep = tmp_path / "pano.png", tmp_path / "r.json"
    code, stdout, err = _run(["--cam", files / "cam1.p", "--orientation", files / "est.npz",
                              "--out", out, "--report", rep, "--width", 480, "--quiet"], capsys)
    assert code == 0, err
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (240, 480, 4)
    r = json.loads(rep.read_text())
    assert REPORT_KEYS <= set(r)
    assert r["frames_used"] == 42 and r["frames_skipped"] == 8
    cov = (img[..., 3] > 0).mean()
    assert 0.05 < r["coverage"] < 0.6 and cov > 0.05
    assert r["frames_per_second"] > 0 and r["stitch_seconds"] > 0
    assert math.isfinite(r["overlap_error"]) and r["overlap_error"] < 10


def test_never_overwrites_without_force(files, capsys, tmp_path):
    out = tmp_path / "pano.png"
    out.write_bytes(b"keep me")
    args = ["--cam", files / "cam1.p", "--vicon", files / "vicon1.p", "--out", out,
            "--width", 240, "--quiet", "--no-overlap"]
    code, _, err = _run(args, capsys)
    assert code == 2 and "--force" in err and out.read_bytes() == b"keep me"
    code, _, err = _run([*args, "--force", "--blend", "mean", "--projection", "cylindrical"],
                        capsys)
    assert code == 0, err
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape[1] == 240 and img.shape[2] == 4
    assert not list(tmp_path.glob("*.tmp*"))  # no temporary left behind


@pytest.mark.parametrize("args, message", [
    (["--cam", "missing.p", "--vicon", "v.p"], "no such file"),
    (["--cam", "CAM", "--orientation", "EST", "--width", 3], "--width"),
    (["--cam", "CAM", "--orientation", "EST", "--hfov", 200], "--hfov"),
    (["--cam", "CAM"], "--orientation"),
])
def test_bad_input_exits_2_with_one_line(files, capsys, tmp_path, args, message):
    args = [str(files / "cam1.p") if a == "CAM" else str(files / "est.npz") if a == "EST" else a
            for a in args]
    code, _, err = _run([*args, "--out", tmp_path / "x.png", "--quiet"], capsys)
    assert code == 2 and message in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()


def test_trajectory_outside_the_camera_time_range(files, capsys, tmp_path):
    code, _, err = _run(["--cam", files / "cam1.p", "--orientation", files / "est.npz",
                         "--time-offset", 1000, "--out", tmp_path / "x.png", "--quiet"], capsys)
    assert code == 2 and "time range" in err


@pytest.mark.slow
def test_synthetic_truth_panorama(capsys, tmp_path):
    out, rep = tmp_path / "s.png", tmp_path / "s.json"
    code, stdout, err = _run(["--synthetic", "--use", "truth", "--out", out, "--report", rep,
                              "--width", 960], capsys)
    assert code == 0, err
    r = json.loads(rep.read_text())
    assert r["frames_skipped"] == 0 and r["frames_used"] > 500 and r["coverage"] > 0.5
    assert "frames/s" in stdout
