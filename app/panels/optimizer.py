"""Optimizer panel: learning rate, iterations, pace, term weights, Run / Pause / Reset, status.

The learning rate can be changed while the optimizer runs: it takes effect at the next chunk
of fused iterations (no recompilation) and the cost plot marks where it changed. The pace
(iterations per second, or "max") keeps a default run long enough to steer it.
"""

from __future__ import annotations

import viser

from app.optimizer_worker import DEFAULT_PACE
from app.panels.common import guarded, notify
from app.state import AppState

#: Range of the "Learning rate" control (the issue asks for at least 1e-5 .. 1e-1).
LEARNING_RATE_MIN, LEARNING_RATE_MAX = 1e-5, 1e-1

#: Options of the "Pace (it/s)" dropdown: iterations per second, or as fast as possible.
PACE_MAX = "max"
PACE_OPTIONS: tuple[str, ...] = ("5", "10", "20", "50", "100", "200", "500", PACE_MAX)


def pace_label(pace: float | None) -> str:
    """Dropdown label of a pace (iterations per second; None = as fast as possible)."""
    return PACE_MAX if pace is None else f"{pace:g}"


def parse_pace(label: str) -> float | None:
    """Iterations per second of a dropdown label (None for "max")."""
    return None if label == PACE_MAX else float(label)


class OptimizerPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        gui = server.gui
        with gui.add_folder("Optimizer"):
            self.gui_learning_rate = gui.add_number(
                "Learning rate", initial_value=0.01, min=LEARNING_RATE_MIN,
                max=LEARNING_RATE_MAX, step=1e-5,
                hint="PGD step size (1e-5 .. 1e-1); applies at the next chunk of iterations "
                     "while running")
            self.gui_iterations = gui.add_number("Iterations", initial_value=200, min=1,
                                                 max=100000, step=1)
            self.gui_pace = gui.add_dropdown(
                "Pace (it/s)", options=PACE_OPTIONS,
                initial_value=pace_label(state.pace),
                hint=f"iterations per second (default {DEFAULT_PACE:g}: a 200-iteration run "
                     "lasts 10 s, time to change the learning rate); max = full speed")
            self.gui_motion_weight = gui.add_number("Motion weight", initial_value=1.0,
                                                    min=0.0, max=1e6, step=0.01,
                                                    hint="weight of the motion-model term")
            self.gui_gravity_weight = gui.add_number(
                "Gravity weight", initial_value=1.0, min=0.0, max=1e6, step=0.01,
                hint="weight of the accelerometer (gravity) term")
            self.gui_run = gui.add_button("Run", icon=viser.Icon.PLAYER_PLAY, color="green")
            self.gui_pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.gui_reset = gui.add_button("Reset", icon=viser.Icon.REFRESH,
                                            hint="back to plain integration")
            self.gui_progress = gui.add_progress_bar(0.0)
            self.gui_status = gui.add_markdown("Optimizer: starting ...")
        self._last_status = ""
        self._learning_rate_written: float | None = None
        self._pace_written: float | None | str = "unset"

        @self.gui_run.on_click
        @guarded(server, "Run")
        def _(_: viser.GuiEvent) -> None:
            state.run_optimizer(int(self.gui_iterations.value),
                                float(self.gui_learning_rate.value),
                                float(self.gui_motion_weight.value),
                                float(self.gui_gravity_weight.value))

        @self.gui_pause.on_click
        @guarded(server, "Pause")
        def _(_: viser.GuiEvent) -> None:
            state.pause_optimizer()

        @self.gui_reset.on_click
        @guarded(server, "Reset")
        def _(_: viser.GuiEvent) -> None:
            state.reset_optimizer()

        @self.gui_learning_rate.on_update
        @guarded(server, "Learning rate")
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                state.set_learning_rate(float(self.gui_learning_rate.value))

        @self.gui_pace.on_update
        @guarded(server, "Pace")
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                state.set_pace(parse_pace(self.gui_pace.value))

    def refresh(self, topics: set[str]) -> None:
        if not topics & {"status", "cost", "dataset"}:
            return
        st = self.state
        snap = st.snapshot
        worker = st.optimizer
        if worker is not None:
            # Write only when the optimizer's rate changed since we last wrote it (another
            # tab): a different value in the handle may be this client's edit whose callback
            # has not run yet, and must not be overwritten.
            learning_rate = worker.learning_rate
            if learning_rate != self._learning_rate_written:
                self._learning_rate_written = learning_rate
                self.gui_learning_rate.value = learning_rate
        if st.pace != self._pace_written and pace_label(st.pace) in PACE_OPTIONS:
            self._pace_written = st.pace  # same rule for the pace
            self.gui_pace.value = pace_label(st.pace)
        frac = snap.iteration / snap.target if snap.target else 0.0
        self.gui_progress.value = float(min(100.0, 100.0 * frac))
        self.gui_progress.animated = snap.status in ("running", "compiling")
        self.gui_progress.color = "red" if snap.status in ("diverged", "error") else None
        comp = worker.compile_seconds if worker is not None else None
        extra = f" (compiled in {comp:.1f} s)" if comp else ""
        text = f"**{snap.status}**: {snap.message}{extra}"
        if snap.status in ("diverged", "error"):
            text = f"⚠ {text}"
        self.gui_status.content = text
        if snap.status != self._last_status:
            if snap.status in ("diverged", "error"):
                notify(self.server, None, "Optimizer", snap.message, error=True)
            self._last_status = snap.status
