"""Plots (viser uPlot): roll / pitch / yaw over time with a "now" marker, and cost vs
iteration (log scale) with both cost terms and the learning rate (where it changed).

The "now" marker is a fourth series on its own fixed 0..1 scale: three extra samples at the
current time (values -1, 2, -1) draw a vertical line; everywhere else it sits at -1, below the
plot area, so nothing else is drawn. The other series get their interpolated value at the
inserted samples, so their curves are unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import viser

from app.estimates import CAMERA, PGD, SMOOTHER
from app.rig_model import COLORS, hex_color
from app.scene import NAMES
from app.state import AppState

AXES = ("roll", "pitch", "yaw")
#: Orientation-plot series after the time axis: every estimate, then the references.
ESTIMATE_SERIES = (PGD, SMOOTHER, CAMERA)
ESTIMATE_COLORS: dict[str, tuple[int, int, int]] = {
    PGD: COLORS["estimate"], SMOOTHER: (140, 60, 200), CAMERA: (205, 30, 95)}

#: At most this many cost records are sent (decimated uniformly, the last one kept).
MAX_COST_POINTS = 1500


def with_now_marker(t: np.ndarray, ys: list[np.ndarray], t_now: float
                    ) -> tuple[np.ndarray, ...]:
    """Insert three samples at ``t_now`` into ``t`` and ``ys`` and build the marker series."""
    k = int(np.searchsorted(t, t_now))
    tt = np.insert(t, k, [t_now] * 3)
    out = [tt]
    for y in ys:
        v = float(np.interp(t_now, t, y)) if len(t) else 0.0
        out.append(np.insert(y, k, [v] * 3))
    marker = np.full(tt.shape, -1.0)
    marker[k + 1] = 2.0
    out.append(marker)
    return tuple(out)


def y_range(ys: list[np.ndarray]) -> tuple[float, float]:
    """Padded (min, max) over the finite values of ``ys`` (degrees), rounded to 5 deg."""
    vals = np.concatenate([y[np.isfinite(y)] for y in ys] or [np.zeros(1)])
    if vals.size == 0:
        return (-180.0, 180.0)
    lo, hi = float(vals.min()), float(vals.max())
    pad = max(2.0, 0.05 * (hi - lo))
    return (float(np.floor((lo - pad) / 5) * 5), float(np.ceil((hi + pad) / 5) * 5))


def _series(label: str, color: tuple[int, int, int], **kw: Any) -> dict[str, Any]:
    return {"label": label, "stroke": hex_color(color), "width": 1.5, **kw}


class PlotsPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        gui = server.gui
        empty = np.zeros(0)
        # A movable panel docked on the left: the plots get room without pushing the controls.
        self.panel = gui.add_panel()
        # the panorama first (front and centre); filled by app.panels.panorama_view
        self.panorama_tab = self.panel.add_tab("Panorama", viser.Icon.PHOTO)
        with self.panel.add_tab("Orientation", viser.Icon.CHART_LINE):
            self.rpy: dict[str, viser.GuiUplotHandle] = {}
            for axis in AXES:
                self.rpy[axis] = gui.add_uplot(
                    data=(empty,) * (len(ESTIMATE_SERIES) + 4),
                    series=(
                        {"label": "t (s)"},
                        *[_series(n, ESTIMATE_COLORS[n]) for n in ESTIMATE_SERIES],
                        *[_series(NAMES[s], COLORS[s]) for s in ("vicon", "integration")],
                        {"label": "now", "stroke": "#d00", "width": 1.5, "scale": "now",
                         "points": {"show": False}},
                    ),
                    scales={"x": {"time": False, "auto": True},
                            "now": {"auto": False, "range": [0.0, 1.0]}},
                    axes=({}, {"label": f"{axis} (deg)"},),
                    legend={"show": axis == "roll"},
                    title=f"{axis.capitalize()} (deg)" + (", unwrapped" if axis == "yaw" else ""),
                    aspect=2.0,
                )
        with self.panel.add_tab("Cost", viser.Icon.CHART_DOTS):
            self.cost = gui.add_uplot(
                data=(empty,) * 5,
                series=(
                    {"label": "iteration"},
                    {"label": "total", "stroke": "#222", "width": 2},
                    {"label": "motion", "stroke": "#e67814", "width": 1.5},
                    {"label": "gravity", "stroke": "#2864dc", "width": 1.5},
                    {"label": "learning rate", "stroke": "#a0a", "width": 1, "dash": [4, 3],
                     "scale": "lr"},
                ),
                scales={"x": {"time": False, "auto": True}, "y": {"distr": 3},
                        "lr": {"distr": 3}},
                axes=({"label": "iteration"}, {"label": "cost (log)"},
                      {"scale": "lr", "side": 1, "label": "learning rate",
                       "grid": {"show": False}}),
                legend={"show": True},
                title="Cost vs iteration",
                aspect=1.3,
            )
        self.panel.dock_left()
        self.panel.set_width(460)
        self._rpy_cache: dict[str, Any] | None = None
        self._ranges: dict[str, tuple[float, float]] = {}

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if st.dataset is None:
            return
        if self._rpy_cache is None or topics & {"estimate", "dataset"}:
            self._rpy_cache = st.rpy_series()
        if topics & {"estimate", "dataset", "time"}:
            self._draw_rpy()
        if topics & {"cost", "dataset"}:
            self._draw_cost()

    def _draw_rpy(self) -> None:
        data = self._rpy_cache
        assert data is not None
        t = data["t"]
        nan = np.full(t.shape, np.nan)
        est = data.get("estimates", {})
        for i, axis in enumerate(AXES):
            ys = [est[n][:, i] if n in est else nan for n in ESTIMATE_SERIES]
            ys += [data["vicon"][:, i] if data["vicon"] is not None else nan,
                   data["integration"][:, i]]
            # uPlot draws NaN as nothing; a missing VICON series simply stays empty.
            # Explicit y range: uPlot's auto-range does not skip NaN (VICON gaps).
            rng = y_range(ys)
            if self._ranges.get(axis) != rng:
                self._ranges[axis] = rng
                self.rpy[axis].scales = {"x": {"time": False, "auto": True},
                                         "y": {"auto": False, "range": list(rng)},
                                         "now": {"auto": False, "range": [0.0, 1.0]}}
            self.rpy[axis].data = with_now_marker(t, ys, self.state.time)

    def _draw_cost(self) -> None:
        hist = self.state.snapshot.history
        if not hist:
            self.cost.data = (np.zeros(0),) * 5
            return
        idx = np.unique(np.linspace(0, len(hist) - 1, min(len(hist), MAX_COST_POINTS))
                        .round().astype(int))
        recs = [hist[i] for i in idx]
        nan = float("nan")
        it = np.array([r.iteration for r in recs], dtype=np.float64)
        total = np.array([r.total for r in recs])
        motion = np.array([r.terms.get("motion", nan) for r in recs])
        gravity = np.array([r.terms.get("gravity", nan) for r in recs])
        learning_rate = np.array([r.learning_rate for r in recs])
        self.cost.data = (it, total, motion, gravity, learning_rate)
