"""The viser app in a real headless browser (Playwright driving Debian's chromium).

The server runs in this process on a free port (so the tests can read its state), on a short
synthetic rig. Controls are found by their labels. Skipped, with the reason, when
``/usr/bin/chromium`` is not installed.
"""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest

from app.browser import CHROMIUM_PATH, chromium_available, launch

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(),
                       reason=f"chromium not found at {CHROMIUM_PATH} (apt install chromium)"),
]

PANO_W = 960
TIMEOUT_MS = 60_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float = 60.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from app.dataset import build_dataset
    from app.server import ImuPanoramaApp
    from app.state import AppState
    from core.synthetic import make_rig

    rig = make_rig(seed=2, duration_s=15.0, camera_rate_hz=8.0)
    ds = build_dataset("synthetic", rig.raw_imu, rig.vicon, rig.camera,
                       calibration=rig.calibration)
    state = AppState({"synthetic": lambda: ds}, panorama_width=PANO_W,
                     export_dir=tmp_path_factory.mktemp("exports"))
    a = ImuPanoramaApp(state, port=free_port())
    state.start()
    wait_for(lambda: state.optimizer.compile_seconds is not None, 120, "JIT warm-up")
    yield a
    a.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(app, browser):
    """One tab for the whole module (loading the page is the slow part under SwiftShader)."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
    pg = ctx.new_page()
    pg.set_default_timeout(TIMEOUT_MS)
    pg.goto(app.url)
    pg.get_by_label("Learning rate", exact=True).wait_for()
    yield pg
    ctx.close()


def button(page, label: str):
    return page.get_by_role("button", name=label, exact=True)


def test_page_shows_the_labelled_controls_and_a_non_blank_canvas(page):
    for label in ("Learning rate", "Iterations", "Projection", "Dataset", "Speed"):
        assert page.get_by_label(label, exact=True).count() == 1, label
    for label in ("Run", "Pause", "Reset", "Play", "Export panorama PNG", "Stitch all frames"):
        assert button(page, label).count() == 1, label
    assert page.get_by_text("Time", exact=True).count() >= 1
    assert page.get_by_role("slider").count() == 1
    time.sleep(1.5)  # let WebGL draw a few frames
    canvas = page.locator("canvas").first
    png = canvas.screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    assert float(img.reshape(-1, 3).std(axis=0).mean()) > 5.0  # not a blank canvas


def test_time_slider_moves_the_frames_and_the_camera_image(app, page):
    st = app.state
    st.set_time(0.5)
    wait_for(lambda: app.scene.frame_index >= 0, 10, "first camera frame shown")
    q0 = np.array(app.scene.frames["estimate"].wxyz)
    idx0, img0 = app.scene.frame_index, app.scene.frustum.image.copy()
    slider = page.get_by_role("slider")
    track = slider.locator("xpath=..")
    box = track.bounding_box()
    page.mouse.click(box["x"] + 0.7 * box["width"], box["y"] + box["height"] / 2)
    wait_for(lambda: st.time > 5.0, 10, "Time to follow the click")
    wait_for(lambda: app.scene.frame_index != idx0, 10, "camera image to change")
    from core import quaternion as Q

    q1 = np.array(app.scene.frames["estimate"].wxyz)
    assert np.degrees(Q.angle_between(q0, q1)) > 3.0
    np.testing.assert_allclose(q1, st.poses_at()["estimate"], atol=1e-6)
    assert not np.array_equal(app.scene.frustum.image, img0)
    # the page converges on the state's time (a server write queued just before the click
    # may reach the page after it; the server then resends the state's value)
    wait_for(lambda: abs(float(slider.get_attribute("aria-valuenow")) - st.time) <= 0.02, 10,
             "the slider to show the state's time")


def test_play_advances_the_time_and_pause_stops_it(app, page):
    st = app.state
    st.set_time(0.0)
    button(page, "Play").click()
    wait_for(lambda: st.time > 0.5, 10, "playback")
    button(page, "Pause playback").click()
    wait_for(lambda: not st.player.playing, 5, "pause")
    t = st.time
    time.sleep(0.4)
    assert st.time == t


def test_learning_rate_change_during_a_run_is_recorded(app, page):
    st = app.state
    page.get_by_role("button", name="Reset", exact=True).click()
    wait_for(lambda: not st.snapshot.history or st.snapshot.status == "idle", 10, "reset")
    lr = page.get_by_label("Learning rate", exact=True)
    lr.fill("0.005")
    lr.press("Enter")
    iters = page.get_by_label("Iterations", exact=True)
    iters.fill("100000")
    iters.press("Enter")
    panel = app.optimizer_panel
    wait_for(lambda: panel.gui_iterations.value == 100000
                     and panel.gui_learning_rate.value == pytest.approx(0.005),
             10, "the inputs to reach the server")
    button(page, "Run").click()
    wait_for(lambda: st.snapshot.iteration >= 20, 60, "20 iterations")
    lr.fill("0.02")
    lr.press("Enter")
    wait_for(lambda: st.optimizer.learning_rate == pytest.approx(0.02), 10, "new learning rate")
    wait_for(lambda: st.optimizer.snapshot.learning_rate_changes, 10, "the change applied")
    changed_at = st.optimizer.snapshot.learning_rate_changes[-1][0]
    wait_for(lambda: st.snapshot.iteration >= changed_at + 30, 60, "30 more iterations")
    button(page, "Pause").click()
    wait_for(lambda: st.snapshot.status == "paused", 20, "pause")
    hist = st.snapshot.history
    its = [r.iteration for r in hist]
    assert its == sorted(its)
    assert hist[1].learning_rate == pytest.approx(0.005)
    assert hist[-1].learning_rate == pytest.approx(0.02)
    # records up to the change used the old rate (record 0 is the initial cost)
    assert all(r.learning_rate == pytest.approx(0.005) for r in hist[1:]
               if r.iteration <= changed_at)
    assert st.optimizer.snapshot.learning_rate_changes[-1][1] == pytest.approx(0.02)
    # the cost plot carries the learning-rate series that marks the change
    lr_series = app.plots.cost.data[4]
    assert np.nanmin(lr_series) == pytest.approx(0.005) and np.nanmax(lr_series) == pytest.approx(
        0.02)


def test_export_downloads_a_full_resolution_png(app, page):
    button(page, "Stitch all frames").click()
    wait_for(lambda: app.state.stitcher.progress.done == len(app.state.dataset.camera), 60,
             "stitching")
    with page.expect_download(timeout=TIMEOUT_MS) as dl_info:
        button(page, "Export panorama PNG").click()
    dl = dl_info.value
    assert dl.suggested_filename.endswith(".png")
    data = open(dl.path(), "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape == (PANO_W // 2, PANO_W, 4)
    assert np.count_nonzero(img[..., 3]) > 0.1 * img[..., 3].size
    # --export-dir got the same bytes, under the same name
    written = app.state.export_dir / dl.suggested_filename
    assert written.read_bytes() == data


def test_bad_upload_shows_an_error_and_keeps_the_dataset(app, page, tmp_path):
    before = app.state.dataset
    bad = tmp_path / "broken.p"
    bad.write_bytes(b"this is not a pickle")
    with page.expect_file_chooser() as fc:
        button(page, "Upload IMU").click()
    fc.value.set_files(str(bad))
    page.get_by_text("broken.p", exact=False).first.wait_for()
    assert app.state.dataset is before


def test_two_tabs_see_the_same_time(app, page, browser):
    other = browser.new_page()
    try:
        other.goto(app.url)
        other.get_by_label("Learning rate", exact=True).wait_for(timeout=TIMEOUT_MS)
        app.state.set_time(3.21)
        for pg in (page, other):
            s = pg.get_by_role("slider")
            wait_for(lambda s=s: abs(float(s.get_attribute("aria-valuenow")) - 3.21) < 0.011,
                     10, "both tabs at the same time")
    finally:
        other.close()
