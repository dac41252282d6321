"""The estimates shown beside the live PGD run, computed in background threads (no viser).

* ``"smoother"``: core's default estimator (:func:`core.estimators.estimate` with
  ``"smoother"``), started when a dataset loads (after the optimiser's JIT warm-up has had the
  CPU, at most a few seconds later).
* ``"smoother + camera"``: :func:`core.vision.camera_aided_estimate` (the composition the CLI
  uses too: :func:`core.vision.refine_with_camera` on the smoother's estimate, reused here) on
  the dataset's camera (issue 10), started by "Refine with camera" or by choosing it in the
  "Estimate" dropdown. Its frames are placed with its own time offset and camera-to-body
  rotation (:meth:`core.vision.CameraAidedEstimate.frame_orientations`). Offered only where the set
  has a camera and ``core.vision`` is part of the build.

The app only calls core and keeps the results; all estimation is in core.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.errors import DataError

#: Names in the "Estimate" dropdown, the plots' legend and the metrics table.
PGD = "PGD"
SMOOTHER = "smoother"
CAMERA = "smoother + camera"
BACKGROUND = (SMOOTHER, CAMERA)


@dataclass(frozen=True)
class Estimate:
    """One finished background estimate.

    Attributes:
        name: ``"smoother"`` or ``"smoother + camera"``.
        quat: (N, 4) wxyz body -> world at the dataset's IMU samples.
        time_offset_s: IMU clock minus camera clock used to place the frames (0 for IMU-only).
        frame_rotations: (K, 3, 3) camera -> world rotation per camera frame (the refined
            estimate's own, with its R_body_cam), or None: slerp ``quat`` at the frame times.
        info: one line for the page (time taken, acceptance reason).
        refinement: the :class:`core.vision.CameraRefinement`, for the camera-aided one.
        result: the core :class:`~core.estimate_types.EstimateResult` it came from.
    """

    name: str
    quat: np.ndarray
    time_offset_s: float = 0.0
    frame_rotations: np.ndarray | None = None
    info: str = ""
    refinement: Any = None
    result: Any = None


class BackgroundEstimates:
    """Computes and holds the background estimates of one dataset.

    Args:
        samples, q0: the dataset's calibrated samples and fixed first orientation.
        on_update: called with the estimate's name when its status or result changes (from
            the worker thread).
        wait_for: optional predicate; the smoother starts once it is true or after
            ``max_wait`` seconds (lets the JIT warm-up have the CPU first on 2 cores).
    """

    def __init__(self, samples: Any, q0: np.ndarray, on_update: Callable[[str], None],
                 wait_for: Callable[[], bool] | None = None, max_wait: float = 10.0) -> None:
        self.samples, self.q0 = samples, np.asarray(q0, dtype=np.float64)
        self._on_update = on_update
        self._wait_for, self._max_wait = wait_for, float(max_wait)
        self._lock = threading.Lock()
        self._results: dict[str, Estimate] = {}
        self.status: dict[str, str] = {SMOOTHER: "not started", CAMERA: "not started"}
        self._threads: dict[str, threading.Thread] = {}
        self._closed = False

    # ------------------------------------------------------------------ queries
    def get(self, name: str) -> Estimate | None:
        with self._lock:
            return self._results.get(name)

    def ready(self) -> dict[str, Estimate]:
        """Finished estimates in dropdown order."""
        with self._lock:
            return {n: self._results[n] for n in BACKGROUND if n in self._results}

    def running(self, name: str) -> bool:
        t = self._threads.get(name)
        return t is not None and t.is_alive()

    def wait(self, name: str, timeout: float = 60.0) -> Estimate | None:
        """Block until ``name`` finished (tests); returns it (None on failure / timeout)."""
        t = self._threads.get(name)
        if t is not None:
            t.join(timeout)
        return self.get(name)

    # ------------------------------------------------------------------ control
    def start_smoother(self) -> None:
        self._start(SMOOTHER, self._run_smoother)

    def refine_with_camera(self, camera: Any) -> None:
        """Start the camera-aided estimate (after the smoother). DataError if impossible."""
        if camera is None or len(camera) == 0:
            raise DataError("Refine with camera", "this dataset has no camera")
        if self.get(CAMERA) is not None:
            return
        self._start(CAMERA, lambda: self._run_camera(camera))

    def close(self) -> None:
        self._closed = True

    # ------------------------------------------------------------------ workers
    def _start(self, name: str, fn: Callable[[], Estimate]) -> None:
        with self._lock:
            if name in self._results or self.running(name):
                return
            self.status[name] = "computing ..."
            th = threading.Thread(target=self._work, args=(name, fn), name=f"estimate-{name}",
                                  daemon=True)
            self._threads[name] = th
        self._on_update(name)
        th.start()

    def _work(self, name: str, fn: Callable[[], Estimate]) -> None:
        _lower_thread_priority()
        try:
            est = fn()
        except Exception as err:  # report on the page; the app keeps running
            self.status[name] = f"failed: {err}"
            if not self._closed:
                self._on_update(name)
            return
        with self._lock:
            self._results[name] = est
            self.status[name] = est.info or "ready"
        if not self._closed:
            self._on_update(name)

    def _run_smoother(self) -> Estimate:
        end = time.monotonic() + self._max_wait
        while self._wait_for is not None and not self._wait_for() and time.monotonic() < end:
            if self._closed:
                raise DataError(SMOOTHER, "dataset closed")
            time.sleep(0.1)
        from core.estimators import estimate

        t = time.perf_counter()
        res = estimate(self.samples, SMOOTHER, q0=self.q0)
        return Estimate(SMOOTHER, np.asarray(res.quat, np.float64), result=res,
                        info=f"{res.iterations} Gauss-Newton iterations, "
                             f"{time.perf_counter() - t:.1f} s")

    def _run_camera(self, camera: Any) -> Estimate:
        if self.get(SMOOTHER) is None:
            self.start_smoother()
            base = self.wait(SMOOTHER, 300.0)
            if base is None:
                raise DataError(CAMERA, f"the smoother did not finish ({self.status[SMOOTHER]})")
        base = self.get(SMOOTHER)
        assert base is not None
        from core.vision import camera_aided_estimate

        def progress(stage: str, fraction: float) -> None:
            self.status[CAMERA] = f"{stage} {100 * fraction:.0f}%"
            if not self._closed:
                self._on_update(CAMERA)

        cae = camera_aided_estimate(self.samples, camera, q0=self.q0, imu_only=base.result,
                                    stage_progress=progress)
        ref = cae.refinement
        rots = np.asarray(cae.frame_orientations(camera.ts).R)
        reason = ref.reason
        if not reason.startswith(("accepted", "kept", "refinement skipped")):
            reason = f"{'accepted' if ref.accepted else 'kept IMU-only'}: {reason}"
        return Estimate(CAMERA, np.asarray(cae.result.quat, np.float64), result=cae.result,
                        time_offset_s=float(ref.time_offset_s), frame_rotations=rots,
                        info=f"{reason} (time offset "
                             f"{1e3 * ref.time_offset_s:.0f} ms, camera rotation "
                             f"{ref.camera_rotation_deg:.2f} deg, {ref.refine_seconds:.1f} s)",
                        refinement=ref)


def _lower_thread_priority(nice: int = 10) -> None:
    """Run this thread at a lower CPU priority (Linux threads are scheduled on their own): the
    live optimiser, the stitcher and the page come first on a 2-core machine."""
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):  # not Linux, or not permitted: run as is
        pass
