"""Data panel: pick a dataset (course-layout folder or the synthetic rig), upload files."""

from __future__ import annotations

import viser

from app.panels.common import guarded, notify
from app.state import AppState

#: Upload buttons: label -> kind passed to :meth:`AppState.upload`.
UPLOADS: dict[str, str] = {"Upload IMU": "imu", "Upload VICON": "vicon",
                           "Upload camera": "camera"}


class DataPanel:
    def __init__(self, server: viser.ViserServer, state: AppState) -> None:
        self.server, self.state = server, state
        with server.gui.add_folder("Data"):
            self.dropdown = server.gui.add_dropdown(
                "Dataset", options=tuple(state.dataset_names),
                initial_value=state.dataset_names[0],
                hint="Synthetic rig, or a set of the --data folder (imu/, vicon/, cam/)",
            )
            self.uploads = {}
            for label, kind in UPLOADS.items():
                btn = server.gui.add_upload_button(
                    label, icon=viser.Icon.UPLOAD,
                    hint=f"{kind} file (.p / .npz; limit {state.upload_limit / 1e6:.0f} MB). "
                         "Checked by the same safe loader as files on disk.",
                )
                btn.on_upload(self._make_upload(kind))
                self.uploads[kind] = btn
            self.info = server.gui.add_markdown("")
        self._written: str | None = None

        @self.dropdown.on_update
        @guarded(server, "Dataset")
        def _(event: viser.GuiEvent) -> None:
            name = self.dropdown.value
            ds = state.dataset
            if ds is not None and ds.name == name:
                return
            self._written = None  # a failed load puts the loaded name back
            handle = notify_loading(server, event.client, name)
            try:
                state.select_dataset(name)
            except Exception:
                if ds is not None:
                    self.dropdown.value = ds.name  # keep showing what is loaded
                raise
            finally:
                if handle is not None:
                    handle.remove()

    def _make_upload(self, kind: str):
        @guarded(self.server, f"Upload {kind}")
        def on_upload(event: viser.GuiEvent) -> None:
            f = event.target.value
            ds = self.state.upload(kind, f.name, f.content)
            notify(self.server, event.client, "Upload",
                   f"{f.name}: loaded as {kind}; dataset is now '{ds.name}'")

        return on_upload

    def refresh(self, topics: set[str]) -> None:
        if "dataset" not in topics or self.state.dataset is None:
            return
        ds = self.state.dataset
        names = tuple(self.state.dataset_names)
        if tuple(self.dropdown.options) != names:
            self.dropdown.options = names
        if ds.name != self._written:  # mirror state changes, not a pending client choice
            self._written = ds.name
            self.dropdown.value = ds.name
        parts = [f"**{ds.name}**: {len(ds.samples)} IMU samples over {ds.duration:.1f} s"]
        parts.append(f"VICON: {len(ds.vicon)} frames" if ds.vicon is not None else "VICON: none")
        if ds.camera is not None:
            _, h, w, _ = ds.camera.frames.shape
            parts.append(f"camera: {len(ds.camera)} frames {w}x{h}")
        else:
            parts.append("camera: none")
        self.info.content = "  \n".join(parts)


def notify_loading(server: viser.ViserServer, client: viser.ClientHandle | None, name: str):
    if client is None:
        return None
    try:
        return client.add_notification("Loading", f"loading {name} ...", loading=True,
                                       with_close_button=False)
    except Exception:
        return None
