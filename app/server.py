"""The viser app: wires :class:`app.state.AppState` to the scene and the GUI panels.

Threads (see ``docs/app.md``):

* viser's own server thread (websocket event loop) and its callback thread pool: GUI callbacks
  call :class:`AppState` handlers; nothing heavy runs on the event loop.
* the optimizer worker, the stitch worker and the timeline player (daemon threads).
* one *refresh* thread here: state changes only mark topics dirty; this thread redraws them
  at a throttled rate per topic (3D poses ~30 Hz, plots ~5 Hz, panorama preview ~4 Hz, metrics
  ~1 Hz) and does the image encoding (camera frame, panorama JPEG) off the event loop.

All handles live on the server (not per client), so every tab shows the same state.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import viser

from app.dataset import DEFAULT_UPLOAD_LIMIT, Dataset, course_set_loader, synthetic_dataset
from app.icon_cache import use_one_icon_zip
from app.panels.data import DataPanel
from app.panels.estimate import EstimatePanel
from app.panels.metrics import MetricsPanel
from app.panels.optimizer import OptimizerPanel
from app.panels.panorama import PanoramaPanel, composite
from app.panels.panorama_view import PanoramaView
from app.panels.plots import PlotsPanel
from app.panels.timeline import TimelinePanel
from app.scene import SPHERE_TEXTURE_WIDTH, SceneView
from app.state import AppState
from app.upload_limit import limit_uploads

log = logging.getLogger("imu_panorama.app")

#: Seconds after the first tab connected (its 3D canvas is up) before the JAX warm-up starts,
#: and the longest wait when no tab connects (then the warm-up starts anyway).
FIRST_PAGE_SECONDS, NO_TAB_SECONDS = 2.0, 8.0

#: Minimum seconds between two redraws of a topic.
THROTTLE: dict[str, float] = {
    "time": 1 / 30, "estimate": 0.25, "cost": 0.2, "panorama": 0.25, "status": 0.1,
    "dataset": 0.0, "plot_time": 0.2,
    "sphere": 1.0,  # the 3D panorama sphere's texture (a ~150 kB GLB each time)
}


def dataset_loaders(data_dir: str | Path | None) -> dict[str, Callable[[], Dataset]]:
    """Synthetic rig when ``data_dir`` is None, else one loader per course set found there."""
    if data_dir is None:
        return {"synthetic": synthetic_dataset}
    from core.errors import DataError
    from core.io import find_course_sets

    sets = find_course_sets(data_dir)
    if not sets:
        raise DataError(data_dir, "no course set found (expected imu/imuRawN.p, "
                        "vicon/viconRotN.p, cam/camN.p)")
    return {s.name: course_set_loader(s) for s in sets}


class ImuPanoramaApp:
    """The running app: a viser server, the shared state, the panels and the refresh thread.

    Args:
        state: the app state (datasets and workers).
        host: interface to bind (127.0.0.1 by default: only this machine can connect).
        port: preferred port; viser moves to the next free one (see :attr:`port`).
    """

    def __init__(self, state: AppState, host: str = "127.0.0.1", port: int = 8080,
                 verbose: bool = False) -> None:
        self.state = state
        use_one_icon_zip()  # the ~10 button icons: one zip read, not one per icon
        self.server = viser.ViserServer(host=host, port=port, label="imu-panorama",
                                        verbose=verbose)
        self.server.gui.configure_theme(control_width="large", dark_mode=False,
                                        show_logo=False)
        limit_uploads(self.server, state.upload_limit, self._upload_refused)
        main_panel = self.server.gui.main_panel
        main_panel.dock_right()
        main_panel.set_width(400)
        self.scene = SceneView(self.server)
        self.data_panel = DataPanel(self.server, state)
        self.estimate_panel = EstimatePanel(self.server, state, self.scene)
        self.timeline = TimelinePanel(self.server, state, self.scene)
        self.optimizer_panel = OptimizerPanel(self.server, state)
        self.panorama_panel = PanoramaPanel(self.server, state)
        self.metrics_panel = MetricsPanel(self.server, state)
        self.plots = PlotsPanel(self.server, state)
        self.panorama_view = PanoramaView(self.server, state, self.plots.panorama_tab)
        self.panorama_panel.on_sphere = self._show_sphere
        self._sphere_key: tuple = ()
        self._dirty: set[str] = set()
        self._last: dict[str, float] = {}
        self._cv = threading.Condition()
        self._closed = False
        self.refresh_count = 0
        state.add_listener(self._mark)
        self._thread = threading.Thread(target=self._refresh_loop, name="refresh", daemon=True)
        self._thread.start()
        self.server.on_client_connect(self._on_connect)

    # ------------------------------------------------------------------ info
    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        """The port that actually serves (viser moves on when the requested one is busy)."""
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.host
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else host
        return f"http://{shown}:{self.port}"

    # ------------------------------------------------------------------ refresh
    def _mark(self, topics: set[str]) -> None:
        if "time" in topics:
            topics = topics | {"plot_time"}  # the plots' marker follows at a lower rate
        if topics & {"panorama", "dataset", "estimate"}:
            topics = topics | {"sphere"}
        with self._cv:
            self._dirty |= topics
            self._cv.notify()

    def _upload_refused(self, client: viser.ClientHandle | None, filename: str,
                        reason: str) -> None:
        if client is not None:  # only the uploading tab is told
            from app.panels.common import notify

            notify(self.server, client, "Upload", f"{filename}: {reason}", error=True)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = (3.6, -1.2, 2.0)
        client.camera.look_at = (0.0, 0.0, 0.0)
        client.camera.up_direction = (0.0, 0.0, 1.0)

    def _due(self, topics: set[str], now: float) -> tuple[set[str], float]:
        ready, wait = set(), 1.0
        for t in topics:
            dt = now - self._last.get(t, 0.0)
            gap = THROTTLE.get(t, 0.1)
            if dt >= gap:
                ready.add(t)
            else:
                wait = min(wait, gap - dt)
        return ready, wait

    def _refresh_loop(self) -> None:
        while True:
            with self._cv:
                while not self._dirty and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                now = time.monotonic()
                ready, wait = self._due(self._dirty, now)
                if not ready:
                    self._cv.wait(wait)
                    continue
                self._dirty -= ready
                for t in ready:
                    self._last[t] = now
            try:
                self.refresh(ready)
            except Exception:
                log.exception("refresh failed")

    def refresh(self, topics: set[str]) -> None:
        """Redraw the views for ``topics`` now (the refresh thread calls this; so can tests).

        ``"plot_time"`` is the plots' view of ``"time"`` (the "now" marker, redrawn at a lower
        rate than the 3D frames).
        """
        st = self.state
        if st.dataset is None:
            return
        plot_topics = (topics - {"time"}) | ({"time"} if "plot_time" in topics else set())
        if topics & {"time", "estimate", "dataset"}:
            self.scene.set_poses(st.poses_at())
            cam = st.camera_frame_at()
            self.scene.set_camera_image(*(cam if cam is not None else (-1, None)))
        self.data_panel.refresh(topics)
        self.timeline.refresh(topics)
        self.optimizer_panel.refresh(topics)
        self.panorama_panel.refresh(topics)
        self.metrics_panel.refresh(topics)
        self.plots.refresh(plot_topics)
        self.estimate_panel.refresh(topics)
        self.panorama_view.refresh(plot_topics)
        if topics & {"sphere", "dataset"}:
            self.refresh_sphere()
        self.refresh_count += 1

    def refresh_sphere(self) -> None:
        """Send the panorama so far to the 3D sphere (reduced texture, when it changed)."""
        sw = self.state.stitcher
        if sw is None:
            self._sphere_key = ()
            self.scene.set_panorama_texture(None, "")
            return
        p = sw.progress
        key = (id(sw), p.version, p.projection)
        if key == self._sphere_key or not self.scene.sphere_visible:
            return
        prev = sw.preview(SPHERE_TEXTURE_WIDTH)
        if prev is None:
            return
        self._sphere_key = key
        self.scene.set_panorama_texture(composite(prev), p.projection)

    def _show_sphere(self, visible: bool) -> None:
        self.scene.set_sphere_visible(visible)
        if visible:
            self._mark({"sphere"})

    # ------------------------------------------------------------------ lifetime
    def stop(self) -> None:
        """Stop the workers, the refresh thread and the server."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self.state.close()
        self._thread.join(2.0)  # a redraw in progress ends before the server goes
        self.server.stop()


def create_app(
    data_dir: str | Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    export_dir: str | Path | None = None,
    upload_limit: int = DEFAULT_UPLOAD_LIMIT,
    panorama_width: int = 1920,
    verbose: bool = False,
    background: bool = True,
) -> ImuPanoramaApp:
    """Build the state and the app; the first dataset loads while the page is already up.

    With ``background`` (default) the dataset loads and the optimizer compiles in a thread, so
    the page answers at once and fills in within seconds; tests pass ``False`` to wait.
    """
    loaders = dataset_loaders(data_dir)
    state = AppState(loaders, export_dir=export_dir, upload_limit=upload_limit,
                     panorama_width=panorama_width)
    app = ImuPanoramaApp(state, host=host, port=port, verbose=verbose)
    if background:
        _defer_warm_up_until_the_first_page(app)
        threading.Thread(target=_start_state, args=(app,), name="load", daemon=True).start()
    else:
        state.start()
    return app


def _defer_warm_up_until_the_first_page(app: ImuPanoramaApp) -> None:
    """Hold the heavy background work (JAX import + compile, synthetic camera) until the first
    tab shows the page: on 2 cores they would otherwise slow its first paint by seconds."""
    served = app.state.page_served
    served.clear()

    def release_later(seconds: float) -> None:
        timer = threading.Timer(seconds, served.set)
        timer.daemon = True
        timer.start()

    app.server.on_client_connect(lambda _client: release_later(FIRST_PAGE_SECONDS))
    release_later(NO_TAB_SECONDS)


def _start_state(app: ImuPanoramaApp) -> None:
    from app.panels.common import notify

    try:
        app.state.start()
    except Exception as err:
        log.exception("loading the first dataset failed")
        notify(app.server, None, "Dataset", f"loading failed: {err}", error=True)


def serve(data_dir: str | Path | None = None, host: str = "127.0.0.1", port: int = 8080,
          export_dir: str | Path | None = None, print_fn: Callable[[str], None] = print) -> int:
    """Start the app and block until Ctrl-C."""
    app = create_app(data_dir, host=host, port=port, export_dir=export_dir)
    print_fn(f"imu-panorama: serving on {app.url}")
    if host in ("0.0.0.0", "::"):
        print_fn("imu-panorama: warning: listening on all interfaces; anyone who can reach "
                 "this machine can open the app and upload files")
    def _terminate(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    import signal

    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        app.stop()
    return 0
