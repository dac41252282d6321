"""Optimiser panel: learning rate, iterations, term weights, Run / Pause / Reset, status.

The learning rate can be changed while the optimiser runs: it takes effect at the next chunk
of fused iterations (no recompilation) and the cost plot marks where it changed.
"""

from __future__ import annotations

import viser

from app.panels.common import guarded, notify
from app.state import AppState

#: Range of the "Learning rate" control (the issue asks for at least 1e-5 .. 1e-1).
LR_MIN, LR_MAX = 1e-5, 1e-1


class OptimizerPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        gui = server.gui
        with gui.add_folder("Optimiser"):
            self.lr = gui.add_number("Learning rate", initial_value=0.01, min=LR_MIN, max=LR_MAX,
                                     step=1e-5, hint="PGD step size alpha (1e-5 .. 1e-1); "
                                     "applies at the next chunk of iterations while running")
            self.iterations = gui.add_number("Iterations", initial_value=200, min=1,
                                             max=100000, step=1)
            self.w_motion = gui.add_number("Motion weight", initial_value=1.0, min=0.0,
                                           max=1e6, step=0.01,
                                           hint="weight of the motion-model term")
            self.w_gravity = gui.add_number("Gravity weight", initial_value=1.0, min=0.0,
                                            max=1e6, step=0.01,
                                            hint="weight of the accelerometer (gravity) term")
            self.run = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY, color="green")
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.reset = gui.add_button("Reset", icon=viser.Icon.REFRESH,
                                        hint="back to plain integration")
            self.progress = gui.add_progress_bar(0.0)
            self.status = gui.add_markdown("Optimiser: compiling in the background ...")
        self._last_status = ""
        self._lr_written: float | None = None

        @self.run.on_click
        @guarded(server, "Run")
        def _(_: viser.GuiEvent) -> None:
            state.run_optimizer(int(self.iterations.value), float(self.lr.value),
                                float(self.w_motion.value), float(self.w_gravity.value))

        @self.pause.on_click
        @guarded(server, "Pause")
        def _(_: viser.GuiEvent) -> None:
            state.pause_optimizer()

        @self.reset.on_click
        @guarded(server, "Reset")
        def _(_: viser.GuiEvent) -> None:
            state.reset_optimizer()

        @self.lr.on_update
        @guarded(server, "Learning rate")
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                state.set_learning_rate(float(self.lr.value))

    def refresh(self, topics: set[str]) -> None:
        if not topics & {"status", "cost", "dataset"}:
            return
        st = self.state
        snap = st.snapshot
        worker = st.optimizer
        if worker is not None:
            # Write only when the optimiser's rate changed since we last wrote it (another
            # tab): a different value in the handle may be this client's edit whose callback
            # has not run yet, and must not be overwritten.
            lr = worker.learning_rate
            if lr != self._lr_written:
                self._lr_written = lr
                self.lr.value = lr
        frac = snap.iteration / snap.target if snap.target else 0.0
        self.progress.value = float(min(100.0, 100.0 * frac))
        self.progress.animated = snap.status in ("running", "compiling")
        self.progress.color = "red" if snap.status in ("diverged", "error") else None
        comp = worker.compile_seconds if worker is not None else None
        extra = f" (compiled in {comp:.1f} s)" if comp else ""
        text = f"**{snap.status}**: {snap.message}{extra}"
        if snap.status in ("diverged", "error"):
            text = f"⚠ {text}"
        self.status.content = text
        if snap.status != self._last_status:
            if snap.status in ("diverged", "error"):
                notify(self.server, None, "Optimiser", snap.message, error=True)
            self._last_status = snap.status
