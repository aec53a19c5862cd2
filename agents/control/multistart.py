"""Multi-start iLQR: solve one problem from several initial command sequences, keep the best.

iLQR converges to a local optimum of its initial guess; the brachiation problems have several
(README: two optima of the lone brachiation 15 % apart). :func:`solve_multistart` screens every
start with a short iteration budget, continues the most promising ``keep`` to convergence and
returns the best. Starts run in worker processes; the result depends only on the starts and the
settings, never on the number of workers (ties are broken by start index).

Generic start families are here (:func:`mid_box_controls`, :func:`random_controls`); robot
recipes add their own (e.g. pumping square waves for a swing-up).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from .ilqr import ILQRResult, ILQRSettings, solve
from .ocp import HybridProblem
from .types import Array

__all__ = [
    "MultiStartSettings",
    "stop_pool",
    "MultiStartResult",
    "mid_box_controls",
    "random_controls",
    "resolve_workers",
    "solve_many",
    "solve_multistart_batch",
    "screen_multistart",
    "finish_multistart",
    "kept_starts",
    "parallel_map",
    "BackgroundPool",
    "Pending",
    "solve_multistart",
]


@dataclass(frozen=True)
class MultiStartSettings:
    """Budget of a multi-start solve.

    Attributes:
        screen_iter: Iterations every start gets in the screening round.
        keep: Number of screened starts (lowest J) continued to convergence.
        keep_within: ... of which only those with a screened J at most ``keep_within`` times
            the best screened J (``None``: no such limit). With seed 0 the two best starts
            of each brachiation problem screen within 1.14× of each other; the swing-up's
            second-best pumping start screens at 4× the best (80.5 against 20.3) and its
            1549-iteration continuation ends at 80.4, far from the best's 16.01.
        workers: Worker processes; ``None`` = one per core (``os.cpu_count()``), ``1`` = in
            this process.
    """

    screen_iter: int = 300
    keep: int = 2
    keep_within: float | None = 2.0
    workers: int | None = None

    def __post_init__(self) -> None:
        for name in ("screen_iter", "keep"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if self.keep_within is not None and not (
            isinstance(self.keep_within, (int, float))
            and math.isfinite(self.keep_within)
            and self.keep_within >= 1.0
        ):
            raise ValueError(f"keep_within must be a number >= 1 or None, got {self.keep_within!r}")
        if self.workers is not None:
            resolve_workers(self.workers)


@dataclass(frozen=True)
class MultiStartResult:
    """Outcome of :func:`solve_multistart`.

    Attributes:
        best: The lowest-cost result (ties: the lowest start index).
        index: Index of the start that produced it.
        screened_costs: J of every start after screening ``[n_starts]`` (``inf`` if failed).
        final_costs: J after the continuation (``nan`` for starts not continued).
        results: Final result per continued start (``None`` for the others).
    """

    best: ILQRResult
    index: int
    screened_costs: Array
    final_costs: Array
    results: list[ILQRResult | None]

    @property
    def n_starts(self) -> int:
        """Number of starts tried."""
        return len(self.screened_costs)


def resolve_workers(workers: int | None) -> int:
    """``None`` → one per core; otherwise a positive int (``ValueError`` if not)."""
    if workers is None:
        return max(1, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int or None, got {workers!r}")
    return workers


def mid_box_controls(problem: HybridProblem) -> list[Array]:
    """Every command at the centre of the box, per phase."""
    lo, hi = cast(Array, problem.u_min), cast(Array, problem.u_max)  # set by __post_init__
    mid = 0.5 * (lo + hi)
    return [np.tile(mid, (n, 1)) for n in problem.n_steps]


def random_controls(
    problem: HybridProblem, rng: np.random.Generator | int | None, correlation_time: float = 0.2
) -> list[Array]:
    """A smooth random command sequence inside the box, per phase.

    Gaussian noise low-pass filtered with time constant ``correlation_time`` [s], scaled to
    0.7 of the box's half-width (standard deviation) around its centre, then clipped.
    """
    if not (math.isfinite(correlation_time) and correlation_time > 0):
        raise ValueError(f"correlation_time must be positive, got {correlation_time!r}")
    gen = np.random.default_rng(rng)
    lo, hi = cast(Array, problem.u_min), cast(Array, problem.u_max)  # set by __post_init__
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    out = []
    for ph in problem.phases:
        a = math.exp(-ph.dt / correlation_time)
        w = gen.standard_normal((ph.n_steps, problem.n_u))
        z = np.empty_like(w)
        z[0] = w[0]
        for k in range(1, ph.n_steps):
            z[k] = a * z[k - 1] + math.sqrt(1 - a * a) * w[k]
        out.append(problem.clip(mid + 0.7 * half * z))
    return out


def _solve_one(args: tuple) -> ILQRResult:
    problem, u0, settings = args
    return solve(problem, u0, settings)


def solve_many(
    jobs: Sequence[tuple[HybridProblem, object, ILQRSettings]],
    workers: int | None = None,
    on_done: Callable[[], None] | None = None,
) -> list[ILQRResult]:
    """``[solve(problem, u0, settings) for problem, u0, settings in jobs]`` in worker processes.

    The results are in job order and do not depend on ``workers``.
    """
    return parallel_map(_solve_one, jobs, workers, on_done)


def _mp_context() -> Any:
    """Fork where the platform has it (workers inherit the compiled kernels), else spawn."""
    return mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")


def kept_starts(
    results: Sequence[ILQRResult], keep: int, keep_within: float | None = None
) -> list[int]:
    """Indices of the ``keep`` lowest-J results, best first (ties: lowest index).

    With ``keep_within``: only the best and those within ``keep_within`` × its J.
    """
    costs = [r.cost if math.isfinite(r.cost) else math.inf for r in results]
    order = sorted(range(len(results)), key=lambda i: (costs[i], i))[:keep]
    if keep_within is not None and math.isfinite(costs[order[0]]):
        limit = keep_within * max(costs[order[0]], 0.0)
        order = [i for k, i in enumerate(order) if k == 0 or costs[i] <= limit]
    return order


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """End a process pool now: queued jobs cancelled, running workers terminated.

    What leaving a pool on an exception must do (Ctrl-C, SIGTERM): ``shutdown(wait=True)``
    would first finish every running job, and without ``cancel_futures`` every queued one,
    which near a hard problem is minutes of work nobody waits for.
    """
    procs = list((getattr(pool, "_processes", None) or {}).values())  # CPython keeps them here
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(1.0)


def _map(fn, jobs: list, workers: int, on_done: Callable[[], None] | None) -> list:
    if not jobs:
        return []
    if workers == 1 or len(jobs) == 1:
        out = []
        for job in jobs:
            out.append(fn(job))
            if on_done is not None:
                on_done()
        return out
    ex = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=_mp_context())
    try:
        futures = [ex.submit(fn, job) for job in jobs]
        for f in as_completed(futures):  # progress as jobs finish; results in job order below
            f.result()
            if on_done is not None:
                on_done()
    except BaseException:
        stop_pool(ex)
        raise
    ex.shutdown(wait=True)
    return [f.result() for f in futures]


def solve_multistart(
    problem: HybridProblem,
    starts: Sequence[Sequence[Array] | Array | ILQRResult],
    settings: ILQRSettings | None = None,
    multistart: MultiStartSettings | None = None,
    on_done: Callable[[], None] | None = None,
) -> MultiStartResult:
    """Solve ``problem`` from every start; continue the best ``keep``; return the best.

    Args:
        problem: The problem.
        starts: Initial commands (per phase or stacked) or warm-start results, one per start.
        settings: iLQR settings of the continuation (the screening uses the same settings
            with ``max_iter = screen_iter``).
        multistart: Budget and workers.
        on_done: Called once per finished solve (progress bars).

    Returns:
        A :class:`MultiStartResult`. Deterministic for given starts and settings: the worker
        count only changes the wall time.
    """
    return solve_multistart_batch([(problem, starts)], settings, multistart, on_done)[0]


def solve_multistart_batch(
    items: Sequence[tuple[HybridProblem, Sequence[Sequence[Array] | Array | ILQRResult]]],
    settings: ILQRSettings | None = None,
    multistart: MultiStartSettings | None = None,
    on_done: Callable[[], None] | None = None,
) -> list[MultiStartResult]:
    """:func:`solve_multistart` for several problems at once, sharing one pool of workers.

    All screening solves of all problems run as one batch, then all continuations, so the
    workers stay busy when the problems differ in size.
    """
    s = settings or ILQRSettings()
    ms = multistart or MultiStartSettings()
    firsts = screen_multistart(items, s, ms, on_done)
    return finish_multistart(items, firsts, s, ms, on_done)


def screen_multistart(
    items: Sequence[tuple[HybridProblem, Sequence[Sequence[Array] | Array | ILQRResult]]],
    settings: ILQRSettings | None = None,
    multistart: MultiStartSettings | None = None,
    on_done: Callable[[], None] | None = None,
) -> list[list[ILQRResult]]:
    """The screening round of :func:`solve_multistart_batch`.

    Every start of every problem for ``screen_iter`` iterations, all in one batch of workers.

    Returns:
        Per problem, its starts' screened results.
    """
    if any(len(starts) == 0 for _, starts in items):
        raise ValueError("starts must hold at least one initial guess for every problem")
    s = settings or ILQRSettings()
    ms = multistart or MultiStartSettings()
    screen = dataclasses.replace(s, max_iter=min(ms.screen_iter, s.max_iter), warn=False)
    jobs = [(pr, u0, screen) for pr, starts in items for u0 in starts]
    flat = solve_many(jobs, ms.workers, on_done)
    firsts, off = [], 0
    for _, starts in items:
        firsts.append(flat[off : off + len(starts)])
        off += len(starts)
    return firsts


def finish_multistart(
    items: Sequence[tuple[HybridProblem, Sequence[Any]]],
    firsts: Sequence[Sequence[ILQRResult]],
    settings: ILQRSettings | None = None,
    multistart: MultiStartSettings | None = None,
    on_done: Callable[[], None] | None = None,
) -> list[MultiStartResult]:
    """The continuation round of :func:`solve_multistart_batch`.

    From the screening results ``firsts`` of :func:`screen_multistart` (``items`` supplies the
    problems): the ``keep`` lowest screened starts (within ``keep_within``) go on to
    convergence; the best wins.
    """
    s = settings or ILQRSettings()
    ms = multistart or MultiStartSettings()
    orders, pending = [], []
    for b, first in enumerate(firsts):
        order = kept_starts(first, ms.keep, ms.keep_within)
        orders.append(order)
        pending += [(b, i) for i in order if first[i].status == 2]  # hit the screening cap
    cont = solve_many([(items[b][0], firsts[b][i], s) for b, i in pending], ms.workers, on_done)
    continued = dict(zip(pending, cont, strict=True))
    out = []
    for b, first in enumerate(firsts):
        results: list[ILQRResult | None] = [None] * len(first)
        final = np.full(len(first), np.nan)
        for i in orders[b]:
            results[i] = continued.get((b, i), first[i])
            final[i] = results[i].cost  # type: ignore[union-attr]
        best_i = min(orders[b], key=lambda i: (final[i], i))
        out.append(
            MultiStartResult(
                best=results[best_i],  # type: ignore[arg-type]
                index=int(best_i),
                screened_costs=np.array(
                    [r.cost if math.isfinite(r.cost) else math.inf for r in first]
                ),
                final_costs=final,
                results=results,
            )
        )
    return out


class Pending:
    """A job handed to a :class:`BackgroundPool`; :meth:`result` waits for it."""

    def __init__(self, fn: Callable[[Any], Any], job: Any, future: Any = None) -> None:
        self._fn, self._job, self._future = fn, job, future
        self._done, self._value = False, None

    def result(self) -> Any:
        """The job's return value (re-raises its exception).

        A job that has no worker, or has not started in one yet, runs here (the caller would
        only wait otherwise); the value is the same wherever it runs.
        """
        if not self._done:
            if self._future is not None and self._future.cancel():
                self._future = None
            self._value = self._fn(self._job) if self._future is None else self._future.result()
            self._done = True
        return self._value


class BackgroundPool:
    """Worker processes that run jobs while the caller goes on with other work.

    ``submit(fn, job)`` queues ``fn(job)`` (``fn`` module level, as for :func:`parallel_map`)
    and returns a :class:`Pending`; jobs start in submission order. A job whose result is
    asked for before a worker has taken it runs in this process instead (so the caller works
    rather than waits). With ``workers = 0`` nothing runs in the background (a one-core
    budget). Results never depend on where a job runs. Use it as a context manager: leaving it
    stops the workers and cancels jobs not yet started.
    """

    def __init__(self, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise ValueError(f"workers must be an int >= 0, got {workers!r}")
        self._pool: ProcessPoolExecutor | None = None
        if workers > 0:
            self._pool = ProcessPoolExecutor(workers, mp_context=_mp_context())

    def submit(self, fn: Callable[[Any], Any], job: Any) -> Pending:
        """Queue ``fn(job)``."""
        return Pending(fn, job, None if self._pool is None else self._pool.submit(fn, job))

    def __enter__(self) -> BackgroundPool:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if self._pool is not None:
            if exc_type is None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            else:  # an error or an interrupt: no running job is waited for
                stop_pool(self._pool)
            self._pool = None


def parallel_map(
    fn: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int | None = None,
    on_done: Callable[[], None] | None = None,
) -> list[Any]:
    """``[fn(job) for job in jobs]`` in worker processes (``fn`` must be a module-level function).

    Results are in job order, whatever the number of workers; ``on_done`` is called as each
    job finishes (progress bars).
    """
    return _map(fn, list(jobs), resolve_workers(workers), on_done)
