"""Metrics panel: MAE / RMSE roll, pitch, yaw vs VICON, one row per estimate (PGD, smoother,
smoother + camera when computed) and plain integration, plus the calibration summary (static
period, biases, saturation)."""

from __future__ import annotations

import viser

from app.panels.common import md_table
from app.state import AppState


class MetricsPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        with server.gui.add_folder("Metrics"):
            self.metrics = server.gui.add_markdown("")
        with server.gui.add_folder("Calibration", expand_by_default=False):
            self.calibration = server.gui.add_markdown("")

    def refresh(self, topics: set[str]) -> None:
        st = self.state
        if st.dataset is None:
            return
        if topics & {"estimate", "dataset"}:
            self.metrics.content = self.metrics_markdown()
        if "dataset" in topics:
            self.calibration.content = self.calibration_markdown()

    def metrics_markdown(self) -> str:
        st = self.state
        m = st.metrics()
        if m["estimate"] is None:
            return f"vs VICON: {m['error'] or 'n/a'}"
        rows = []
        items = [*m["rows"].items(), ("integration", m["integration"])]
        for name, r in items:
            shown = name == st.estimate_source
            label = f"**{name}** (shown)" if shown else name
            rows.append([label] + [f"{r.mae_deg[a]:.2f} / {r.rmse_deg[a]:.2f}"
                                   for a in ("roll", "pitch", "yaw")])
        e = m["estimate"]
        return (md_table(["vs VICON (deg)", "roll MAE/RMSE", "pitch", "yaw"], rows)
                + f"\n\n{e.n_matched} VICON frames, heading aligned over the first "
                  f"{e.align_seconds:g} s (each estimate its own offset)")

    def calibration_markdown(self) -> str:
        ds = self.state.dataset
        assert ds is not None
        r = ds.report
        if r is None:
            return "pre-calibrated samples (no calibration report)"
        lines = [
            f"- static period: {r.static_samples} samples ({r.static_seconds:.2f} s)",
            f"- gyro bias (counts): {', '.join(f'{v:.1f}' for v in r.gyro_bias_counts)} "
            f"({r.gyro_bias_source})",
            f"- acc bias (counts): {', '.join(f'{v:.1f}' for v in r.acc_bias_counts)} "
            f"({r.acc_bias_source})",
        ]
        if r.saturation_runs:
            lines.append(f"- ⚠ gyro saturation: {len(r.saturation_runs)} runs, "
                         f"{100 * r.saturated_fraction:.1f}% of samples (yaw goes wrong there)")
        else:
            lines.append("- no gyro saturation")
        lines.append(f"- {r.yaw_note}")
        return "\n".join(lines)
