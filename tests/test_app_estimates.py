"""Estimators side by side in the app state (no browser): the background smoother, the
"Estimate" selection driving the rig and the panorama, a metrics row each, continuous yaw,
the per-frame inspection (outline from core, error vs VICON) and "Refine with camera"."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.dataset import build_dataset
from app.estimates import CAMERA, PGD, SMOOTHER
from app.state import AppState
from core import quaternion as Q
from core.errors import DataError
from core.synthetic import make_rig

PANO_W = 480


@pytest.fixture(scope="module")
def rig():
    return make_rig(seed=1, duration_s=12.0, camera_rate_hz=8.0)


@pytest.fixture()
def state(rig):
    ds = build_dataset("rig", rig.raw_imu, rig.vicon, rig.camera, calibration=rig.calibration)
    st = AppState({"rig": lambda: ds}, panorama_width=PANO_W)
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


def test_smoother_runs_in_the_background_and_the_selection_drives_rig_metrics_and_panorama(state):
    assert state.estimate_options()[:2] == [PGD, SMOOTHER]
    wait_for(lambda: SMOOTHER in state.all_estimates(), 60, "the background smoother")
    smoother = state.estimates.get(SMOOTHER).quat
    pgd = state.estimate.copy()
    assert np.degrees(Q.angle_between(pgd, smoother)).max() > 0.5  # two different estimates
    m = state.metrics()
    assert set(m["rows"]) == {PGD, SMOOTHER}
    assert m["rows"][SMOOTHER].mae_deg != m["rows"][PGD].mae_deg
    # the smoother is much better than integration (PGD not run yet) on roll / pitch
    assert m["rows"][SMOOTHER].mae_deg["roll"] < m["rows"][PGD].mae_deg["roll"]
    state.stitch_all()
    assert state.stitcher.wait_idle(60)
    before = state.stitcher.image()
    t = 6.0
    state.set_time(t)
    pose_pgd = state.poses_at()["estimate"]
    state.select_estimate(SMOOTHER)
    np.testing.assert_array_equal(state.estimate, smoother)
    assert state.metrics()["estimate"] is state.metrics()["rows"][SMOOTHER]
    pose_sm = state.poses_at()["estimate"]
    tq = np.array([state.dataset.t0 + t])
    np.testing.assert_allclose(pose_sm, Q.slerp(state.dataset.ts, smoother, tq)[0], atol=1e-9)
    assert not np.allclose(pose_pgd, pose_sm)
    # changing the selection restitched with the smoother's rotations
    assert state.stitcher.wait_idle(60)
    after = state.stitcher.image()
    assert before.shape == after.shape and not np.array_equal(before, after)
    k = len(state.dataset.camera) // 2
    np.testing.assert_allclose(
        state.stitcher.frame_rotation(k),
        Q.to_matrix(Q.slerp(state.dataset.ts, smoother, state.dataset.camera.ts[k:k + 1])[0]),
        atol=1e-9)
    # the plots carry every estimate; yaw is continuous
    rpy = state.rpy_series()
    assert set(rpy["estimates"]) == {PGD, SMOOTHER}
    np.testing.assert_array_equal(rpy["estimate"], rpy["estimates"][SMOOTHER])
    for series in (*rpy["estimates"].values(), rpy["vicon"], rpy["integration"]):
        assert np.nanmax(np.abs(np.diff(series[:, 2]))) < 90.0
    state.select_estimate(PGD)
    np.testing.assert_array_equal(state.estimate, state.pgd_estimate)


def test_unknown_estimate_is_refused(state):
    with pytest.raises(DataError, match="Estimate"):
        state.select_estimate("magic")
    assert state.estimate_name == PGD


def test_refine_with_camera_adds_the_camera_aided_estimate(state):
    assert CAMERA in state.estimate_options()
    state.select_estimate(CAMERA)
    wait_for(lambda: CAMERA in state.all_estimates(), 240, "the camera-aided estimate")
    est = state.estimates.get(CAMERA)
    assert est.frame_rotations.shape == (len(state.dataset.camera), 3, 3)
    rows = state.metrics()["rows"]
    assert set(rows) == {PGD, SMOOTHER, CAMERA}
    assert est.refinement is not None and "time offset" in state.estimates.status[CAMERA]
    if est.refinement.accepted:  # the frames fix the yaw the IMU cannot see
        assert rows[CAMERA].mae_deg["yaw"] < rows[SMOOTHER].mae_deg["yaw"]
    assert state.estimate_source == CAMERA
    wait_for(lambda: state._stitched_source == CAMERA, 10, "restitch with the camera")
    k = len(state.dataset.camera) // 3
    np.testing.assert_allclose(state.stitcher.frame_rotation(k), est.frame_rotations[k])


def test_frame_inspection_outlines_the_frame_where_its_axis_lands(state):
    cam_ts = state.dataset.camera.ts - state.dataset.t0
    state.set_time(float(cam_ts[40]))
    info = state.frame_inspection()
    assert info["index"] == 40 and info["count"] == len(cam_ts)
    assert info["frame"].shape[2] == 3
    W, H = info["panorama_size"]
    assert (W, H) == (PANO_W, PANO_W // 2)
    R = state.stitcher.frame_rotation(40)
    from core.panorama import make_projection

    col, row = make_projection("spherical", W).to_pixel(R[:, 0])  # optical axis = camera x
    pts = np.concatenate(info["outline"])
    assert len(info["outline"]) in (1, 2)
    if len(info["outline"]) == 1:
        assert pts[:, 0].min() < col < pts[:, 0].max()
    assert pts[:, 1].min() < row < pts[:, 1].max()
    # the error vs VICON at that frame is the angle between estimate and VICON (integration
    # drifts: a few degrees at most on this short rig, but not zero)
    assert info["error_deg"] is not None and 0.0 < info["error_deg"] < 30.0
    state.step(+1)
    assert state.frame_inspection()["index"] == 41


def test_the_3d_surface_follows_the_projection_and_the_panorama(state):
    """The viser side without a browser: the sphere's GLB is a sphere for the spherical
    projection and the cylinder for the cylindrical one, its texture the panorama so far."""
    import socket

    from test_browser_panorama import _glb_mesh

    from app.scene import SPHERE_RADIUS
    from app.server import ImuPanoramaApp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = ImuPanoramaApp(state, port=port)
    try:
        state.stitch_all()
        assert state.stitcher.wait_idle(60)
        app.refresh({"sphere"})
        pos, uv, tex = _glb_mesh(app.scene.sphere.glb_data)
        np.testing.assert_allclose(np.linalg.norm(pos, axis=1), SPHERE_RADIUS, rtol=1e-5)
        assert tex.shape[1] == 2 * tex.shape[0] and tex.std() > 10.0
        state.set_projection("cylindrical")
        assert state.stitcher.wait_idle(60)
        app.refresh({"sphere"})
        assert app.scene.sphere_projection == "cylindrical"
        pos, uv, tex = _glb_mesh(app.scene.sphere.glb_data)
        np.testing.assert_allclose(np.hypot(pos[:, 0], pos[:, 1]), SPHERE_RADIUS, rtol=1e-5)
        assert np.abs(pos[:, 2]).max() > 1.5  # +-60 deg of a cylinder of radius 3: +-5.2
        app.panorama_panel.on_sphere(False)
        assert not app.scene.sphere.visible
    finally:
        app.stop()  # also closes the state (the fixture's close is then a no-op)
