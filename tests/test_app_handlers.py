"""The app's state and handlers without a browser (app.state, app.dataset, app.server).

A short synthetic rig (12 s, camera at 8 Hz) keeps these fast; the optimizer is the real
:class:`core.optimizer.PGDOptimizer` driven by the app's worker thread.
"""

from __future__ import annotations

import pickle
import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.dataset import build_dataset
from app.state import AppState
from core import quaternion as Q
from core.errors import DataError, OutputExistsError, SizeLimitError
from core.synthetic import make_rig, write_rig

PANO_W = 480


@pytest.fixture(scope="module")
def rig():
    return make_rig(seed=1, duration_s=12.0, camera_rate_hz=8.0)


@pytest.fixture(scope="module")
def rig_files(rig, tmp_path_factory) -> dict[str, Path]:
    return write_rig(rig, tmp_path_factory.mktemp("course"), name="1")


@pytest.fixture()
def dataset(rig):
    return build_dataset("rig", rig.raw_imu, rig.vicon, rig.camera, calibration=rig.calibration)


@pytest.fixture()
def state(dataset, tmp_path):
    st = AppState({"rig": lambda: dataset}, export_dir=tmp_path, panorama_width=PANO_W)
    st.set_pace(None)  # full speed: these tests are about results, not the pace
    st.start()
    yield st
    st.close()


def wait_for(cond, timeout: float = 60.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def wait_optimizer_idle(st: AppState, timeout: float = 120.0) -> None:
    wait_for(lambda: st.snapshot.status not in ("running", "compiling"), timeout, "optimizer")


# ----------------------------------------------------------------------------- timeline
def test_scrubbing_moves_the_frames_and_the_camera_image(state):
    state.set_time(1.0)
    p1 = state.poses_at()
    i1, f1 = state.camera_frame_at()
    state.set_time(9.0)
    p2 = state.poses_at()
    i2, f2 = state.camera_frame_at()
    for name in ("estimate", "integration", "vicon"):
        assert p1[name] is not None and p2[name] is not None
        assert np.degrees(Q.angle_between(p1[name], p2[name])) > 5.0, name
    assert i2 > i1 and not np.array_equal(f1, f2)
    # the camera frame shown is the last one at or before the time
    cam_rel = state.dataset.camera.ts - state.dataset.t0
    assert cam_rel[i2] <= 9.0 < (cam_rel[i2 + 1] if i2 + 1 < len(cam_rel) else np.inf)


def test_set_time_clamps_and_notifies(state):
    seen: list[set[str]] = []
    state.add_listener(seen.append)
    assert state.set_time(-5.0) == 0.0
    assert state.set_time(1e9) == pytest.approx(state.duration)
    assert any("time" in t for t in seen)


def test_step_goes_to_the_neighbouring_camera_frame(state):
    cam_rel = state.dataset.camera.ts - state.dataset.t0
    state.set_time(float(cam_rel[10]))
    assert state.step(+1) == pytest.approx(cam_rel[11])
    assert state.step(-1) == pytest.approx(cam_rel[10])


def test_player_advances_time_and_loops(state):
    state.player.set_speed(8.0)
    state.set_time(state.duration - 0.2)
    state.player.loop = True
    state.player.play()
    wait_for(lambda: state.time < 2.0, 10.0, "loop back to the start")
    state.player.pause()
    t = state.time
    time.sleep(0.3)
    assert state.time == t  # paused means paused


# ----------------------------------------------------------------------------- optimizer
def test_learning_rate_change_during_a_run_is_recorded(state):
    state.run_optimizer(100_000, 0.01)  # far more than needed: Pause ends it
    wait_for(lambda: state.snapshot.iteration >= 30, 120.0, "30 iterations")
    state.set_learning_rate(0.02)
    wait_for(lambda: state.snapshot.learning_rate_changes, 10, "the change to be applied")
    changed_at = state.snapshot.learning_rate_changes[-1][0]
    assert state.snapshot.status == "running"
    wait_for(lambda: state.snapshot.iteration >= changed_at + 30, 60.0, "30 more iterations")
    state.pause_optimizer()
    wait_optimizer_idle(state)
    snap = state.snapshot
    assert snap.status == "paused"
    its = [r.iteration for r in snap.history]
    assert its == sorted(its) and len(set(its)) == len(its)
    lrs = {r.iteration: r.learning_rate for r in snap.history[1:]}  # record 0: initial cost
    assert lrs[its[1]] == pytest.approx(0.01)
    assert lrs[its[-1]] == pytest.approx(0.02)
    # it took effect at the next chunk, not retroactively, and the change is recorded exactly
    assert all(lr == pytest.approx(0.01) for it, lr in lrs.items() if it <= changed_at)
    assert all(lr == pytest.approx(0.02) for it, lr in lrs.items() if it > changed_at)
    # the estimate moved away from plain integration and is finite
    assert np.isfinite(state.estimate).all()
    assert not np.allclose(state.estimate, state.dataset.integration)


def test_divergent_learning_rate_is_caught_and_last_good_estimate_kept(state):
    state.run_optimizer(200, 1.0)
    wait_optimizer_idle(state)
    snap = state.snapshot
    assert snap.status == "diverged", snap.message
    assert "diverged" in snap.message
    assert np.isfinite(state.estimate).all()
    np.testing.assert_allclose(np.linalg.norm(state.estimate, axis=1), 1.0, atol=1e-6)


def test_reset_returns_to_plain_integration(state):
    state.run_optimizer(20, 0.01)
    wait_optimizer_idle(state)
    assert state.snapshot.history
    state.reset_optimizer()
    assert state.snapshot.history == ()
    np.testing.assert_array_equal(state.estimate, state.dataset.integration)


def test_metrics_follow_the_estimate(state):
    m0 = state.metrics()
    assert set(m0["estimate"].mae_deg) == {"roll", "pitch", "yaw"}
    state.run_optimizer(100, 0.01)
    wait_optimizer_idle(state)
    m1 = state.metrics()
    assert m1["estimate"].mae_deg != m0["estimate"].mae_deg
    assert m1["integration"].mae_deg == pytest.approx(m0["integration"].mae_deg)


def test_concurrent_scrubbing_and_learning_rate_changes_keep_state_consistent(state):
    state.run_optimizer(300, 0.005)
    errors: list[BaseException] = []

    def scrub():
        try:
            for k in range(200):
                state.set_time((k * 0.37) % state.duration)
                state.poses_at()
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    def tune():
        try:
            for k in range(50):
                state.set_learning_rate(0.004 + 0.0001 * (k % 7))
                time.sleep(0.002)
        except BaseException as e:  # pragma: no cover
            errors.append(e)

    threads = [threading.Thread(target=f) for f in (scrub, scrub, tune, tune)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    wait_optimizer_idle(state)
    assert not errors
    its = [r.iteration for r in state.snapshot.history]
    assert its == sorted(its)
    assert np.isfinite(state.estimate).all()
    assert state.estimate.shape == state.dataset.integration.shape


# ----------------------------------------------------------------------------- panorama
def test_export_writes_a_png_of_the_panorama_size_and_refuses_to_overwrite(state, tmp_path):
    state.stitch_all()
    assert state.stitcher.wait_idle(60)
    name, data, path = state.export_panorama("pano.png")
    assert path == tmp_path / "pano.png" and path.read_bytes() == data
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (PANO_W // 2, PANO_W, 4)
    assert 0 < np.count_nonzero(img[..., 3]) < img[..., 3].size
    with pytest.raises(OutputExistsError):
        state.export_panorama("pano.png")
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pano.png"]  # no temp files left


def test_export_to_a_missing_directory_fails_cleanly(state, tmp_path):
    state.export_dir = tmp_path / "missing"
    state.stitch_all()
    with pytest.raises(DataError):
        state.export_panorama("p.png")
    assert not (tmp_path / "missing").exists()


def test_panorama_follows_the_timeline(state):
    state.set_time(2.0)
    assert state.stitcher.wait_idle(30)
    early = state.stitcher.progress
    state.set_time(10.0)
    assert state.stitcher.wait_idle(30)
    late = state.stitcher.progress
    assert late.done > early.done and late.coverage > early.coverage
    state.set_time(2.0)  # scrubbing back refills up to that time only
    assert state.stitcher.wait_idle(30)
    assert state.stitcher.progress.done == early.done


def test_projection_switch_changes_the_panorama_shape(state):
    state.stitch_all()
    state.stitcher.wait_idle(60)
    sph = state.stitcher.image().shape
    state.set_projection("cylindrical")
    state.stitcher.wait_idle(60)
    cyl = state.stitcher.image().shape
    assert sph == (PANO_W // 2, PANO_W, 4) and cyl != sph and cyl[1] == PANO_W
    with pytest.raises(DataError):
        state.set_projection("fisheye")


# ----------------------------------------------------------------------------- uploads
def test_bad_uploads_keep_the_previous_dataset(state, tmp_path):
    before = state.dataset
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    bad = [
        ("imu", "garbage.p", b"not a pickle at all"),
        ("imu", "evil.p", pickle.dumps(Evil())),
        ("vicon", "wrong.p", pickle.dumps({"rots": np.zeros((2, 2))})),
        ("camera", "cam.exe", b"MZ..."),
        ("imu", "empty.p", b""),
    ]
    for kind, name, content in bad:
        with pytest.raises(DataError) as err:
            state.upload(kind, name, content)
        assert name in str(err.value)  # names the uploaded file, not a temp path
        assert state.dataset is before
    assert not marker.exists()
    state.upload_limit = 100
    with pytest.raises(SizeLimitError):
        state.upload("imu", "big.p", b"x" * 101)
    assert state.dataset is before


def test_good_uploads_become_the_dataset(state, rig_files):
    ds = state.upload("imu", "imuRaw1.p", rig_files["imu"].read_bytes())
    assert state.dataset is ds and ds.name == "upload: imuRaw1.p"
    assert ds.name in state.dataset_names and ds.vicon is None and ds.camera is None
    ds2 = state.upload("vicon", "viconRot1.p", rig_files["vicon"].read_bytes())
    assert ds2.vicon is not None and state.metrics()["estimate"] is not None
    ds3 = state.upload("camera", "cam1.p", rig_files["cam"].read_bytes())
    assert ds3.camera is not None and ds3.vicon is not None and state.stitcher is not None


def test_course_folder_gives_one_dataset_per_set(rig_files, tmp_path):
    from app.server import dataset_loaders

    root = rig_files["imu"].parent.parent
    loaders = dataset_loaders(root)
    assert list(loaders) == ["1"]
    ds = loaders["1"]()
    assert ds.camera is not None and ds.vicon is not None and ds.report is not None
    with pytest.raises(DataError):
        dataset_loaders(tmp_path)  # an empty folder


# ----------------------------------------------------------------------------- viser side
def test_app_scene_follows_the_state_and_reports_the_real_port(dataset):
    from app.server import ImuPanoramaApp

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    st = AppState({"rig": lambda: dataset}, panorama_width=PANO_W)
    app = ImuPanoramaApp(st, port=port)
    try:
        assert app.port != port and app.url == f"http://127.0.0.1:{app.port}"
        assert app.host == "127.0.0.1"
        st.start()

        def shown(t: float) -> bool:  # the refresh thread has drawn time t
            want = st.poses_at(t)["estimate"]
            got = np.array(app.scene.frames["estimate"].wxyz)
            x, *_series, marker = app.plots.rpy["roll"].data
            return (bool(np.allclose(got, want, atol=1e-9)) and len(x) > 0
                    and abs(x[np.argmax(marker)] - t) < 1e-9
                    and app.timeline.time.value == pytest.approx(t))

        st.set_time(1.0)
        wait_for(lambda: shown(1.0), 10, "the views at t = 1 s")
        q1 = np.array(app.scene.frames["estimate"].wxyz)
        idx1 = app.scene.frame_index
        st.set_time(9.0)
        wait_for(lambda: shown(9.0), 10, "the views at t = 9 s")
        q2 = np.array(app.scene.frames["estimate"].wxyz)
        assert np.degrees(Q.angle_between(q1, q2)) > 5.0
        wait_for(lambda: app.scene.frame_index > idx1, 10, "the camera frame")
    finally:
        app.stop()
        busy.close()


def test_serve_cli_rejects_bad_arguments(tmp_path, capsys):
    from app.cli.main import main

    assert main(["serve", "--data", str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["serve", "--export-dir", str(tmp_path / "nope")]) == 2


def test_switching_datasets_and_a_failing_loader(dataset, rig):
    other = build_dataset("other", rig.raw_imu, None, None, calibration=rig.calibration)

    def broken():
        raise DataError("broken.p", "truncated file")

    st = AppState({"rig": lambda: dataset, "other": lambda: other, "broken": broken},
                  panorama_width=PANO_W)
    try:
        st.start()
        first_opt = st.optimizer
        st.set_time(5.0)
        st.select_dataset("other")
        assert st.dataset is other and st.time == 0.0 and st.stitcher is None
        assert st.optimizer is not first_opt
        with pytest.raises(DataError, match="broken.p"):
            st.select_dataset("broken")
        assert st.dataset is other
        assert st.metrics()["error"] == "no VICON for this dataset"
    finally:
        st.close()


def test_a_finished_run_restitches_the_panorama_with_the_new_estimate(state):
    state.stitch_all()
    assert state.stitcher.wait_idle(60)
    before = state.stitcher.image()
    state.run_optimizer(60, 0.02)
    wait_optimizer_idle(state)
    wait_for(lambda: state._stitched_version == state.snapshot.version, 10, "restitch request")
    assert state.stitcher.wait_idle(60)
    after = state.stitcher.image()
    assert before.shape == after.shape and not np.array_equal(before, after)


def test_stitch_worker_panorama_equals_adding_the_frames_in_order(rig):
    """The worker reads the course's (H, W, 3, K) layout block by block; its panorama is the
    one the same stitcher gives when fed each frame (as a plain contiguous copy) in order,
    also after stopping part-way."""
    from app.stitch_worker import StitchWorker, make_projection, make_stitcher

    cam = rig.camera
    assert not cam.frames[0].flags.c_contiguous  # the course layout seen through a view
    ts, quat = rig.truth.ts, rig.truth.quat
    worker = StitchWorker(cam, width=PANO_W)
    try:
        worker.set_orientation(ts, quat)
        worker.set_target_count(len(cam) // 3)
        assert worker.wait_idle(60)
        worker.set_target_count(len(cam))
        assert worker.wait_idle(60)
        got = worker.image()
    finally:
        worker.close()
    ref = make_stitcher(make_projection("spherical", PANO_W), cam)
    q = Q.slerp(np.asarray(ts, float), np.asarray(quat, float), cam.ts)
    for k in range(len(cam)):
        if np.isfinite(q[k]).all():
            ref.add(np.ascontiguousarray(cam.frames[k]), Q.to_matrix(q[k]))
    assert ref.frames_added > 0.9 * len(cam)
    np.testing.assert_array_equal(got, ref.image())


def test_pace_spreads_a_run_over_time_and_max_runs_at_full_speed(state):
    state.set_pace(50.0)  # 30 iterations -> 0.6 s
    t0 = time.monotonic()
    state.run_optimizer(30, 0.01)
    seen_rate = []
    while state.snapshot.status in ("running", "compiling") and time.monotonic() - t0 < 30:
        if state.snapshot.iterations_per_second is not None:
            seen_rate.append(state.snapshot.iterations_per_second)
        time.sleep(0.02)
    paced = time.monotonic() - t0
    assert state.snapshot.status == "done" and state.snapshot.iteration == 30
    assert paced >= 0.5, f"30 iterations at 50 it/s took only {paced:.2f} s"
    assert seen_rate and 20.0 < float(np.median(seen_rate)) < 80.0, seen_rate
    assert "it/s" not in state.snapshot.message  # only while running
    # Pause acts during the wait between calls; "max" then finishes without waiting
    state.set_pace(1.0)
    state.run_optimizer(1000, 0.01)
    wait_for(lambda: state.snapshot.iteration >= 31, 10, "the first paced call")
    state.pause_optimizer()
    time.sleep(0.3)
    assert state.snapshot.status == "paused" and state.snapshot.iteration <= 32
    state.set_pace(None)
    t1 = time.monotonic()
    state.run_optimizer(200, 0.01)
    wait_optimizer_idle(state)
    assert state.snapshot.status == "done" and time.monotonic() - t1 < 10.0
    with pytest.raises(DataError, match="Pace"):
        state.set_pace(0.0)
