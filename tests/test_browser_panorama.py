"""The panorama front and centre, the panorama sphere and the estimate selector, in a real
headless browser (Playwright driving Debian's chromium at 1600x1000, as a user would see it).

Shares the server / browser helpers of ``tests/test_browser.py``; skipped with the reason when
``/usr/bin/chromium`` is not installed.
"""

from __future__ import annotations

import json
import struct
import time

import cv2
import numpy as np
import pytest
from test_browser import TIMEOUT_MS, browser, button, free_port, wait_for  # noqa: F401

from app.browser import CHROMIUM_PATH, chromium_available
from app.estimates import PGD, SMOOTHER

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(),
                       reason=f"chromium not found at {CHROMIUM_PATH} (apt install chromium)"),
]

PANO_W = 960


@pytest.fixture(scope="module")
def app():
    from app.dataset import build_dataset
    from app.server import ImuPanoramaApp
    from app.state import AppState
    from core.synthetic import make_rig

    rig = make_rig(seed=3, duration_s=15.0, camera_rate_hz=8.0)
    ds = build_dataset("synthetic", rig.raw_imu, rig.vicon, rig.camera,
                       calibration=rig.calibration)
    state = AppState({"synthetic": lambda: ds}, panorama_width=PANO_W)
    a = ImuPanoramaApp(state, port=free_port())
    state.start()
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app, browser):  # noqa: F811
    ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
    pg = ctx.new_page()
    pg.set_default_timeout(TIMEOUT_MS)
    pg.goto(app.url)
    pg.get_by_label("Estimate", exact=True).wait_for()
    yield pg
    ctx.close()


def _decode(png: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def _glb_mesh(glb: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """POSITION (V, 3), TEXCOORD_0 (V, 2) (glTF: origin top-left, v down) and the decoded
    texture (RGB) of the first primitive of a GLB."""
    n_json = struct.unpack("<I", glb[12:16])[0]
    gltf = json.loads(glb[20:20 + n_json])
    binary = glb[20 + n_json + 8:]

    def view(i: int) -> bytes:
        bv = gltf["bufferViews"][i]
        off = bv.get("byteOffset", 0)
        return binary[off:off + bv["byteLength"]]

    def accessor(i: int, width: int) -> np.ndarray:
        acc = gltf["accessors"][i]
        data = view(acc["bufferView"])[acc.get("byteOffset", 0):]
        return np.frombuffer(data, np.float32, count=acc["count"] * width).reshape(-1, width)

    attrs = gltf["meshes"][0]["primitives"][0]["attributes"]
    mat = gltf["materials"][gltf["meshes"][0]["primitives"][0]["material"]]
    assert "KHR_materials_unlit" in mat["extensions"]
    tex = gltf["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    img = cv2.imdecode(np.frombuffer(view(gltf["images"][tex["source"]]["bufferView"]),
                                     np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    return accessor(attrs["POSITION"], 3), accessor(attrs["TEXCOORD_0"], 2), img


def test_panorama_tab_is_in_view_and_shows_the_panorama(app, page):
    st = app.state
    st.stitch_all()
    assert st.stitcher.wait_idle(60)
    tab = page.get_by_role("tab", name="Panorama")
    assert tab.count() == 1
    assert page.get_by_role("tab", name="Orientation").count() == 1
    assert page.get_by_role("tab", name="Cost").count() == 1
    assert tab.get_attribute("aria-selected") == "true"  # shown from the start
    # the tab's first image (viser images carry no alt text; the label is beside it)
    imgs = page.locator("img[src^='blob:']")
    wait_for(lambda: imgs.count() >= 1 and imgs.first.evaluate("e => e.naturalWidth") == PANO_W,
             20, "the panorama image")
    img = imgs.first
    assert img.is_visible()
    box = img.bounding_box()
    # in view at 1600x1000 without scrolling, and wide (fills the docked tab)
    assert box["y"] >= 0 and box["y"] + box["height"] <= 1000 and box["x"] >= 0
    assert box["width"] >= 400 and box["width"] == pytest.approx(2 * box["height"], rel=0.05)
    wait_for(lambda: app.panorama_view.frames_drawn > 0, 10, "a drawn panorama")
    shot = _decode(img.screenshot())
    covered = shot.reshape(-1, 3).astype(float)
    assert covered.std(axis=0).mean() > 20.0  # a picture, not the dark placeholder
    # the full stitch covers the panorama the state reports, and the image shows it
    assert st.stitcher.progress.coverage > 0.2


def test_panorama_sphere_is_textured_with_the_panorama_in_the_projection_convention(app, page):
    st = app.state
    st.stitch_all()
    assert st.stitcher.wait_idle(60)
    version = st.stitcher.progress.version
    wait_for(lambda: app._sphere_key and app._sphere_key[1] == version, 15,
             "the sphere texture of the finished stitch")
    assert page.get_by_label("Panorama sphere", exact=True).count() == 1
    handle = app.scene.sphere
    assert handle is not None and handle.visible
    pos, uv, tex = _glb_mesh(handle.glb_data)
    assert tex.std() > 20.0  # non-blank texture
    # a known world direction lands on its texel: the texture is the panorama (DESIGN.md:
    # column = W (0.5 - lon / 2pi), row = H (0.5 - lat / pi)); compare the texel under the
    # vertex nearest each direction with the panorama pixel of that direction
    from core.panorama import make_projection

    pano = st.stitcher.preview(tex.shape[1])
    P = make_projection("spherical", tex.shape[1], tex.shape[0])
    H, W = tex.shape[:2]
    dirs = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    hits = 0
    for d in ([1.0, 0, 0], [0, 1.0, 0], [-0.7, -0.7, 0.1], [0.5, -0.5, -0.5], [0.2, 0.9, 0.3]):
        d = np.array(d) / np.linalg.norm(d)
        i = int(np.argmax(dirs @ d))
        col, row = P.to_pixel(dirs[i])
        c = int(np.clip(uv[i, 0] * W, 0, W - 1))
        r = int(np.clip(uv[i, 1] * H, 0, H - 1))  # glTF v runs down like panorama rows
        assert abs(c - np.clip(col, 0, W - 1)) <= 1.01 and abs(r - np.clip(row, 0, H - 1)) <= 1.01
        if pano[r, c, 3] == 255:
            hits += 1
            np.testing.assert_allclose(tex[r, c].astype(float), pano[r, c, :3], atol=40)
    assert hits >= 1
    # the browser draws it: the 3D view changes when the sphere is switched off
    canvas = page.locator("canvas").first
    time.sleep(1.0)
    with_sphere = _decode(canvas.screenshot()).astype(float)
    page.get_by_label("Panorama sphere", exact=True).uncheck()
    wait_for(lambda: not app.scene.sphere.visible, 10, "the sphere hidden")
    time.sleep(1.0)
    without = _decode(canvas.screenshot()).astype(float)
    page.get_by_label("Panorama sphere", exact=True).check()
    wait_for(lambda: app.scene.sphere.visible, 10, "the sphere shown again")
    assert np.abs(with_sphere - without).mean() > 3.0


def test_estimate_selector_changes_the_rig_the_metrics_and_the_panorama(app, page):
    st = app.state
    wait_for(lambda: SMOOTHER in st.all_estimates(), 60, "the background smoother")
    st.set_time(8.0)
    st.stitch_all()
    assert st.stitcher.wait_idle(60)
    metrics = page.get_by_text("vs VICON (deg)").first.locator("xpath=ancestor::table[1]")
    wait_for(lambda: "smoother" in metrics.inner_text() and "PGD (shown)" in
             metrics.inner_text().replace("\n", " "), 20, "a metrics row per estimate")
    pano_before = st.stitcher.image()
    q_before = np.array(app.scene.frames["estimate"].wxyz)
    dropdown = page.get_by_label("Estimate", exact=True)
    dropdown.click()
    page.get_by_role("option", name=SMOOTHER, exact=True).click()
    wait_for(lambda: st.estimate_name == SMOOTHER, 10, "the selection to reach the server")
    wait_for(lambda: "smoother (shown)" in metrics.inner_text().replace("\n", " "), 20,
             "the metrics to mark the smoother")
    shown = st.metrics()["estimate"]
    assert shown is st.metrics()["rows"][SMOOTHER]
    assert shown.mae_deg != st.metrics()["rows"][PGD].mae_deg
    wait_for(lambda: not np.allclose(app.scene.frames["estimate"].wxyz, q_before), 10,
             "the rig to follow the smoother")
    np.testing.assert_allclose(app.scene.frames["estimate"].wxyz, st.poses_at()["estimate"],
                               atol=1e-6)
    assert st.stitcher.wait_idle(60)
    assert not np.array_equal(st.stitcher.image(), pano_before)  # restitched
    # the plots carry both estimates
    yaw = app.plots.rpy["yaw"].data
    assert np.isfinite(yaw[1]).any() and np.isfinite(yaw[2]).any()
    for series in yaw[1:-1]:  # unwrapped: no +-180 deg jumps (the last series is "now")
        ok = np.isfinite(series)
        if ok.sum() > 1:
            assert np.abs(np.diff(series[ok])).max() < 90.0
    page.get_by_label("Estimate", exact=True).click()
    page.get_by_role("option", name=PGD, exact=True).click()
    wait_for(lambda: st.estimate_name == PGD, 10, "back to PGD")


def test_refine_with_camera_adds_the_camera_aided_estimate(app, page):
    from app.estimates import CAMERA

    st = app.state
    wait_for(lambda: SMOOTHER in st.all_estimates(), 60, "the background smoother")
    button(page, "Refine with camera").click()
    wait_for(lambda: CAMERA in st.all_estimates(), 240, "the camera-aided estimate")
    metrics = page.get_by_text("vs VICON (deg)").first.locator("xpath=ancestor::table[1]")
    wait_for(lambda: CAMERA in metrics.inner_text(), 20, "its metrics row")
    page.get_by_label("Estimate", exact=True).click()
    page.get_by_role("option", name=CAMERA, exact=True).click()
    wait_for(lambda: st.estimate_source == CAMERA, 10, "the selection")
    wait_for(lambda: f"{CAMERA} (shown)" in metrics.inner_text().replace("\n", " "), 20,
             "the metrics to mark it")
    rows = st.metrics()["rows"]
    est = st.estimates.get(CAMERA)
    if est.refinement.accepted:  # the estimate moves onto VICON (yaw is what the camera fixes)
        assert rows[CAMERA].mae_deg["yaw"] < rows[SMOOTHER].mae_deg["yaw"]
    # the frames are placed with the refinement's own rotations (time offset, R_body_cam)
    st.stitch_all()
    assert st.stitcher.wait_idle(60)
    k = len(st.dataset.camera) // 2
    np.testing.assert_allclose(st.stitcher.frame_rotation(k), est.frame_rotations[k])
    page.get_by_label("Estimate", exact=True).click()
    page.get_by_role("option", name=PGD, exact=True).click()
    wait_for(lambda: st.estimate_name == PGD, 10, "back to PGD")
