"""Estimate panel: which estimate drives the rig model and the panorama ("Estimate" dropdown:
PGD, smoother and, on sets with a camera, smoother + camera), "Refine with camera", status.

All estimates are drawn in the orientation plots and get a row in the metrics table whatever
is selected; changing the selection restitches the panorama with the chosen estimate.
"""

from __future__ import annotations

import viser

from app.estimates import PGD
from app.panels.common import guarded
from app.scene import SceneView
from app.state import AppState


class EstimatePanel:
    def __init__(self, server: viser.ViserServer, state: AppState, scene: SceneView) -> None:
        self.server, self.state, self.scene = server, state, scene
        gui = server.gui
        with gui.add_folder("Estimate"):
            self.choice = gui.add_dropdown(
                "Estimate", options=tuple(state.estimate_options()) if state.dataset else (PGD,),
                initial_value=PGD,
                hint="the estimate that drives the rig model and the panorama")
            self.refine = gui.add_button(
                "Refine with camera", icon=viser.Icon.CAMERA,
                hint="camera-aided orientation (core.vision): fixes the yaw the IMU cannot see")
            self.status = gui.add_markdown("")
        self._written: tuple[tuple[str, ...], str] | None = None
        self._status = ""

        @self.choice.on_update
        @guarded(server, "Estimate")
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None and self.choice.value != state.estimate_name:
                state.select_estimate(self.choice.value)

        @self.refine.on_click
        @guarded(server, "Refine with camera")
        def _(_: viser.GuiEvent) -> None:
            state.refine_with_camera()

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if st.dataset is None:
            return
        if topics & {"dataset", "estimate", "status"}:
            opts = tuple(st.estimate_options())
            shown = (opts, st.estimate_name)
            if shown != self._written:
                self._written = shown
                self.choice.options = opts
                self.choice.value = st.estimate_name
            cam = st.dataset.camera
            self.refine.visible = cam is not None and len(cam) > 0
            self.scene.set_estimate_label(st.estimate_source)
            text = st.estimate_status()
            if text != self._status:
                self._status = text
                self.status.content = text
