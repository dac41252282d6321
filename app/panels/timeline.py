"""Timeline panel: "Time" slider (seconds), Play / pause, step buttons, speed, loop; view toggles
and the colour legend of the 3D frames."""

from __future__ import annotations

import viser

from app.panels.common import guarded
from app.rig_model import COLORS, hex_color
from app.scene import NAMES, SceneView
from app.state import AppState
from app.timeline import SPEEDS


def legend_html(estimate: str = "PGD") -> str:
    """Coloured squares naming the three sources (same colours as the 3D frames); the
    estimate's entry names the estimate that drives the rig (the "Estimate" dropdown)."""
    names = {**NAMES, "estimate": f"Estimate ({estimate})"}
    items = "".join(
        f'<div style="display:flex;align-items:center;gap:6px;font-size:0.85em">'
        f'<span style="display:inline-block;width:12px;height:12px;border-radius:2px;'
        f'background:{hex_color(COLORS[k])}"></span>{v}</div>'
        for k, v in names.items()
    )
    return f'<div style="display:flex;gap:12px;flex-wrap:wrap;padding:2px 0">{items}</div>'


class TimelinePanel:
    def __init__(self, server: viser.ViserServer, state: AppState, scene: SceneView) -> None:
        self.server, self.state, self.scene = server, state, scene
        gui = server.gui
        with gui.add_folder("Timeline"):
            self.legend = gui.add_html(legend_html())
            self.time = gui.add_slider("Time", min=0.0, max=max(state.duration, 0.01),
                                       step=0.01, initial_value=0.0,
                                       hint="seconds from the first IMU sample")
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.step_back = gui.add_button("Step back", icon=viser.Icon.PLAYER_TRACK_PREV,
                                            hint="previous camera frame")
            self.step_fwd = gui.add_button("Step forward", icon=viser.Icon.PLAYER_TRACK_NEXT,
                                           hint="next camera frame")
            self.speed = gui.add_dropdown("Speed", options=tuple(SPEEDS), initial_value="1x")
            self.loop = gui.add_checkbox("Loop", initial_value=True)
            self.overlay = gui.add_checkbox("Overlay frames", initial_value=False,
                                            hint="all frames at the origin instead of beside")
            self.show_vicon = gui.add_checkbox("Show VICON", initial_value=True)
            self.show_integration = gui.add_checkbox("Show integration", initial_value=True)
        self._playing_label = False
        self._legend_for = "PGD"
        # The slider value this panel last wrote (None: follow the state). A different value
        # is a client's scrub whose callback has not run yet: refresh must not overwrite it
        # (while playing, the slider is rewritten 30 times a second and scrubs were lost).
        self._written: float | None = None

        @self.time.on_update
        @guarded(server, "Time")
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:  # user scrubbed (server-side sets echo back too)
                state.set_time(self.time.value)
                self._written = None

        @self.play.on_click
        @guarded(server, "Play")
        def _(_: viser.GuiEvent) -> None:
            state.player.toggle()

        @self.step_back.on_click
        @guarded(server, "Step")
        def _(_: viser.GuiEvent) -> None:
            state.player.pause()
            state.step(-1)

        @self.step_fwd.on_click
        @guarded(server, "Step")
        def _(_: viser.GuiEvent) -> None:
            state.player.pause()
            state.step(+1)

        @self.speed.on_update
        def _(_: viser.GuiEvent) -> None:
            state.player.set_speed(SPEEDS[self.speed.value])

        @self.loop.on_update
        def _(_: viser.GuiEvent) -> None:
            state.player.loop = bool(self.loop.value)

        @self.overlay.on_update
        def _(_: viser.GuiEvent) -> None:
            scene.set_layout(self.overlay.value)

        @self.show_vicon.on_update
        def _(_: viser.GuiEvent) -> None:
            scene.set_shown("vicon", self.show_vicon.value)

        @self.show_integration.on_update
        def _(_: viser.GuiEvent) -> None:
            scene.set_shown("integration", self.show_integration.value)

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if "dataset" in topics:
            self.time.max = max(st.duration, 0.01)
        if "time" in topics or "dataset" in topics:
            if self._written is None or self.time.value == self._written or "dataset" in topics:
                v = round(st.time, 2)
                if self._written is None and self.time.value == v:
                    # After a client's scrub the handle already holds v, so viser would skip
                    # the write; but a server write queued just before the scrub can still
                    # reach that tab (and the others) after it and leave a stale slider.
                    # Writing a value 1e-9 off (invisible at step 0.01) makes viser resend.
                    v += 1e-9
                self._written = v
                self.time.value = v
        if topics & {"estimate", "dataset"} and st.dataset is not None \
                and st.estimate_source != self._legend_for:
            self._legend_for = st.estimate_source
            self.legend.content = legend_html(self._legend_for)
        playing = st.player.playing
        if playing != self._playing_label:
            self._playing_label = playing
            self.play.label = "Pause playback" if playing else "Play"
            self.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
