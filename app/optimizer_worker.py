"""Runs the step-wise :class:`core.optimizer.PGDOptimizer` in a worker thread for the app.

The worker owns one optimizer per dataset. It calls ``run(chunk)`` repeatedly (``chunk``
iterations fused per call), and after each chunk publishes a snapshot: the trajectory, the cost
history and a status line. The GUI never touches the optimizer directly except through
``set_learning_rate`` (thread-safe in core; it takes effect at the next chunk, no recompilation).

A divergent run (non-finite trajectory or cost, or the optimizer's own ``diverged`` flag) pauses
the worker and keeps the last finite trajectory as the estimate.
"""

from __future__ import annotations

import atexit
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.data import ImuSamples

#: Iterations per ``run`` call: learning-rate changes and Pause act at this granularity.
DEFAULT_CHUNK = 10

#: Seconds between two published snapshots while running (the estimate is shown live, but
#: copying the trajectory and the cost history after every fast chunk would be wasted work).
PUBLISH_INTERVAL = 0.1

_LIVE_WORKERS: weakref.WeakSet[OptimizerWorker] = weakref.WeakSet()
_AT_EXIT_REGISTERED = False


def _join_workers_at_exit() -> None:
    """Make sure no worker thread is inside a JAX compilation when Python finalises.

    A daemon thread that leaves XLA during interpreter finalisation aborts the whole process
    ("terminate called ... exception not rethrown", exit status 134), e.g. a dataset switch
    or a test that ends while the previous optimiser still compiles. Registered after JAX is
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


def record_get(rec: Any, *names: str, default: Any = None) -> Any:
    """Field of a cost-history record, whether it is a dict or an object."""
    for n in names:
        if isinstance(rec, dict) and n in rec:
            return rec[n]
        if hasattr(rec, n):
            return getattr(rec, n)
    return default


def record_terms(rec: Any) -> dict[str, float]:
    """Per-term cost values of a record (``{"motion": .., "gravity": ..}``)."""
    terms = record_get(rec, "terms", "term_values", default=None)
    if isinstance(terms, dict):
        return {str(k): float(v) for k, v in terms.items()}
    out = {}
    for k in ("motion", "gravity"):
        v = record_get(rec, k, f"{k}_cost", default=None)
        if v is not None:
            out[k] = float(v)
    return out


@dataclass(frozen=True)
class OptimizerSnapshot:
    """What the views show of the optimiser (immutable; replaced after every chunk).

    Attributes:
        trajectory: (N, 4) last finite estimate, wxyz body -> world (None before any run).
        history: cost records so far (iteration, total, per-term values, learning rate).
        iteration: iterations done.
        target: iterations requested by the last Run.
        status: one of ``idle``, ``compiling``, ``running``, ``paused``, ``done``,
            ``converged``, ``diverged``, ``error``.
        message: one line for the page.
        version: increases with every new trajectory.
    """

    trajectory: np.ndarray | None = None
    history: tuple[Any, ...] = ()
    iteration: int = 0
    target: int = 0
    status: str = "idle"
    message: str = "not started"
    version: int = 0
    lr_changes: tuple[tuple[int, float], ...] = field(default=())


class OptimizerWorker:
    """Drives one optimizer in a daemon thread.

    Args:
        samples, q0: the dataset (calibrated samples, fixed first orientation).
        on_update: called (from the worker thread) after every published snapshot.
        chunk: iterations per ``run`` call.
    """

    def __init__(
        self,
        samples: ImuSamples,
        q0: np.ndarray,
        on_update: Callable[[OptimizerSnapshot], None] | None = None,
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        self.samples = samples
        self.q0 = np.asarray(q0, dtype=np.float64)
        self.chunk = int(chunk)
        self._on_update = on_update
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._opt: Any = None
        self._config: dict[str, float] = {"learning_rate": 0.01, "w_motion": 1.0, "w_gravity": 1.0}
        self._remaining = 0
        self._running = False
        self._closed = False
        self._lr_changes: list[tuple[int, float]] = []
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
        w_motion: float | None = None,
        w_gravity: float | None = None,
    ) -> None:
        """Run (or continue) ``iterations`` more iterations.

        Changing a term weight restarts from plain integration (the cost changed); the learning
        rate can change at any time.
        """
        with self._lock:
            new_w = {
                k: float(v)
                for k, v in (("w_motion", w_motion), ("w_gravity", w_gravity))
                if v is not None
            }
            if any(self._config[k] != v for k, v in new_w.items()):
                self._config.update(new_w)
                self._reset_locked()
            if learning_rate is not None:
                self.set_learning_rate(learning_rate)
            self._remaining = max(0, int(iterations))
            start = self._opt.iteration if self._opt is not None else 0
            self._publish_locked(target=start + self._remaining,
                                 status="running" if self._opt else "compiling",
                                 message="running" if self._opt else "compiling the optimiser")
            self._running = self._remaining > 0
            self._wake.notify_all()

    def pause(self) -> None:
        """Stop after the current chunk; ``run`` continues from there."""
        with self._lock:
            self._running = False
            if self._opt is not None and hasattr(self._opt, "stop"):
                self._opt.stop()
            if self.snapshot.status in ("running", "compiling"):
                self._publish_locked(status="paused", message=f"paused at iteration "
                                     f"{self.snapshot.iteration}")

    def reset(self) -> None:
        """Discard the optimisation: back to plain integration, empty cost history."""
        with self._lock:
            self._running = False
            if self._opt is not None and hasattr(self._opt, "stop"):
                self._opt.stop()
            self._reset_locked()
            self._publish_locked(trajectory=None, history=(), iteration=0, target=0,
                                 status="idle", message="reset to plain integration",
                                 version=self.snapshot.version + 1)

    def set_learning_rate(self, lr: float) -> None:
        """New step size; the optimizer uses it from its next chunk (no recompilation)."""
        lr = float(lr)
        with self._lock:
            if lr == self._config["learning_rate"]:
                return
            self._config["learning_rate"] = lr
            it = self._opt.iteration if self._opt is not None else self.snapshot.iteration
            self._lr_changes.append((it, lr))
            if self._opt is not None:
                self._opt.set_learning_rate(lr)
            self._publish_locked()

    @property
    def learning_rate(self) -> float:
        return self._config["learning_rate"]

    @property
    def busy(self) -> bool:
        return self._running

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._running = False
            if self._opt is not None and hasattr(self._opt, "stop"):
                self._opt.stop()
            self._wake.notify_all()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    # ----------------------------------------------------------------- worker thread
    _warm = False

    def _reset_locked(self) -> None:
        self._opt = None
        self._lr_changes = []
        self._warm = True  # rebuild (and re-warm) in the background

    def _build(self) -> Any:
        from core.optimizer import PGDConfig, PGDOptimizer

        _join_workers_at_exit()

        cfg = self._make_config(PGDConfig)
        t = time.perf_counter()
        opt = PGDOptimizer(self.samples, self.q0, cfg)
        for name in ("compile", "warm_up", "warmup"):
            fn = getattr(opt, name, None)
            if callable(fn):
                fn()
                break
        self.compile_seconds = time.perf_counter() - t
        return opt

    def _make_config(self, config_cls: Any) -> Any:
        import dataclasses
        import inspect

        try:
            names = {f.name for f in dataclasses.fields(config_cls)}
        except TypeError:
            names = set(inspect.signature(config_cls).parameters)
        aliases = {
            "learning_rate": ("learning_rate", "lr", "alpha"),
            "w_motion": ("w_motion", "motion_weight", "weight_motion"),
            "w_gravity": ("w_gravity", "gravity_weight", "weight_gravity"),
        }
        kwargs: dict[str, Any] = {}
        for key, options in aliases.items():
            for opt_name in options:
                if opt_name in names:
                    kwargs[opt_name] = self._config[key]
                    break
        if "tol" in names:
            kwargs["tol"] = 0.0  # the app decides when to stop
        if "chunk" in names:
            kwargs["chunk"] = self.chunk
        return config_cls(**kwargs)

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
                try:
                    opt = self._build()
                except Exception as err:  # report, keep the server alive
                    with self._lock:
                        self._running = False
                        self._warm = False
                        self._publish_locked(status="error", message=f"optimiser: {err}")
                    continue
                with self._lock:
                    self._warm = False
                    if self._opt is None:
                        self._opt = opt
                        self._opt.set_learning_rate(self._config["learning_rate"])
                        if self.snapshot.status == "compiling":
                            self._publish_locked(status="running", message="running")
                        elif self.snapshot.status == "idle":
                            self._publish_locked(message="ready: press Run")
                continue
            with self._lock:
                if not self._running or self._opt is None:
                    continue
                opt = self._opt
                n = min(self.chunk, self._remaining)
            try:
                opt.run(n)
            except Exception as err:
                with self._lock:
                    self._running = False
                    self._publish_locked(status="error", message=f"optimiser: {err}")
                continue
            self._after_chunk(opt, n)

    def _after_chunk(self, opt: Any, n: int) -> None:
        with self._lock:
            if opt is not self._opt:
                return
            self._remaining = max(0, self._remaining - n)
            ending = (self._remaining == 0 or not self._running or bool(opt.diverged)
                      or bool(getattr(opt, "converged", False)))
            now = time.monotonic()
            if not ending and now - self._last_publish < PUBLISH_INTERVAL:
                return  # fast chunks: publish ~10 times a second, not after every chunk
            self._last_publish = now
        try:
            traj, history = opt.snapshot()
            traj = np.asarray(traj, dtype=np.float64)
        except Exception:  # non-finite state: keep the last published estimate
            traj, history = None, tuple(opt.cost_history)
        with self._lock:
            if opt is not self._opt:  # reset meanwhile
                return
            it = int(record_get(history[-1], "iteration")) if history else 0
            last_total = float(record_get(history[-1], "total")) if history else 0.0
            finite = traj is not None and bool(np.isfinite(traj).all())
            diverged = bool(opt.diverged) or not finite or not np.isfinite(last_total)
            if diverged:
                self._running = False
                lr = self._config["learning_rate"]
                why = str(opt.status) if opt.diverged else (
                    f"diverged at iteration {it} (learning rate {lr:g}): the cost became NaN")
                changes: dict[str, Any] = {}
                if finite:  # core restored the last good iterate
                    changes = {"trajectory": traj, "version": self.snapshot.version + 1}
                self._publish_locked(
                    history=history, iteration=it, status="diverged",
                    message=f"{why} The last good estimate is kept; lower the learning rate "
                            "and press Run, or Reset.", **changes,
                )
                return
            if bool(getattr(opt, "converged", False)):
                self._running = False
                status, msg = "converged", str(opt.status)
            elif self._remaining == 0:
                self._running = False
                status, msg = "done", f"{it} iterations, cost {last_total:.6g}"
            elif self._running:
                status, msg = "running", (f"iteration {it} / {self.snapshot.target}, cost "
                                          f"{last_total:.6g}")
            else:
                status, msg = "paused", f"paused at iteration {it}"
            self._publish_locked(trajectory=traj, history=history, iteration=it,
                                 status=status, message=msg,
                                 version=self.snapshot.version + 1)

    def _publish_locked(self, **changes: Any) -> None:
        fields = {**self.snapshot.__dict__, **changes, "lr_changes": tuple(self._lr_changes)}
        self.snapshot = OptimizerSnapshot(**fields)
        cb = self._on_update
        if cb is not None:
            cb(self.snapshot)
