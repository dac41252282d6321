"""Step-wise projected gradient descent (PGD) on the seed cost.

``q <- normalise(q - learning_rate * grad c(q))`` for q_1..q_{N-1} (q_0 fixed), started from plain
gyro integration. Iterations are fused: one jitted call (``jax.lax.fori_loop``) runs up to
``chunk`` iterations; the learning rate, the number of iterations of the call and the term
weights are *traced* arguments, so changing them never recompiles. The compiled executable is
built once per optimizer (ahead of time: ``jit(...).lower(...).compile()``).

The object is driven step-wise (the app runs :meth:`PGDOptimizer.run` in a worker thread and
reads :attr:`PGDOptimizer.cost_history` / :attr:`PGDOptimizer.trajectory` from another; reads
are consistent snapshots taken under a lock). Cost records are per iteration: record ``k``
holds the cost of the estimate after ``k`` updates (record 0 = the initial estimate), so the
last record is always the cost of :attr:`PGDOptimizer.trajectory`. The history is bounded
(:class:`core.cost_history.CostHistory`, ``PGDConfig.history_limit`` records): the first half
verbatim, then evenly decimated, the latest always kept, so a run of 10^6 iterations stays flat
in memory.

Divergence: if a cost is NaN/inf or exceeds ``divergence_factor`` times the best cost seen, the
run stops, the best (finite) estimate so far is restored by re-running its chunk up to it (the
compiled chunk is deterministic) and :attr:`PGDOptimizer.status` says so.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from core import quaternion as quat
from core.cost import CostInputs, SeedCost, pack, prepare_inputs
from core.cost_history import DEFAULT_HISTORY_LIMIT, CostHistory, CostRecord
from core.data import ImuSamples
from core.errors import DataError, EstimationError
from core.integration import integrate


@dataclass(frozen=True)
class PGDConfig:
    """Parameters of projected gradient descent.

    Attributes:
        learning_rate: step size of ``q <- normalise(q - learning_rate * grad)`` (cost
            units per quaternion unit; default 0.02 — the seed cost converges for 0.01-0.03
            on the course sets; see docs/estimation.md). The one name for it in every layer
            (the CLI's ``--learning-rate``, short ``--lr``).
        iterations: iterations of :meth:`PGDOptimizer.run` without an argument (default 200).
        tol: stop when the relative cost decrease of one iteration, ``(c_{k-1} - c_k) /
            c_{k-1}``, is in ``[0, tol)``; 0 runs all iterations (default 0).
        chunk: iterations fused into one jitted call (default 10); stop, learning-rate
            changes and progress callbacks act between chunks.
        motion_weight: weight w_m of the motion term (default 1, the seed's).
        gravity_weight: weight w_g of the gravity term (default 1, the seed's).
        gradient: ``"analytic"`` (closed form, fast, default) or ``"autodiff"`` (JAX
            reverse mode, the reference).
        divergence_factor: a cost above this multiple of the best cost so far counts as
            divergence (default 2; at stable step sizes the seed cost decreases monotonically).
        dtype: device dtype, ``"float32"`` (default) or ``"float64"`` (needs
            ``jax_enable_x64``).
        block: time-block length (samples) of the analytic path: longer recordings are
            processed block by block inside each iteration (a ``lax.scan`` over windows);
            results are identical. Measured on a quiet machine at T = 500k, one pass
            (21 ms/iteration) beats blocks of 65536 (30 ms), so the default 2**22 only blocks
            recordings beyond ~4M samples, to bound the working set.
        history_limit: most cost records kept (default 4096, about 2 MB): iterations
            ``0 .. history_limit // 2 - 1`` verbatim, then every ``stride``-th with the
            stride doubling as the run grows, and always the latest
            (:class:`core.cost_history.CostHistory`).
    """

    learning_rate: float = 0.02
    iterations: int = 200
    tol: float = 0.0
    chunk: int = 10
    motion_weight: float = 1.0
    gravity_weight: float = 1.0
    gradient: Literal["analytic", "autodiff"] = "analytic"
    divergence_factor: float = 2.0
    dtype: str = "float32"
    block: int = 1 << 22
    history_limit: int = DEFAULT_HISTORY_LIMIT

    def __post_init__(self) -> None:
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.iterations < 0 or self.chunk < 1:
            raise ValueError(f"need iterations >= 0 and chunk >= 1, got {self.iterations}, "
                             f"{self.chunk}")
        if not (self.tol >= 0):
            raise ValueError(f"tol must be >= 0, got {self.tol}")
        if self.gradient not in ("analytic", "autodiff"):
            raise ValueError(f"gradient must be 'analytic' or 'autodiff', got {self.gradient!r}")
        if not self.divergence_factor > 1:
            raise ValueError(f"divergence_factor must be > 1, got {self.divergence_factor}")
        if self.block < 16:
            raise ValueError(f"block must be >= 16, got {self.block}")
        if self.history_limit < 4:
            raise ValueError(f"history_limit must be >= 4, got {self.history_limit}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")


ProgressCallback = Callable[[int, float], None]


class _TraceCounter:
    def __init__(self) -> None:
        self.count = 0


_CACHE_SIZE = 8
_cache: OrderedDict[tuple[Any, ...], tuple[Any, _TraceCounter]] = OrderedDict()
_cache_lock = threading.Lock()


def _chunk_function(cost: SeedCost, gradient: str, chunk: int, n: int, block: int, nb: int,
                    tracer: _TraceCounter) -> Callable[..., tuple[Any, Any]]:
    """``(Q, lr, n_iter, weights, inputs) -> (Q', costs (chunk+1, n_terms))``: ``n_iter <=
    chunk`` PGD updates of the padded state; ``costs[i]`` is the cost after ``i`` updates.

    ``nb > 1``: each iteration runs over ``nb`` time blocks of ``block`` nodes (``lax.scan``);
    every block reads the *old* state (a window with one neighbour column each side) and
    writes its nodes of the new one, so the update is the same as the unblocked one.
    """

    def update(Qw: Any, g: tuple[Any, ...], lr: Any, m: int) -> tuple[Any, ...]:
        # Component-wise (no stack/concatenate in a fusion: XLA would not vectorise it);
        # materialise the unnormalised update before normalising.
        un = jax.lax.optimization_barrier(tuple(Qw[k, 1 : m + 1] - lr * g[k] for k in range(4)))
        inv = jax.lax.rsqrt(un[0] * un[0] + un[1] * un[1] + un[2] * un[2] + un[3] * un[3])
        return tuple(u * inv for u in un)

    def run_chunk(Q: Any, lr: Any, n_iter: Any, weights: Any, inputs: CostInputs):
        tracer.count += 1  # Python side effect: runs only while tracing
        hist = jnp.zeros((chunk + 1, len(cost.terms)), dtype=Q.dtype)

        def body(i: Any, carry: tuple[Any, Any]) -> tuple[Any, Any]:
            Qc, h = carry
            if nb == 1:
                vals, g = cost.value_and_grad(Qc, inputs, weights, gradient=gradient)
                new = update(Qc, g, lr, n - 1)
                for k in range(4):  # rows written in place; q_0 (column 0) never is
                    Qc = Qc.at[k, 1:n].set(new[k])
                return Qc, h.at[i].set(vals)

            def one_block(c: tuple[Any, Any], b: Any) -> tuple[tuple[Any, Any], None]:
                Qn, acc_vals = c
                s = 1 + b * block
                win = CostInputs(
                    dq_pad=jax.lax.dynamic_slice(inputs.dq_pad, (0, s - 1), (4, block + 1)),
                    pair_mask=jax.lax.dynamic_slice(inputs.pair_mask, (s - 1,), (block + 1,)),
                    acc=jax.lax.dynamic_slice(inputs.acc, (0, s - 1), (3, block + 1)),
                    q0=inputs.q0)
                Qw = jax.lax.dynamic_slice(Qc, (0, s - 1), (4, block + 2))
                vals, g = cost.value_and_grad(Qw, win, weights, gradient="analytic")
                new = update(Qw, g, lr, block)
                for k in range(4):
                    Qn = jax.lax.dynamic_update_slice(Qn, new[k][None], (k, s))
                return (Qn, acc_vals + vals), None

            zero = jnp.zeros((len(cost.terms),), dtype=Qc.dtype)
            (Qn, vals), _ = jax.lax.scan(one_block, (Qc, zero), jnp.arange(nb))
            return Qn, h.at[i].set(vals)

        Q, hist = jax.lax.fori_loop(0, n_iter, body, (Q, hist))
        if gradient == "analytic":  # same value definitions as inside the loop
            final = cost.value_and_grad(Q, inputs, weights, gradient="analytic")[0]
        else:
            final = cost.term_values(Q, inputs, weights)
        return Q, hist.at[n_iter].set(final)

    return run_chunk


def _compiled_chunk(key: tuple[Any, ...], args: tuple[Any, ...], cost: SeedCost
                    ) -> tuple[Any, _TraceCounter]:
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    n, chunk, gradient, _, block, nb = key[:6]
    tracer = _TraceCounter()
    fn = _chunk_function(cost, gradient, chunk, n, block, nb, tracer)
    compiled = jax.jit(fn).lower(*args).compile()
    with _cache_lock:
        _cache[key] = (compiled, tracer)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return compiled, tracer


class PGDOptimizer:
    """Projected gradient descent on the seed cost, driven step by step.

    Args:
        samples: calibrated IMU samples (ts s, gyro rad/s body, acc g body), N >= 2.
        q0: (4,) fixed initial orientation, wxyz body -> world.
        config: :class:`PGDConfig` (defaults if None).
        init: (N, 4) initial trajectory (default: plain integration from ``q0``); its first
            row is replaced by ``q0``; rows are normalised.
        cost: the cost (default: the seed cost with ``config``'s weights). Weights of terms
            named ``motion``/``gravity`` are taken from ``config``.
        progress: optional ``callback(iteration, total_cost)`` called after every chunk.

    Attributes:
        compile_seconds: time spent tracing + compiling (once).
        optimize_seconds: time spent in the iterations (compiled calls), accumulated.
        trace_count: how many times the chunk function was traced (see the property).
    """

    def __init__(
        self,
        samples: ImuSamples,
        q0: Any,
        config: PGDConfig | None = None,
        init: np.ndarray | None = None,
        cost: SeedCost | None = None,
        progress: ProgressCallback | None = None,
    ) -> None:
        self.config = config or PGDConfig()
        self.samples = samples
        self.progress = progress
        dtype = jnp.float64 if self.config.dtype == "float64" else jnp.float32
        if dtype == jnp.float64 and not jax.config.read("jax_enable_x64"):
            raise ValueError("dtype float64 needs jax_enable_x64")
        self._dtype = dtype
        self.inputs: CostInputs = prepare_inputs(samples, q0, dtype=dtype)
        q0n = np.asarray(q0, dtype=np.float64).reshape(4)
        q0n = q0n / np.linalg.norm(q0n)
        if init is None:
            init = integrate(samples, q0n)
        init = np.array(init, dtype=np.float64)
        if init.shape != (len(samples), 4) or not np.all(np.isfinite(init)):
            raise DataError(samples.source, f"init trajectory must be finite ({len(samples)}, 4), "
                                            f"got shape {init.shape}")
        init[0] = q0n
        init = quat.normalize(init)
        self.cost = cost or SeedCost.with_weights(self.config.motion_weight,
                                                  self.config.gravity_weight)
        w = self.cost.default_weights()
        for i, name in enumerate(self.cost.names):
            if name == "motion":
                w[i] = self.config.motion_weight
            elif name == "gravity":
                w[i] = self.config.gravity_weight
        self._weights = jnp.asarray(w, dtype=dtype)

        self._n = len(samples)
        state = pack(init)  # (4, N+1)
        self._nb = 1
        blockable = (self.config.gradient == "analytic"
                     and all(t.value_and_grad is not None for t in self.cost.terms))
        if blockable and self._n - 1 > self.config.block:
            # pad to 1 + nb*block samples: identity nodes, identity increments, masked pairs,
            # acc = +e_z (zero cost, zero gradient: they never move)
            self._nb = -(-(self._n - 1) // self.config.block)
            extra = 1 + self._nb * self.config.block - self._n
            inp = self.inputs
            ident = jnp.zeros((4, extra), dtype).at[0].set(1.0)
            up = jnp.zeros((3, extra), dtype).at[2].set(1.0)
            self.inputs = CostInputs(
                dq_pad=jnp.concatenate([inp.dq_pad, ident], axis=1),
                pair_mask=jnp.concatenate([inp.pair_mask, jnp.zeros((extra,), dtype)]),
                acc=jnp.concatenate([inp.acc, up], axis=1), q0=inp.q0)
            state = np.concatenate([state, np.asarray(ident, np.float64)], axis=1)

        self._lock = threading.Lock()  # guards state, records, flags (short sections)
        self._step_lock = threading.Lock()  # serialises stepping (one chunk at a time)
        self._stop = threading.Event()
        self._state = jnp.asarray(state, dtype=dtype)  # padded (4, N+1 [+ block padding])
        self._history = CostHistory(self.config.history_limit)
        self._best_record: CostRecord | None = None  # record of the best iterate so far
        self._lr = float(self.config.learning_rate)
        self._best = math.inf  # lowest total cost so far, its iteration, and the chunk start
        self._best_iter = 0  # (state, iteration, learning rate) it is reproduced from
        self._best_anchor: tuple[Any, int, float] = (self._state, 0, self._lr)
        self._compiled: Any = None
        self._tracer: _TraceCounter | None = None
        self.compile_seconds = 0.0
        self.optimize_seconds = 0.0
        self.converged = False
        self.diverged = False
        self.status = "not started"

    # ---------------------------------------------------------------------------------------
    # compiled chunk

    def compile(self) -> None:
        """Trace and compile the fused chunk (idempotent); records the initial cost.

        Executables are cached per (N, chunk, gradient, dtype, cost) in this process, so a new
        optimizer for another recording of the same length (or after a reset) starts at once.
        """
        with self._step_lock:
            if self._compiled is not None:
                return
            t0 = time.perf_counter()
            args = (self._state, jnp.asarray(self._lr, self._dtype), jnp.asarray(0, jnp.int32),
                    self._weights, self.inputs)
            # weights are traced arguments: the executable depends on the terms, not on them
            terms = tuple((t.name, t.residual, t.value_and_grad) for t in self.cost.terms)
            key = (self.inputs.n, self.config.chunk, self.config.gradient, self.config.dtype,
                   self.config.block, self._nb, terms)
            self._compiled, self._tracer = _compiled_chunk(key, args, self.cost)
            self.compile_seconds = time.perf_counter() - t0
            _, hist = self._compiled(*args)
            vals = np.asarray(hist[0], dtype=np.float64)
            first = self._record(0, vals, self._lr)
            with self._lock:
                self._history.append(first)
                self._best, self._best_record = first.total, first
                self._best_iter, self._best_anchor = 0, (self._state, 0, self._lr)
                self.status = "ready"

    @property
    def trace_count(self) -> int:
        """Times the chunk function of this optimizer's shape/config was traced in this process
        (1 once compiled; changing the learning rate, weights or iteration count must not
        increase it)."""
        return self._tracer.count if self._tracer is not None else 0

    def _record(self, iteration: int, vals: Any, lr: float) -> CostRecord:
        terms = MappingProxyType({name: float(v) for name, v in zip(self.cost.names, vals,
                                                                    strict=True)})
        return CostRecord(iteration, float(sum(terms.values())), terms, lr)

    def _chunk_records(self, start: int, hist: np.ndarray, stop: int, lr: float
                       ) -> list[CostRecord]:
        """Records of iterations ``start+1 .. start+stop`` (rows 1..stop of ``hist``) that the
        history keeps, and always the last one: the others are never built."""
        keeps = self._history.keeps
        wanted = [i for i in range(1, stop) if keeps(start + i)] + ([stop] if stop > 0 else [])
        rows = hist[wanted].tolist()
        return [self._record(start + i, row, lr) for i, row in zip(wanted, rows, strict=True)]

    def _call(self, Q: Any, lr: float, n_iter: int) -> tuple[Any, np.ndarray]:
        t0 = time.perf_counter()
        Qn, hist = self._compiled(Q, jnp.asarray(lr, self._dtype), jnp.asarray(n_iter, jnp.int32),
                                  self._weights, self.inputs)
        hist = np.asarray(hist, dtype=np.float64)  # blocks until done
        self.optimize_seconds += time.perf_counter() - t0
        return Qn, hist

    # ---------------------------------------------------------------------------------------
    # stepping

    def step_chunk(self, n: int | None = None) -> int:
        """Run one fused call of ``min(n, chunk)`` iterations; returns the number run.

        Updates the cost history, the convergence / divergence flags and the status. On
        divergence the best estimate so far is restored and the records after it dropped (so
        the last record is always the current estimate's cost). Returns 0 (and changes
        nothing) if ``n == 0``.
        """
        self.compile()
        k = self.config.chunk if n is None else max(0, min(int(n), self.config.chunk))
        if k == 0:
            return 0
        with self._step_lock:
            return self._step_chunk(k)

    def _step_chunk(self, k: int) -> int:
        with self._lock:
            last = self._history.latest
            assert last is not None  # compile() recorded iteration 0
            Q0, lr, start, prev_total = self._state, self._lr, last.iteration, last.total
        Qn, hist = self._call(Q0, lr, k)
        totals = hist[1 : k + 1].sum(axis=1)
        best = np.minimum.accumulate(np.concatenate([[self._best], totals]))[:-1]
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(totals) | (totals > self.config.divergence_factor * best)
        msg = None
        if np.any(bad):
            # Restore the best estimate seen so far (re-run its chunk up to it: deterministic).
            j = int(np.argmax(bad))
            value = totals[j]
            good = totals[:j]
            if good.size and np.min(good) <= self._best:
                b = start + 1 + int(np.argmin(good))
                anchor = (Q0, start, lr)
            else:
                b, anchor = self._best_iter, self._best_anchor
            Qa, ia, lra = anchor
            Qn = self._call(Qa, lra, b - ia)[0] if b > ia else Qa
            kept = self._chunk_records(start, hist, b - start, lr) if b > start else []
            msg = (f"diverged at iteration {start + j + 1}: cost {value:.6g} > "
                   f"{self.config.divergence_factor:g} x best {best[j]:.6g} at learning rate "
                   f"{lr:g}; restored the best estimate (iteration {b}). Lower the learning "
                   f"rate.")
            with self._lock:
                self._state = Qn
                self._history.truncate(b)
                for r in kept:
                    self._history.append(r)
                latest = self._history.latest
                if (latest is None or latest.iteration < b) and self._best_record is not None:
                    self._history.append(self._best_record)  # its record was decimated away
                self.diverged, self.converged, self.status = True, False, msg
                latest = self._history.latest
        else:
            converged = False
            if self.config.tol > 0:
                last_total = prev_total
                for value in totals.tolist():
                    dec = (last_total - value) / last_total if last_total > 0 else 0.0
                    if 0 <= dec < self.config.tol:
                        converged = True
                        break
                    last_total = value
            new = self._chunk_records(start, hist, k, lr)
            i_best = int(np.argmin(totals))
            if totals[i_best] < self._best:
                self._best, self._best_iter = float(totals[i_best]), start + 1 + i_best
                self._best_anchor = (Q0, start, lr)
                self._best_record = self._record(self._best_iter, hist[1 + i_best].tolist(), lr)
            with self._lock:
                self._state = Qn
                for r in new:
                    self._history.append(r)
                self.diverged = False
                self.converged = converged
                latest = self._history.latest
                if converged:
                    self.status = (f"converged at iteration {latest.iteration} (relative "
                                   f"decrease < {self.config.tol:g})")
                else:
                    self.status = f"iteration {latest.iteration}, cost {latest.total:.6g}"
        if self.progress is not None:
            self.progress(latest.iteration, latest.total)
        return k

    def run(self, n: int | None = None) -> None:
        """Run ``n`` iterations (default ``config.iterations``) in fused chunks.

        Returns early after a chunk when :meth:`stop` was called, on convergence (``tol``) or
        on divergence (see :attr:`status`). May be called again to continue.
        """
        remaining = self.config.iterations if n is None else int(n)
        self._stop.clear()
        self.compile()
        with self._lock:
            self.converged = False
            self.diverged = False
        while remaining > 0 and not self._stop.is_set():
            done = self.step_chunk(min(remaining, self.config.chunk))
            remaining -= done
            if self.diverged or self.converged:
                break
        if self._stop.is_set() and not (self.diverged or self.converged):
            with self._lock:
                self.status = f"stopped at iteration {self._iteration_locked()}"

    def stop(self) -> None:
        """Ask a running :meth:`run` (in another thread) to return after its current chunk."""
        self._stop.set()

    def set_learning_rate(self, learning_rate: float) -> None:
        """Change the step size; takes effect at the next chunk, without recompiling."""
        learning_rate = float(learning_rate)
        if not (math.isfinite(learning_rate) and learning_rate > 0):
            raise ValueError(f"learning rate must be > 0, got {learning_rate}")
        with self._lock:
            self._lr = learning_rate

    # ---------------------------------------------------------------------------------------
    # reading (thread-safe snapshots)

    @property
    def learning_rate(self) -> float:
        """The step size used by the next chunk."""
        with self._lock:
            return self._lr

    @property
    def iteration(self) -> int:
        """Number of updates applied to the current estimate."""
        with self._lock:
            return self._iteration_locked()

    def _iteration_locked(self) -> int:
        latest = self._history.latest
        return latest.iteration if latest is not None else 0

    @property
    def cost_history(self) -> tuple[CostRecord, ...]:
        """Immutable snapshot of the kept cost records (empty before :meth:`compile`).

        Strictly increasing in ``iteration``; the first is iteration 0 (the initial estimate),
        the last is the current estimate's. At most ``config.history_limit`` records: the
        first ``history_limit // 2`` iterations all, later ones decimated evenly (read each
        record's ``iteration``; do not assume ``records[i].iteration == i``).
        """
        with self._lock:
            return self._history.records()

    @property
    def trajectory(self) -> np.ndarray:
        """(N, 4) float64 unit quaternions, wxyz body -> world, of the current estimate (q_0
        first)."""
        with self._lock:
            Q = self._state
        return self._to_numpy(Q)

    def snapshot(self) -> tuple[np.ndarray, tuple[CostRecord, ...]]:
        """Consistent (trajectory, cost_history) pair: the last record is the trajectory's cost."""
        with self._lock:
            Q, records = self._state, self._history.records()
        return self._to_numpy(Q), records

    def _to_numpy(self, Q: Any) -> np.ndarray:
        # Not renormalised: every update normalises (float32: |q| = 1 to ~1e-7).
        q = np.ascontiguousarray(np.asarray(Q)[:, : self._n].T, dtype=np.float64)
        if not np.all(np.isfinite(q)):
            raise EstimationError("PGD estimate is not finite")
        return q
