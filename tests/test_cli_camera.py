"""The camera in the commands: ``estimate --cam``, ``panorama`` (refined by default,
``--no-refine``) and ``compare`` on a short synthetic webcam recording in the course layout."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from core.synthetic import make_rig, write_rig
from core.vision import REPORT_KEYS


@pytest.fixture(scope="module")
def course(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A 14 s webcam rig (delay, misalignment, blur) written as set 1 of the course layout."""
    d = tmp_path_factory.mktemp("course")
    rig = make_rig(seed=3, duration_s=14.0, yaw_sweep_deg=300.0)
    paths = write_rig(rig, d, "1")
    paths["dir"] = d
    return paths


def _report(path: Path) -> dict:
    return json.loads(path.read_text())


def test_estimate_with_the_camera_reports_the_refinement_and_fixes_yaw(
        course: dict[str, Path], tmp_path: Path) -> None:
    out, rep = tmp_path / "est.npz", tmp_path / "r.json"
    code = main(["estimate", "--imu", str(course["imu"]), "--vicon", str(course["vicon"]),
                 "--cam", str(course["cam"]), "--out", str(out), "--report", str(rep),
                 "--quiet"])
    assert code == 0
    r = _report(rep)
    block = r["camera_refinement"]
    assert set(block) == set(REPORT_KEYS)
    assert r["method"] == "smoother + camera"
    assert block["accepted"], block["reason"]
    assert block["pairs"] > 0 and block["frames_used"] > 0
    # the camera-aided yaw is better than the IMU-only one, roll / pitch not worse
    assert r["mae_deg"]["yaw"] < r["imu_only_vs_vicon"]["mae_deg"]["yaw"]
    for axis in ("roll", "pitch"):
        assert r["mae_deg"][axis] <= r["imu_only_vs_vicon"]["mae_deg"][axis] + 0.1
    with np.load(out) as z:
        assert z["quat"].shape[1] == 4 and np.allclose(np.linalg.norm(z["quat"], axis=1), 1)


def test_a_two_frame_camera_is_skipped_with_a_reason_not_an_error(
        course: dict[str, Path], tmp_path: Path) -> None:
    with open(course["cam"], "rb") as f:
        cam = pickle.load(f)  # the project's own file, written by write_rig
    two = tmp_path / "cam2.p"
    two.write_bytes(pickle.dumps({"cam": cam["cam"][..., :2].copy(), "ts": cam["ts"][:, :2]}))
    rep = tmp_path / "r.json"
    assert main(["estimate", "--imu", str(course["imu"]), "--cam", str(two), "--report",
                 str(rep), "--quiet"]) == 0
    block = _report(rep)["camera_refinement"]
    assert not block["accepted"]
    assert block["reason"].startswith("refinement skipped:")


def test_panorama_refines_by_default_and_not_with_no_refine(
        course: dict[str, Path], tmp_path: Path) -> None:
    reports = {}
    for flag in ([], ["--no-refine"]):
        rep = tmp_path / f"p{len(flag)}.json"
        code = main(["panorama", "--cam", str(course["cam"]), "--imu", str(course["imu"]),
                     "--out", str(tmp_path / f"p{len(flag)}.png"), "--report", str(rep),
                     "--width", "480", "--quiet", *flag])
        assert code == 0
        reports[bool(flag)] = _report(rep)
    refined, plain = reports[False], reports[True]
    assert "camera_refinement" in refined and "camera_refinement" not in plain
    assert refined["camera_refinement"]["accepted"]
    # the refined placement is more self-consistent (ground-truth-free overlap error)
    assert refined["overlap_error"] < plain["overlap_error"]
    assert refined["time_offset_s"] == pytest.approx(
        refined["camera_refinement"]["time_offset_ms"] / 1e3)


def test_compare_adds_a_camera_aided_row_where_a_set_has_a_camera(
        course: dict[str, Path], tmp_path: Path) -> None:
    js = tmp_path / "c.json"
    assert main(["compare", "--data", str(course["dir"]), "--methods", "smoother",
                 "--json", str(js), "--quiet"]) == 0
    rows = json.loads(js.read_text())["rows"]
    methods = {r["method"]: r for r in rows}
    assert set(methods) == {"smoother", "smoother + camera"}
    assert methods["smoother + camera"]["metrics"]["yaw_mae"] < \
        methods["smoother"]["metrics"]["yaw_mae"]


def test_with_camera_needs_the_synthetic_rig() -> None:
    proc = subprocess.run([sys.executable, "-m", "app.cli.main", "estimate", "--imu", "x.p",
                           "--with-camera"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "--with-camera" in proc.stderr
