"""The "Panorama" tab (docked beside the plots): the panorama being stitched at full tab
width, with the current camera frame's outline drawn on it, and that frame with its index,
time and orientation error against VICON (per-frame inspection: step with "Step back" /
"Step forward").

The outline comes from core (:func:`core.panorama.surface.frame_outline` through
:meth:`app.stitch_worker.StitchWorker.frame_outline`); this module only draws it.
"""

from __future__ import annotations

import cv2
import numpy as np
import viser

from app.panels.panorama import composite
from app.state import AppState

#: Width of the tab's panorama image, pixels (the browser scales it to the tab width).
VIEW_WIDTH = 960
#: Outline colour (RGB) and thickness, pixels.
OUTLINE_RGB = (255, 60, 40)


def draw_outline(img: np.ndarray, polylines: list[np.ndarray], full_size: tuple[int, int],
                 thickness: int = 2) -> np.ndarray:
    """Draw polylines given in full-resolution panorama pixels onto ``img`` (a downscaled
    copy of size (h, w)); returns a new image."""
    out = np.ascontiguousarray(img.copy())
    h, w = out.shape[:2]
    sx, sy = w / full_size[0], h / full_size[1]
    for p in polylines:
        q = np.round(np.stack([p[:, 0] * sx, p[:, 1] * sy], -1) * 4).astype(np.int32)
        cv2.polylines(out, [q], False, OUTLINE_RGB, thickness, cv2.LINE_AA, shift=2)
    return out


class PanoramaView:
    """Fills ``tab`` (a tab of the docked plots panel)."""

    def __init__(self, server: viser.ViserServer, state: AppState, tab: viser.GuiTabHandle
                 ) -> None:
        self.server, self.state = server, state
        gui = server.gui
        with tab:
            self.image = gui.add_image(np.full((VIEW_WIDTH // 2, VIEW_WIDTH, 3), 40, np.uint8),
                                       label="Panorama view", format="jpeg", jpeg_quality=85)
            self.info = gui.add_markdown("")
            self.frame = gui.add_image(np.full((60, 80, 3), 40, np.uint8), label="Camera frame",
                                       format="jpeg", jpeg_quality=85)
            self.frame_info = gui.add_markdown("")
        self._shown: tuple = ()
        self.frames_drawn = 0

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if st.dataset is None or not topics & {"dataset", "panorama", "time", "estimate"}:
            return
        sw = st.stitcher
        insp = st.frame_inspection()
        k = insp["index"] if insp is not None else -1
        version = sw.progress.version if sw is not None else -1
        key = (id(st.dataset), version, k, st.estimate_source)
        if key == self._shown:
            return
        self._shown = key
        if sw is None:
            self.image.image = np.full((VIEW_WIDTH // 2, VIEW_WIDTH, 3), 40, np.uint8)
            self.info.content = ("rendering the camera frames in the background ..."
                                 if st.camera_pending else "no camera in this dataset")
        else:
            prev = sw.preview(VIEW_WIDTH)
            if prev is not None:
                img = composite(prev)
                if insp is not None and insp["outline"]:
                    img = draw_outline(img, insp["outline"], insp["panorama_size"])
                self.image.image = img  # JPEG-encoded here, in the refresh thread
                self.frames_drawn += 1
            p = sw.progress
            self.info.content = (f"**{st.estimate_source}**, {p.projection}: {p.used} of "
                                 f"{p.total} frames, coverage {100 * p.coverage:.1f}%; red: "
                                 "the current frame's outline")
        if insp is None:
            self.frame.visible = False
            self.frame_info.content = ""
            return
        self.frame.visible = True
        self.frame.image = np.ascontiguousarray(insp["frame"])
        err = insp["error_deg"]
        err_txt = (f", orientation error vs VICON **{err:.2f} deg**" if err is not None
                   else ("" if st.dataset.vicon is None else ", no VICON at this time"))
        self.frame_info.content = (f"frame {insp['index'] + 1} of {insp['count']} at "
                                   f"t = {insp['t']:.2f} s{err_txt}")
