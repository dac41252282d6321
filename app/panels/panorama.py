"""Panorama panel: projection, "Panorama sphere" (the 3D view's textured sphere), progress,
PNG export. The live image is in the docked "Panorama" tab (:mod:`app.panels.panorama_view`).

The full-resolution panorama stays on the server (in the stitch worker); the page gets
downscaled JPEGs at a throttled rate. "Export panorama PNG" sends the full-resolution PNG to the
browser that clicked (a file download) and, with ``--export-dir``, also writes it there.
"""

from __future__ import annotations

import numpy as np
import viser

from app.panels.common import guarded, notify
from app.state import PROJECTIONS, AppState


def composite(rgba: np.ndarray, background: int = 40) -> np.ndarray:
    """RGBA -> RGB over a dark background (uncovered areas show dark, for the JPEG preview)."""
    if rgba.ndim == 3 and rgba.shape[2] == 4:
        a = rgba[..., 3:4].astype(np.float32) / 255.0
        rgb = rgba[..., :3].astype(np.float32) * a + background * (1.0 - a)
        return rgb.astype(np.uint8)
    return np.ascontiguousarray(rgba[..., :3])


class PanoramaPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        gui = server.gui
        with gui.add_folder("Panorama"):
            self.projection = gui.add_dropdown("Projection", options=PROJECTIONS,
                                               initial_value=state.projection)
            self.follow = gui.add_checkbox("Follow timeline", initial_value=True,
                                           hint="fill the panorama up to the current time")
            self.stitch_all = gui.add_button("Stitch all frames", icon=viser.Icon.PHOTO)
            self.sphere = gui.add_checkbox("Panorama sphere", initial_value=True,
                                           hint="the panorama on a sphere (cylinder) around "
                                           "the rig in the 3D view")
            self.progress = gui.add_progress_bar(0.0)
            self.info = gui.add_markdown("")
            self.export = gui.add_button("Export panorama PNG", icon=viser.Icon.DOWNLOAD)
        self._shown_version = -1
        self.on_sphere = lambda _visible: None  # set by the app (the scene shows the sphere)
        self._written: tuple[str, bool] | None = None

        @self.projection.on_update
        @guarded(server, "Projection")
        def _(_: viser.GuiEvent) -> None:
            state.set_projection(self.projection.value)

        @self.follow.on_update
        @guarded(server, "Follow timeline")
        def _(_: viser.GuiEvent) -> None:
            state.set_follow_timeline(self.follow.value)

        @self.sphere.on_update
        def _(_: viser.GuiEvent) -> None:
            self.on_sphere(bool(self.sphere.value))

        @self.stitch_all.on_click
        @guarded(server, "Stitch all frames")
        def _(_: viser.GuiEvent) -> None:
            state.stitch_all()
            self.follow.value = False

        @self.export.on_click
        @guarded(server, "Export panorama PNG")
        def _(event: viser.GuiEvent) -> None:
            self.export.disabled = True
            try:
                name, data, path = state.export_panorama()
            finally:
                self.export.disabled = False
            target = event.client
            if target is not None:
                target.send_file_download(name, data, save_immediately=True)
            else:
                server.send_file_download(name, data, save_immediately=True)
            where = f"; also written to {path}" if path is not None else ""
            notify(server, target, "Export panorama PNG",
                   f"{name} ({len(data) / 1e6:.1f} MB){where}")

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if "dataset" in topics or "panorama" in topics:
            # Mirror state changes only (not pending client edits, see OptimizerPanel).
            shown = (st.projection, st.follow_timeline)
            if shown != self._written:
                self._written = shown
                self.projection.value, self.follow.value = shown
        sw = st.stitcher
        if sw is None:
            if topics & {"dataset", "panorama"}:
                self.progress.value = 0.0
                self.info.content = ("rendering the camera frames in the background ..."
                                     if st.camera_pending else "no camera in this dataset")
                self.export.disabled = True
            return
        self.export.disabled = False
        p = sw.progress
        if p.version == self._shown_version and "dataset" not in topics:
            return
        self._shown_version = p.version
        self.progress.value = float(100.0 * p.done / p.total) if p.total else 0.0
        err = f"  \n⚠ {sw.error}" if sw.error else ""
        self.info.content = (f"{p.projection}: {p.used} of {p.total} frames stitched, "
                             f"coverage {100 * p.coverage:.1f}%{err}")
