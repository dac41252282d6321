"""The app's state and its handlers, independent of viser (unit-testable without a browser).

One :class:`AppState` is shared by every browser tab, so all tabs see the same dataset, time,
estimate, cost history and panorama. GUI callbacks call the handler methods below; the state
changes, then notifies listeners with the names of the *topics* that changed (:data:`Topic`:
``"dataset"``, ``"time"``, ``"estimate"``, ``"cost"``, ``"panorama"``, ``"status"``). The viser side
(:mod:`app.server`) coalesces those notifications and redraws at a throttled rate, so a worker
that publishes 100 times a second does not flood the browsers.

Threads: the optimizer (:mod:`app.optimizer_worker`), the stitcher (:mod:`app.stitch_worker`)
and the timeline player (:mod:`app.timeline`) each run in their own daemon thread; loading a
dataset runs in the caller's thread (viser runs callbacks in a thread pool, not on its event
loop).
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.dataset import DEFAULT_UPLOAD_LIMIT, Dataset, build_dataset, load_uploaded
from app.estimates import BACKGROUND, CAMERA, PGD, BackgroundEstimates
from app.optimizer_worker import DEFAULT_PACE, OptimizerSnapshot, OptimizerWorker
from app.stitch_worker import StitchProgress, StitchWorker
from app.timeline import Player
from core import quaternion as Q
from core.data import Camera, ImuSamples, RawImu, Vicon
from core.errors import DataError, ImuPanoramaError

#: What changed; listeners redraw the views that show it.
Topic = Literal["dataset", "time", "estimate", "cost", "panorama", "status"]

Listener = Callable[[set[Topic]], None]

#: Accepted PGD learning rates (the GUI offers 1e-5 .. 1e-1).
LEARNING_RATE_RANGE = (1e-7, 1.0)

#: Projections offered in the "Projection" dropdown.
PROJECTIONS: tuple[str, ...] = ("spherical", "cylindrical")


class AppState:
    """Datasets, the current time and the workers that act on the current dataset.

    Args:
        datasets: name -> zero-argument loader returning a :class:`Dataset` (loaded lazily
            on selection; the first one is loaded by :meth:`start`), or a pair ``(dataset,
            camera loader)`` whose camera is loaded in the background and attached later.
        export_dir: if given, "Export panorama PNG" also writes the PNG there (never
            overwriting: temporary name + rename, refusing an existing name).
        upload_limit: uploads above this many bytes are refused.
        panorama_width: width of the full-resolution panorama, pixels.
    """

    def __init__(
        self,
        datasets: dict[str, Callable[[], Dataset]],
        export_dir: str | Path | None = None,
        upload_limit: int = DEFAULT_UPLOAD_LIMIT,
        panorama_width: int = 1920,
    ) -> None:
        if not datasets:
            raise DataError(None, "no dataset to show")
        self.loaders: dict[str, Callable[[], Any]] = dict(datasets)
        self.camera_pending = False
        self.export_dir = Path(export_dir) if export_dir is not None else None
        self.upload_limit = int(upload_limit)
        self.panorama_width = int(panorama_width)
        self._lock = threading.RLock()
        self._listeners: list[Listener] = []
        self.dataset: Dataset | None = None
        self.last_error: str | None = None
        self.time = 0.0  # seconds from the first IMU sample
        self.optimizer: OptimizerWorker | None = None
        self.stitcher: StitchWorker | None = None
        self.projection = PROJECTIONS[0]
        self.follow_timeline = True
        self.pace: float | None = DEFAULT_PACE  # optimizer iterations per second (None: max)
        #: Set once the first page is shown (the server clears it at start and sets it after
        #: the first tab connected); the JAX warm-up and the synthetic camera wait for it so
        #: they do not compete with the first page for the CPU and the GIL. Set by default.
        self.page_served = threading.Event()
        self.page_served.set()
        self._last_opt_version = -1
        self._stitched_version = -1
        self._metrics_cache: tuple[Any, dict[str, Any]] | None = None
        self.estimate_name = PGD  # the "Estimate" dropdown: drives the rig and the panorama
        self.estimates: BackgroundEstimates | None = None
        self._stitched_source = PGD
        self.player = Player(lambda: self.time, lambda: self.duration, self.set_time,
                             on_state=lambda _p: self._notify({"status"}))

    # ------------------------------------------------------------------ listeners
    def add_listener(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def _notify(self, topics: set[Topic]) -> None:
        for fn in list(self._listeners):
            fn(set(topics))

    # ------------------------------------------------------------------ datasets
    @property
    def dataset_names(self) -> list[str]:
        return list(self.loaders)

    def start(self, name: str | None = None) -> None:
        """Load the first (or named) dataset and warm the optimizer up in the background."""
        self.select_dataset(name or next(iter(self.loaders)))

    def select_dataset(self, name: str) -> Dataset:
        """Load dataset ``name`` and make it current; on failure the previous one stays."""
        if name not in self.loaders:
            raise DataError(name, "no such dataset")
        if self.dataset is not None and self.dataset.name == name:
            return self.dataset
        loaded = self.loaders[name]()  # may raise: nothing has changed yet
        camera_loader = None
        if isinstance(loaded, tuple):
            loaded, camera_loader = loaded
        self.set_dataset(loaded)
        if camera_loader is not None:
            self.camera_pending = True
            threading.Thread(target=self._load_camera, args=(loaded, camera_loader),
                             name="camera-load", daemon=True).start()
        return loaded

    def _load_camera(self, ds: Dataset, loader: Callable[[], Camera | None]) -> None:
        # Let the first page and then the JIT warm-up have the CPU first (2 cores): the
        # optimizer is what makes the page usable, the camera only fills the panorama.
        self.page_served.wait(30.0)
        end = time.monotonic() + 30.0
        while time.monotonic() < end and self.dataset is ds:
            opt = self.optimizer
            if opt is None or opt.compile_seconds is not None or opt.snapshot.status == "error":
                break
            time.sleep(0.1)
        try:
            cam = loader()
        except Exception as err:  # report; the dataset stays usable without a camera
            self.camera_pending = False
            self.last_error = f"camera: {err}"
            self._notify({"panorama", "status"})
            return
        self.attach_camera(ds, cam)

    def attach_camera(self, ds: Dataset, camera: Camera | None) -> None:
        """Give dataset ``ds`` its camera frames (keeps the optimizer and its estimate)."""
        import dataclasses

        with self._lock:
            self.camera_pending = False
            if camera is None:
                self._notify({"panorama"})
                return
            full = dataclasses.replace(ds, camera=camera)
            self.loaders[ds.name] = lambda d=full: d
            if self.dataset is not ds:  # the user moved on; used when re-selected
                return
            self.dataset = full
            self.stitcher = StitchWorker(camera, on_update=self._on_stitch,
                                         width=self.panorama_width, projection=self.projection)
            self._stitch_with_estimate()
            self._retarget_stitch()
        self._notify({"dataset", "time", "panorama", "estimate"})

    def set_dataset(self, ds: Dataset) -> None:
        """Make ``ds`` current: new optimizer and stitcher, time back to 0."""
        with self._lock:
            self.player.pause()
            old_opt, old_st, old_est = self.optimizer, self.stitcher, self.estimates
            self.dataset = ds
            if ds.name not in self.loaders:
                self.loaders[ds.name] = lambda d=ds: d
            self.time = 0.0
            self.camera_pending = False
            self._metrics_cache = None
            self.optimizer = OptimizerWorker(ds.samples, ds.q0, on_update=self._on_optimizer,
                                             pace=self.pace)
            self._after_page_served(self.optimizer.warm_up)
            opt = self.optimizer
            self.estimates = BackgroundEstimates(
                ds.samples, ds.q0, on_update=self._on_background,
                wait_for=lambda: self.page_served.is_set() and (
                    opt.compile_seconds is not None or opt.snapshot.status == "error"))
            self.estimates.start_smoother()
            self.stitcher = None
            if ds.camera is not None and len(ds.camera) > 0:
                self.stitcher = StitchWorker(ds.camera, on_update=self._on_stitch,
                                             width=self.panorama_width,
                                             projection=self.projection)
                self._stitch_with_estimate()
                self._retarget_stitch()
        for w in (old_opt, old_st, old_est):
            if w is not None:
                w.close()
        self._notify({"dataset", "time", "estimate", "cost", "panorama", "status"})

    def _after_page_served(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` now, or in a thread once :attr:`page_served` is set."""
        if self.page_served.is_set():
            fn()
            return

        def wait_then_call() -> None:
            self.page_served.wait()
            fn()

        threading.Thread(target=wait_then_call, name="after-first-page", daemon=True).start()

    def upload(self, kind: str, filename: str, content: bytes) -> Dataset:
        """Handle an uploaded IMU / VICON / camera file.

        An IMU file becomes a new dataset ``"upload: <name>"`` (added to the dropdown); a VICON or
        camera file is attached to the current dataset. A file that fails validation raises a
        :class:`DataError` (shown as a notification) and the current dataset stays as it was.
        """
        obj = load_uploaded(kind, filename, content, limit=self.upload_limit)
        cur = self.dataset
        if kind == "imu":
            name = f"upload: {Path(filename).name}"
            if isinstance(obj, RawImu):
                ds = build_dataset(name, obj)
            else:
                samples = getattr(obj, "samples", obj)
                if not isinstance(samples, ImuSamples):
                    raise DataError(filename, "not an IMU recording")
                ds = build_dataset(name, None, samples=samples)
        elif cur is None:
            raise DataError(filename, "load an IMU file first")
        elif kind == "vicon":
            assert isinstance(obj, Vicon)
            ds = build_dataset(f"{cur.name} + {Path(filename).name}", cur.raw, obj, cur.camera,
                               samples=cur.samples if cur.raw is None else None)
        else:
            assert isinstance(obj, Camera)
            ds = build_dataset(f"{cur.name} + {Path(filename).name}", cur.raw, cur.vicon, obj,
                               samples=cur.samples if cur.raw is None else None)
        self.loaders[ds.name] = lambda d=ds: d
        self.set_dataset(ds)
        return ds

    # ------------------------------------------------------------------ time
    @property
    def duration(self) -> float:
        return self.dataset.duration if self.dataset is not None else 0.0

    def set_time(self, t: float) -> float:
        """Move every view to ``t`` seconds from the start (clamped); returns the time used."""
        t = float(np.clip(float(t), 0.0, self.duration))
        if t == self.time:
            return t
        self.time = t
        self._retarget_stitch()
        self._notify({"time"})
        return t

    def step(self, direction: int) -> float:
        """Step to the next (``+1``) or previous (``-1``) camera frame (0.1 s without camera)."""
        ds = self.dataset
        if ds is None:
            return 0.0
        if ds.camera is not None and len(ds.camera) > 0:
            rel = ds.camera.ts - ds.t0
            if direction > 0:
                i = int(np.searchsorted(rel, self.time + 1e-6, side="right"))
                return self.set_time(rel[min(i, len(rel) - 1)] if i < len(rel) else self.duration)
            i = int(np.searchsorted(rel, self.time - 1e-6, side="left")) - 1
            return self.set_time(rel[i] if i >= 0 else 0.0)
        return self.set_time(self.time + 0.1 * (1 if direction > 0 else -1))

    # ------------------------------------------------------------------ views' queries
    @property
    def estimate(self) -> np.ndarray:
        """(N, 4) the selected estimate ("Estimate" dropdown); PGD (the optimizer's last good
        trajectory, else integration) while a background one is not ready."""
        ds = self.dataset
        assert ds is not None
        bg = self._selected_background()
        if bg is not None:
            return bg.quat
        return self.pgd_estimate

    @property
    def pgd_estimate(self) -> np.ndarray:
        """(N, 4) the optimizer's last good trajectory, else plain integration."""
        ds = self.dataset
        assert ds is not None
        snap = self.optimizer.snapshot if self.optimizer else None
        if snap is not None and snap.trajectory is not None:
            return snap.trajectory
        return ds.integration

    @property
    def snapshot(self) -> OptimizerSnapshot:
        return self.optimizer.snapshot if self.optimizer else OptimizerSnapshot()

    def poses_at(self, t: float | None = None) -> dict[str, np.ndarray | None]:
        """wxyz (body -> world) of ``estimate``, ``vicon`` and ``integration`` at time ``t``.

        VICON is None outside its time range or without VICON.
        """
        ds = self.dataset
        assert ds is not None
        tq = np.array([ds.t0 + (self.time if t is None else float(t))])
        out: dict[str, np.ndarray | None] = {
            "estimate": Q.slerp(ds.ts, self.estimate, tq)[0],
            "integration": Q.slerp(ds.ts, ds.integration, tq)[0],
            "vicon": None,
        }
        if ds.vicon is not None and ds.vicon_quat is not None and len(ds.vicon) > 1:
            # Within a second of VICON's range, show its first / last frame.
            vts = ds.vicon.ts
            tv = np.where(np.abs(tq - np.clip(tq, vts[0], vts[-1])) <= 1.0,
                          np.clip(tq, vts[0], vts[-1]), tq)
            q = Q.slerp(vts, ds.vicon_quat, tv)[0]
            out["vicon"] = q if np.isfinite(q).all() else None
        for k in ("estimate", "integration"):
            q = out[k]
            if q is not None and not np.isfinite(q).all():
                out[k] = None
        return out

    def camera_frame_at(self, t: float | None = None) -> tuple[int, np.ndarray] | None:
        """``(index, frame (H, W, 3) uint8)`` of the last camera frame at or before ``t``."""
        ds = self.dataset
        if ds is None or ds.camera is None or len(ds.camera) == 0:
            return None
        tt = ds.t0 + (self.time if t is None else float(t))
        i = int(np.searchsorted(ds.camera.ts, tt, side="right")) - 1
        i = max(i, 0)
        return i, np.asarray(ds.camera.frames[i])

    def rpy_series(self, max_points: int = 800) -> dict[str, Any]:
        """Roll / pitch / yaw in degrees over time (decimated) for the plots, yaw unwrapped
        (continuous through +-180 deg, :func:`core.evaluation.continuous_euler_deg`).

        Returns ``{"t": (P,), "estimate": (P, 3) (the selected one), "estimates": {name:
        (P, 3)} (PGD and every finished background estimate), "integration": (P, 3),
        "vicon": (P, 3) or None}``, all on the same time axis (seconds from start); VICON is
        slerped onto it.
        """
        from core.evaluation import continuous_euler_deg

        ds = self.dataset
        assert ds is not None
        step = max(1, int(np.ceil(len(ds.ts) / max_points)))
        idx = np.arange(0, len(ds.ts), step)
        ts = ds.ts[idx]
        out: dict[str, Any] = {"t": ts - ds.t0}
        out["estimates"] = {name: continuous_euler_deg(q)[idx]
                            for name, q in self.all_estimates().items()}
        out["estimate"] = out["estimates"].get(self.estimate_source,
                                               continuous_euler_deg(self.estimate)[idx])
        out["integration"] = continuous_euler_deg(ds.integration)[idx]
        out["vicon"] = None
        if ds.vicon is not None and ds.vicon_quat is not None and len(ds.vicon) > 1:
            out["vicon"] = continuous_euler_deg(Q.slerp(ds.vicon.ts, ds.vicon_quat, ds.ts))[idx]
        return out

    def metrics(self) -> dict[str, Any]:
        """MAE / RMSE roll, pitch, yaw vs VICON (degrees) of every estimate and integration.

        ``{"estimate": VsViconMetrics | None (the selected one), "rows": {name:
        VsViconMetrics} (PGD, each finished background estimate), "integration": ...,
        "error": str | None}``; cached per estimate version and selection.
        """
        ds = self.dataset
        assert ds is not None
        estimates = self.all_estimates()
        key = (self.snapshot.version, self.estimate_source, tuple(estimates))
        cached = self._metrics_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        out: dict[str, Any] = {"estimate": None, "integration": None, "rows": {}, "error": None}
        if ds.vicon is None:
            out["error"] = "no VICON for this dataset"
        else:
            from core.evaluation import evaluate_vicon

            try:
                out["rows"] = {name: evaluate_vicon(ds.ts, q, ds.vicon)
                               for name, q in estimates.items()}
                out["estimate"] = out["rows"][self.estimate_source]
                out["integration"] = evaluate_vicon(ds.ts, ds.integration, ds.vicon)
            except ImuPanoramaError as err:
                out["error"] = str(err)
        self._metrics_cache = (key, out)
        return out

    # ------------------------------------------------------------------ estimates
    def estimate_options(self) -> list[str]:
        """Names for the "Estimate" dropdown: PGD, smoother and, where the set has a camera,
        the camera-aided one."""
        ds = self.dataset
        names = [PGD, BACKGROUND[0]]
        if ds is not None and ds.camera is not None and len(ds.camera) > 0:
            names.append(CAMERA)
        return names

    def all_estimates(self) -> dict[str, np.ndarray]:
        """name -> (N, 4) of PGD and every finished background estimate, dropdown order."""
        out = {PGD: self.pgd_estimate}
        if self.estimates is not None:
            out.update({n: e.quat for n, e in self.estimates.ready().items()})
        return out

    @property
    def estimate_source(self) -> str:
        """The estimate actually shown: the selected one, or PGD while it is not ready."""
        bg = self._selected_background()
        return bg.name if bg is not None else PGD

    def _selected_background(self) -> Any:
        if self.estimate_name == PGD or self.estimates is None:
            return None
        return self.estimates.get(self.estimate_name)

    def estimate_status(self) -> str:
        """One line for the page about the background estimates."""
        if self.estimates is None:
            return ""
        parts = [f"{n}: {self.estimates.status[n]}" for n in BACKGROUND
                 if n != CAMERA or CAMERA in self.estimate_options()
                 or self.estimates.status[n] != "not started"]
        if self.estimate_name != self.estimate_source:
            parts.append(f"showing {self.estimate_source} until {self.estimate_name} is ready")
        return "  \n".join(parts)

    def select_estimate(self, name: str) -> None:
        """Choose the estimate that drives the rig and the panorama (restitches it).

        A background estimate that is not ready yet is started (the camera-aided one) and
        takes over when it finishes; PGD is shown meanwhile."""
        if name not in self.estimate_options():
            raise DataError("Estimate", f"{name!r} is not available for this dataset "
                            f"(choose {', '.join(self.estimate_options())})")
        self.estimate_name = name
        if name == CAMERA:
            self.refine_with_camera()
        self._maybe_restitch(self.snapshot, force=True)
        self._notify({"estimate", "panorama", "status"})

    def refine_with_camera(self) -> None:
        """Start the camera-aided estimate (core.vision.refine_with_camera) in the background.

        Raises DataError without a camera."""
        ds = self.dataset
        if ds is None or self.estimates is None:
            raise DataError("Refine with camera", "no dataset loaded")
        self.estimates.refine_with_camera(ds.camera)

    def _on_background(self, name: str) -> None:
        topics = {"status"}
        if self.estimates is not None and self.estimates.get(name) is not None:
            topics |= {"estimate", "panorama"}
            self._maybe_restitch(self.snapshot)
        self._notify(topics)

    def frame_inspection(self) -> dict[str, Any] | None:
        """The camera frame at the current time, for the per-frame view.

        ``{"index", "count", "t" (s from start), "frame" (H, W, 3) uint8, "outline" (polylines
        of (col, row) on the full-resolution panorama, from core), "panorama_size" (W, H),
        "error_deg" (vs VICON, or None)}``; None without a camera.
        """
        cam = self.camera_frame_at()
        ds, st = self.dataset, self.stitcher
        if cam is None or ds is None or ds.camera is None:
            return None
        k, frame = cam
        out: dict[str, Any] = {"index": k, "count": len(ds.camera), "frame": frame,
                               "t": float(ds.camera.ts[k] - ds.t0), "outline": [],
                               "panorama_size": None, "error_deg": None}
        if st is not None:
            out["outline"] = st.frame_outline(k)
            out["panorama_size"] = st.panorama_size
        m = self.metrics()
        if ds.vicon is not None and m["estimate"] is not None:
            from core.evaluation import orientation_error_deg

            bg = self._selected_background()
            offset = bg.time_offset_s if bg is not None else 0.0
            err = orientation_error_deg(ds.ts, self.estimate, ds.vicon,
                                        np.array([ds.camera.ts[k] + offset]),
                                        yaw_offset_deg=m["estimate"].yaw_offset_deg)[0]
            out["error_deg"] = float(err) if np.isfinite(err) else None
        return out

    def _stitch_with_estimate(self) -> None:
        """Give the stitcher the shown estimate's frame rotations (restitches)."""
        st, ds = self.stitcher, self.dataset
        if st is None or ds is None:
            return
        bg = self._selected_background()
        if bg is not None and bg.frame_rotations is not None:
            st.set_rotations(bg.frame_rotations)
        else:
            st.set_orientation(ds.ts, self.estimate)
        self._stitched_source = self.estimate_source
        self._stitched_version = self.snapshot.version  # after: readers see the request pending

    # ------------------------------------------------------------------ optimizer
    def run_optimizer(self, iterations: int, learning_rate: float,
                      motion_weight: float = 1.0, gravity_weight: float = 1.0) -> None:
        """Run (or continue) PGD for ``iterations`` more iterations in the worker, at
        :attr:`pace` iterations per second."""
        if self.optimizer is None:
            raise DataError(None, "no dataset loaded")
        _check_learning_rate(learning_rate)
        if iterations < 1:
            raise DataError("Iterations", "must be at least 1")
        self.optimizer.run(iterations, learning_rate, motion_weight, gravity_weight)

    def set_learning_rate(self, learning_rate: float) -> None:
        """Change the step size; a running optimizer uses it from its next chunk."""
        _check_learning_rate(learning_rate)
        if self.optimizer is not None:
            self.optimizer.set_learning_rate(learning_rate)
        self._notify({"status"})

    def set_pace(self, iterations_per_second: float | None) -> None:
        """Optimizer speed in iterations per second (None: as fast as possible); acts at once,
        also on a running optimizer."""
        if iterations_per_second is not None and not (
                np.isfinite(iterations_per_second) and iterations_per_second > 0):
            raise DataError("Pace", f"{iterations_per_second} is not a positive number of "
                            "iterations per second")
        self.pace = None if iterations_per_second is None else float(iterations_per_second)
        if self.optimizer is not None:
            self.optimizer.set_pace(self.pace)
        self._notify({"status"})

    def pause_optimizer(self) -> None:
        if self.optimizer is not None:
            self.optimizer.pause()

    def reset_optimizer(self) -> None:
        if self.optimizer is not None:
            self.optimizer.reset()

    def _on_optimizer(self, snap: OptimizerSnapshot) -> None:
        topics: set[Topic] = {"cost", "status"}
        if snap.version != self._last_opt_version:
            self._last_opt_version = snap.version
            topics.add("estimate")
        self._maybe_restitch(snap)
        self._notify(topics)

    # ------------------------------------------------------------------ panorama
    def set_projection(self, name: str) -> None:
        if name not in PROJECTIONS:
            raise DataError("Projection", f"unknown projection {name!r}")
        self.projection = name
        if self.stitcher is not None:
            self.stitcher.set_projection(name)
        self._notify({"panorama"})

    def set_follow_timeline(self, follow: bool) -> None:
        self.follow_timeline = bool(follow)
        self._retarget_stitch()

    def stitch_all(self) -> None:
        """Stitch every camera frame with the current estimate (stops following the timeline)."""
        if self.stitcher is None:
            raise DataError(None, "this dataset has no camera")
        self.follow_timeline = False
        self._maybe_restitch(self.snapshot, force=True)
        self.stitcher.set_target_count(len(self.stitcher.camera))
        self._notify({"panorama", "status"})

    def _retarget_stitch(self) -> None:
        st, ds = self.stitcher, self.dataset
        if st is None or ds is None:
            return
        if self.follow_timeline:
            st.set_target_time(ds.t0 + self.time)

    def _maybe_restitch(self, snap: OptimizerSnapshot, force: bool = False) -> None:
        """Refill the panorama with a new estimate, at most when the optimizer is idle."""
        st, ds = self.stitcher, self.dataset
        if st is None or ds is None:
            return
        source = self.estimate_source
        if source != PGD:  # a background estimate: restitch only when the source changes
            if source != self._stitched_source:
                self._stitch_with_estimate()
            return
        if snap.version == self._stitched_version and source == self._stitched_source:
            return
        if not force and snap.status in ("running", "compiling"):
            return  # restitch once the run ends; chunks would restart it constantly
        self._stitch_with_estimate()

    def _on_stitch(self, progress: StitchProgress) -> None:
        self._notify({"panorama"})

    def panorama_png(self, wait: float = 30.0) -> bytes:
        """The full-resolution panorama as PNG bytes (RGBA; alpha = coverage)."""
        if self.stitcher is None:
            raise DataError(None, "this dataset has no camera: no panorama to export")
        self.stitcher.wait_idle(wait)
        img = self.stitcher.image()
        if img is None:
            raise DataError(None, "the panorama is empty: play the timeline or press "
                            "Stitch all frames first")
        import cv2  # PNG encoding only: not needed for the first page

        if img.ndim == 3 and img.shape[2] == 4:
            bgr = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGBA2BGRA)
        else:
            bgr = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".png", bgr)
        if not ok:
            raise DataError(None, "PNG encoding failed")
        return buf.tobytes()

    def export_filename(self) -> str:
        """Default export name: dataset, projection and a UTC timestamp (unique per second)."""
        ds = self.dataset
        base = "".join(c if c.isalnum() or c in "-_" else "_" for c in (ds.name if ds else "x"))
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        return f"panorama-{base}-{self.projection}-{stamp}.png"

    def export_panorama(self, filename: str | None = None) -> tuple[str, bytes, Path | None]:
        """Encode the panorama; with ``export_dir`` also write it there.

        Returns ``(filename, png bytes, written path or None)``. Writing goes through
        :func:`core.io.atomic_write_bytes` (temporary name, then rename) and refuses an
        existing file with :class:`core.errors.OutputExistsError`; a failed write leaves no
        partial file.
        """
        name = Path(filename or self.export_filename()).name
        data = self.panorama_png()
        path = None
        if self.export_dir is not None:
            from core.io import atomic_write_bytes

            path = self.export_dir / name
            try:
                atomic_write_bytes(path, data, force=False)
            except OSError as err:
                if isinstance(err, ImuPanoramaError):
                    raise
                raise DataError(path, f"could not write the PNG ({err.strerror or err})") from None
        return name, data, path

    # ------------------------------------------------------------------ shutdown
    def close(self, timeout: float = 5.0) -> None:
        """Stop the player and the workers and wait for their threads to end."""
        self.player.close()
        if self.estimates is not None:
            self.estimates.close()
        workers = [w for w in (self.optimizer, self.stitcher) if w is not None]
        for w in workers:
            w.close()
        self.player.join(timeout)
        for w in workers:
            w.join(timeout)


def _check_learning_rate(learning_rate: float) -> None:
    lo, hi = LEARNING_RATE_RANGE
    if not lo <= learning_rate <= hi:
        raise DataError("Learning rate", f"{learning_rate:g} is outside [{lo:g}, {hi:g}]")
