"""The seed's figures (matplotlib, Agg backend; no display needed).

* :func:`plot_rpy`: roll / pitch / yaw (degrees, ZYX) of the estimate against time (seconds from
  the first IMU sample), with VICON and plain integration when given, three stacked subplots,
  spans where a gyro channel is saturated shaded.
* :func:`plot_cost`: the cost per iteration on a log axis, total and each weighted term.

Both return a :class:`matplotlib.figure.Figure`; :func:`save_figure` writes it as PNG without
silently overwriting.
"""

from __future__ import annotations

import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from core import quaternion as Q  # noqa: E402
from core.errors import OutputExistsError  # noqa: E402


@dataclass(frozen=True)
class Series:
    """One orientation trajectory to draw.

    Attributes:
        label: legend text.
        ts: (N,) seconds (same clock as the other series).
        quat: (N, 4) wxyz body -> world (already yaw-aligned if it should be).
        style: matplotlib format string (``"-"``, ``"--"`` ...).
    """

    label: str
    ts: np.ndarray
    quat: np.ndarray
    style: str = "-"


def saturation_spans(ts: np.ndarray, saturated: np.ndarray | None) -> list[tuple[float, float]]:
    """Contiguous time spans ``(t_start, t_end)`` (seconds) where any gyro channel is saturated.

    ``saturated`` is (N,) or (N, 3) bool on the samples ``ts``; None gives no spans.
    """
    if saturated is None:
        return []
    s = np.asarray(saturated, bool)
    if s.ndim == 2:
        s = s.any(axis=1)
    if not s.any():
        return []
    edges = np.diff(np.concatenate([[0], s.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    ts = np.asarray(ts, dtype=np.float64)
    return [(float(ts[a]), float(ts[b])) for a, b in zip(starts, ends, strict=True)]


def plot_rpy(
    series: Sequence[Series],
    *,
    t0: float | None = None,
    spans: Sequence[tuple[float, float]] = (),
    title: str = "",
) -> Figure:
    """Three stacked subplots: roll, pitch, yaw in degrees against seconds since ``t0``.

    ``t0`` defaults to the first time of the first series. ``spans`` (absolute seconds) are
    shaded (gyro saturation). Roll and yaw are unwrapped per series for readability (near
    pitch +-90 deg ZYX roll and yaw are ill-defined and jump; the metrics wrap differences).
    """
    if not series:
        raise ValueError("plot_rpy needs at least one series")
    t0 = float(series[0].ts[0]) if t0 is None else float(t0)
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True, constrained_layout=True)
    names = ("roll", "pitch", "yaw")
    for s in series:
        rpy = np.degrees(Q.to_euler_zyx(np.asarray(s.quat, dtype=np.float64)))
        finite = np.isfinite(rpy).all(axis=1)
        for k in (0, 2):  # roll and yaw live on the circle; pitch is in [-90, 90]
            rpy[finite, k] = np.degrees(np.unwrap(np.radians(rpy[finite, k])))
        t = np.asarray(s.ts, dtype=np.float64) - t0
        for i, ax in enumerate(axes):
            ax.plot(t, rpy[:, i], s.style, lw=1.0, label=s.label)
    for i, ax in enumerate(axes):
        for k, (a, b) in enumerate(spans):
            ax.axvspan(a - t0, b - t0, color="tab:red", alpha=0.15, lw=0,
                       label="gyro saturated" if (i == 0 and k == 0) else None)
        ax.set_ylabel(f"{names[i]} [deg]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    return fig


def plot_cost(
    cost_history: Sequence[float],
    terms: Mapping[str, Sequence[float]] | None = None,
    *,
    title: str = "",
    iterations: Sequence[int] | None = None,
) -> Figure:
    """Cost per iteration, log y: the total and each weighted term (``terms`` name -> values).

    ``iterations``: the iteration of each entry (a decimated PGD history,
    ``EstimateResult.info["cost_history_iterations"]``); default 0, 1, 2, ...
    """
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    c = np.asarray(cost_history, dtype=np.float64)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost")
    if not np.any(np.isfinite(c) & (c > 0)):
        ax.text(0.5, 0.5, "this method has no cost function", ha="center", va="center",
                transform=ax.transAxes)
    else:
        x = (np.asarray(iterations, dtype=np.float64) if iterations is not None
             and len(iterations) == c.shape[0] else np.arange(c.shape[0]))
        ax.semilogy(x, c, "-", lw=1.5, label="total")
        for name, values in (terms or {}).items():
            v = np.asarray(values, dtype=np.float64)
            ax.semilogy(x if v.shape[0] == x.shape[0] else np.arange(v.shape[0]), v, "--",
                        lw=1.0, label=name)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return fig


def figure_png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """Render a figure to PNG bytes and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def save_figure(fig: Figure, path: str | os.PathLike[str], *, force: bool = False) -> Path:
    """Write ``fig`` as PNG to ``path`` (atomically); refuses to overwrite unless ``force``.

    Raises :class:`core.errors.OutputExistsError` when the file exists and ``force`` is False.
    """
    path = Path(path)
    if path.exists() and not force:
        plt.close(fig)
        raise OutputExistsError(path)
    data = figure_png_bytes(fig)
    try:
        from core.io import atomic_write_bytes
    except ImportError:  # pragma: no cover - core.io is part of the project
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    else:
        atomic_write_bytes(path, data, force=force)
    return path


def cost_plot_path(rpy_path: str | os.PathLike[str]) -> Path:
    """``<stem>_cost.png`` beside the roll/pitch/yaw figure."""
    p = Path(rpy_path)
    return p.with_name(f"{p.stem}_cost.png")
