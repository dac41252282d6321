"""Runs the step-wise :class:`core.optimizer.PGDOptimizer` in a worker thread for the app.

The worker owns one optimizer per dataset. It calls ``run(n)`` repeatedly (``n <= chunk``
iterations, one fused call each) and publishes a snapshot: the trajectory, the cost history
(:class:`core.cost_history.CostRecord`, one per iteration; bounded and decimated by core
for long runs) and a status line. The GUI never touches
the optimizer directly except through ``set_learning_rate`` (thread-safe in core; it takes
effect at the next call, no recompilation).

Pace: with ``pace`` iterations per second the worker runs ``pace / 10`` iterations per call and
waits between calls (on its own condition variable, so Pause, Reset and a new pace act at once),
so a default run of 200 iterations at 20 it/s lasts 10 s and a learning-rate change lands inside
it. ``pace=None`` runs at full speed (``chunk`` iterations per call, no waiting).

A divergent run (non-finite trajectory or cost, or the optimizer's own ``diverged`` flag) pauses
the worker and keeps the last finite trajectory as the estimate.

JAX is imported (with :mod:`core.optimizer`) only when the first optimizer is built, in the
worker thread, so importing this module is cheap (:mod:`core.cost_history` has no JAX).
"""

from __future__ import annotations

import atexit
import collections
import dataclasses
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from core.cost_history import CostRecord
from core.data import ImuSamples

if TYPE_CHECKING:
    from core.optimizer import PGDOptimizer

#: Most iterations per fused call: learning-rate changes and Pause act at this granularity.
DEFAULT_CHUNK = 10

#: Default pace, iterations per second: the default run (200 iterations) lasts about 10 s, long
#: enough to steer the learning rate while it runs. ``None`` = as fast as possible.
DEFAULT_PACE = 20.0

#: Seconds of work per fused call when paced (pace 20 it/s -> 2 iterations every 0.1 s).
PACE_TICK = 0.1

#: Seconds between two published snapshots while running (the estimate is shown live, but
#: copying the trajectory and the cost history after every fast chunk would be wasted work).
PUBLISH_INTERVAL = 0.1

#: Seconds over which the status line's iterations per second are measured.
RATE_WINDOW = 1.0

#: What the worker is doing; ``message`` says more.
WorkerStatus = Literal["idle", "compiling", "running", "paused", "done", "converged",
                       "diverged", "error"]

_LIVE_WORKERS: weakref.WeakSet[OptimizerWorker] = weakref.WeakSet()
_AT_EXIT_REGISTERED = False


def _join_workers_at_exit() -> None:
    """Make sure no worker thread is inside a JAX compilation when Python finalises.

    A daemon thread that leaves XLA during interpreter finalisation aborts the whole process
    ("terminate called ... exception not rethrown", exit status 134), e.g. a dataset switch
    or a test that ends while the previous optimizer still compiles. Registered after JAX is
    imported, so it runs before JAX's own exit handlers (atexit is last-in, first-out).
    """
    global _AT_EXIT_REGISTERED
    if _AT_EXIT_REGISTERED:
        return
    _AT_EXIT_REGISTERED = True

    def join_all() -> None:
        for w in list(_LIVE_WORKERS):
            w.close()
            w.join(60.0)

    atexit.register(join_all)


@dataclass(frozen=True)
class OptimizerSnapshot:
    """What the views show of the optimizer (immutable; replaced after every published chunk).

    Attributes:
        trajectory: (N, 4) last finite estimate, wxyz body -> world (None before any run).
        history: the optimizer's cost records so far (iteration, total, per-term values,
            learning rate), increasing in iteration.
        iteration: iterations done.
        target: iterations requested by the last Run.
        status: what the worker is doing (:data:`WorkerStatus`).
        message: one line for the page.
        version: increases with every new trajectory.
        learning_rate_changes: ``(iteration, learning rate)`` of every change since the last
            reset; the new rate applies from the iteration after ``iteration``.
        iterations_per_second: measured over the last second while running, else None.
    """

    trajectory: np.ndarray | None = None
    history: tuple[CostRecord, ...] = ()
    iteration: int = 0
    target: int = 0
    status: WorkerStatus = "idle"
    message: str = "not compiled yet (compiles in the background; Run starts it at once)"
    version: int = 0
    learning_rate_changes: tuple[tuple[int, float], ...] = ()
    iterations_per_second: float | None = None


class OptimizerWorker:
    """Drives one optimizer in a daemon thread.

    Args:
        samples, q0: the dataset (calibrated samples, fixed first orientation wxyz).
        on_update: called (from the worker thread) after every published snapshot.
        chunk: most iterations per fused call (the compiled chunk length).
        learning_rate: initial PGD step size.
        pace: iterations per second, or None for full speed.
    """

    def __init__(
        self,
        samples: ImuSamples,
        q0: np.ndarray,
        on_update: Callable[[OptimizerSnapshot], None] | None = None,
        chunk: int = DEFAULT_CHUNK,
        learning_rate: float = 0.01,
        pace: float | None = None,
    ) -> None:
        self.samples = samples
        self.q0 = np.asarray(q0, dtype=np.float64)
        self.chunk = int(chunk)
        self._on_update = on_update
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._opt: PGDOptimizer | None = None
        self._learning_rate = float(learning_rate)
        self._motion_weight = 1.0
        self._gravity_weight = 1.0
        self._pace = _check_pace(pace)
        self._pace_ref: tuple[float, int] | None = None  # (monotonic s, iteration) to pace from
        self._recent: collections.deque[tuple[float, int]] = collections.deque()
        self._remaining = 0
        self._running = False
        self._closed = False
        self._warm = False
        self._in_call = False  # the worker thread is inside opt.run
        self._learning_rate_changes: list[tuple[int, float]] = []
        self._last_publish = 0.0
        self.snapshot = OptimizerSnapshot()
        self.compile_seconds: float | None = None
        self._thread = threading.Thread(target=self._loop, name="optimizer", daemon=True)
        self._thread.start()
        _LIVE_WORKERS.add(self)

    # ----------------------------------------------------------------- public (GUI thread)
    def warm_up(self) -> None:
        """Build and compile the optimizer in the worker thread (the page does not wait)."""
        with self._lock:
            self._warm = True
            self._wake.notify_all()

    def run(
        self,
        iterations: int,
        learning_rate: float | None = None,
        motion_weight: float | None = None,
        gravity_weight: float | None = None,
    ) -> None:
        """Run (or continue) ``iterations`` more iterations.

        Changing a term weight restarts from plain integration (the cost changed); the learning
        rate can change at any time.
        """
        with self._lock:
            new_motion = self._motion_weight if motion_weight is None else float(motion_weight)
            new_gravity = (self._gravity_weight if gravity_weight is None
                           else float(gravity_weight))
            if (new_motion, new_gravity) != (self._motion_weight, self._gravity_weight):
                self._motion_weight, self._gravity_weight = new_motion, new_gravity
                self._reset_locked()
            if learning_rate is not None:
                self.set_learning_rate(learning_rate)
            self._remaining = max(0, int(iterations))
            self._pace_ref = None
            self._recent.clear()
            opt = self._opt
            start = opt.iteration if opt is not None else 0
            self._publish_locked(target=start + self._remaining,
                                 status="running" if opt else "compiling",
                                 message="running" if opt else "compiling the optimizer",
                                 iterations_per_second=None)
            self._running = self._remaining > 0
            self._wake.notify_all()

    def pause(self) -> None:
        """Stop after the current call; ``run`` continues from there."""
        with self._lock:
            self._running = False
            if self._opt is not None:
                self._opt.stop()
            if self.snapshot.status in ("running", "compiling"):
                self._publish_locked(status="paused", iterations_per_second=None,
                                     message=f"paused at iteration {self.snapshot.iteration}")
            self._wake.notify_all()

    def reset(self) -> None:
        """Discard the optimization: back to plain integration, empty cost history."""
        with self._lock:
            self._running = False
            if self._opt is not None:
                self._opt.stop()
            self._reset_locked()
            self._publish_locked(trajectory=None, history=(), iteration=0, target=0,
                                 status="idle", message="reset to plain integration",
                                 version=self.snapshot.version + 1, iterations_per_second=None)
            self._wake.notify_all()

    def set_learning_rate(self, learning_rate: float) -> None:
        """New step size; the optimizer uses it from its next call (no recompilation).

        It is handed to the optimizer between two calls (at once when none is running), so the
        iteration recorded in :attr:`OptimizerSnapshot.learning_rate_changes` is exactly the
        last one made with the old rate.
        """
        learning_rate = float(learning_rate)
        with self._lock:
            if learning_rate == self._learning_rate:
                return
            self._learning_rate = learning_rate
            if not self._in_call:
                self._apply_learning_rate_locked()
            self._publish_locked()

    def set_pace(self, pace: float | None) -> None:
        """Iterations per second from now on (None: full speed)."""
        pace = _check_pace(pace)
        with self._lock:
            self._pace = pace
            self._pace_ref = None
            self._wake.notify_all()

    @property
    def learning_rate(self) -> float:
        """The step size of the next call."""
        return self._learning_rate

    @property
    def pace(self) -> float | None:
        """Iterations per second (None: full speed)."""
        return self._pace

    @property
    def busy(self) -> bool:
        """A run is in progress (not paused, done, diverged or reset)."""
        return self._running

    def close(self) -> None:
        """Stop the worker thread after its current call (see :meth:`join`)."""
        with self._lock:
            self._closed = True
            self._running = False
            if self._opt is not None:
                self._opt.stop()
            self._wake.notify_all()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    # ----------------------------------------------------------------- worker thread
    def _reset_locked(self) -> None:
        self._opt = None
        self._learning_rate_changes = []
        self._warm = True  # rebuild (and re-warm) in the background

    def _build(self) -> PGDOptimizer:
        from core.optimizer import PGDConfig, PGDOptimizer

        _join_workers_at_exit()
        # tol 0: the app decides when to stop (iterations, Pause).
        cfg = dataclasses.replace(PGDConfig(), learning_rate=self._learning_rate, tol=0.0,
                                  chunk=self.chunk, motion_weight=self._motion_weight,
                                  gravity_weight=self._gravity_weight)
        t = time.perf_counter()
        opt = PGDOptimizer(self.samples, self.q0, cfg)
        opt.compile()
        self.compile_seconds = time.perf_counter() - t
        return opt

    def _loop(self) -> None:
        while True:
            with self._lock:
                while not self._closed and not self._running and not (
                    self._warm and self._opt is None
                ):
                    self._wake.wait()
                if self._closed:
                    return
                need_build = self._opt is None
            if need_build:
                self._build_and_install()
                continue
            with self._lock:
                opt = self._opt
                if not self._running or opt is None:
                    continue
                delay = self._pace_delay_locked(opt.iteration)
                if delay > 0:
                    self._wake.wait(delay)  # Pause / Reset / a new pace wake it early
                    continue
                n = self.chunk if self._pace is None else max(
                    1, min(self.chunk, round(self._pace * PACE_TICK)))
                n = min(n, self._remaining)
                self._apply_learning_rate_locked()  # a change made during the last call
                self._in_call = True
            try:
                opt.run(n)
            except Exception as err:
                with self._lock:
                    self._in_call = False
                    self._running = False
                    self._publish_locked(status="error", message=f"optimizer: {err}")
                continue
            self._after_chunk(opt, n)

    def _build_and_install(self) -> None:
        try:
            opt = self._build()
        except Exception as err:  # report, keep the server alive
            with self._lock:
                self._running = False
                self._warm = False
                self._publish_locked(status="error", message=f"optimizer: {err}")
            return
        with self._lock:
            self._warm = False
            if self._opt is None:
                self._opt = opt
                opt.set_learning_rate(self._learning_rate)
                if self.snapshot.status == "compiling":
                    self._publish_locked(status="running", message="running")
                elif self.snapshot.status == "idle":
                    self._publish_locked(message="ready: press Run")

    def _apply_learning_rate_locked(self) -> None:
        """Give the optimizer the current rate (between calls) and record where it changed."""
        opt = self._opt
        if opt is None or opt.learning_rate == self._learning_rate:
            return  # an optimizer built later starts with the current rate
        opt.set_learning_rate(self._learning_rate)
        self._learning_rate_changes.append((opt.iteration, self._learning_rate))

    def _pace_delay_locked(self, iteration: int) -> float:
        """Seconds to wait before the next call so the run keeps to ``pace`` (0: go now)."""
        if self._pace is None:
            return 0.0
        now = time.monotonic()
        if self._pace_ref is None:
            self._pace_ref = (now, iteration)
        t_ref, it_ref = self._pace_ref
        delay = t_ref + (iteration - it_ref) / self._pace - now
        if delay < -0.5:  # fell behind (slow machine): pace from here, no catch-up burst
            self._pace_ref = (now, iteration)
            return 0.0
        return delay

    def _rate_locked(self, iteration: int) -> float | None:
        now = time.monotonic()
        self._recent.append((now, iteration))
        while len(self._recent) > 2 and now - self._recent[1][0] >= RATE_WINDOW:
            self._recent.popleft()
        (t0, i0), (t1, i1) = self._recent[0], self._recent[-1]
        return (i1 - i0) / (t1 - t0) if t1 - t0 > 0.05 else self.snapshot.iterations_per_second

    def _after_chunk(self, opt: PGDOptimizer, n: int) -> None:
        with self._lock:
            self._in_call = False
            if opt is not self._opt:
                return
            self._apply_learning_rate_locked()
            self._remaining = max(0, self._remaining - n)
            rate = self._rate_locked(opt.iteration)
            ending = (self._remaining == 0 or not self._running or opt.diverged
                      or opt.converged)
            now = time.monotonic()
            if not ending and now - self._last_publish < PUBLISH_INTERVAL:
                return  # fast chunks: publish ~10 times a second, not after every chunk
            self._last_publish = now
        try:
            traj, history = opt.snapshot()
            traj = np.asarray(traj, dtype=np.float64)
        except Exception:  # non-finite state: keep the last published estimate
            traj, history = None, opt.cost_history
        with self._lock:
            if opt is not self._opt:  # reset meanwhile
                return
            it = history[-1].iteration if history else 0
            last_total = history[-1].total if history else 0.0
            finite = traj is not None and bool(np.isfinite(traj).all())
            diverged = opt.diverged or not finite or not np.isfinite(last_total)
            if diverged:
                self._running = False
                why = opt.status if opt.diverged else (
                    f"diverged at iteration {it} (learning rate {self._learning_rate:g}): "
                    "the cost became NaN")
                changes: dict[str, Any] = {}
                if finite:  # core restored the last good iterate
                    changes = {"trajectory": traj, "version": self.snapshot.version + 1}
                self._publish_locked(
                    history=history, iteration=it, status="diverged",
                    iterations_per_second=None,
                    message=f"{why} The last good estimate is kept; lower the learning rate "
                            "and press Run, or Reset.", **changes,
                )
                return
            status: WorkerStatus
            if opt.converged:
                self._running = False
                status, msg = "converged", opt.status
            elif self._remaining == 0:
                self._running = False
                status, msg = "done", f"{it} iterations, cost {last_total:.6g}"
            elif self._running:
                per_s = f", {rate:.1f} it/s" if rate is not None else ""
                status, msg = "running", (f"iteration {it} / {self.snapshot.target}, cost "
                                          f"{last_total:.6g}{per_s}")
            else:
                status, msg = "paused", f"paused at iteration {it}"
            self._publish_locked(trajectory=traj, history=history, iteration=it,
                                 status=status, message=msg,
                                 version=self.snapshot.version + 1,
                                 iterations_per_second=rate if status == "running" else None)

    def _publish_locked(self, **changes: Any) -> None:
        self.snapshot = dataclasses.replace(
            self.snapshot, **changes,
            learning_rate_changes=tuple(self._learning_rate_changes))
        cb = self._on_update
        if cb is not None:
            cb(self.snapshot)


def _check_pace(pace: float | None) -> float | None:
    if pace is None:
        return None
    pace = float(pace)
    if not (np.isfinite(pace) and pace > 0):
        raise ValueError(f"pace must be a positive number of iterations per second, got {pace}")
    return pace
