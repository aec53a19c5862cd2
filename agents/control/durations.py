"""Global search over phase durations: a grid, each point a warm-started iLQR solve.

Temporal optimisation by the β-gradient (eq. 20, :mod:`agents.control.temporal`) is local:
from a movement in one local optimum it moves the durations by hundredths of a second. This
outer search explores the durations globally, coordinate by coordinate: for each searched
phase ``j`` in turn, every grid duration of ``j`` (the other phases at the best durations so
far) is solved from a warm start — the best solution's commands with phase ``j``'s sequence
time-resampled onto the new knot count, or an alternative sequence for that phase (e.g. its
optimum when planned alone), whichever has the lower open-loop cost. The points of one
coordinate are independent and run in worker processes; the result does not depend on the
number of workers. The β descent then refines the best point.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .checks import positive_int
from .ilqr import ILQRResult, ILQRSettings, rollout
from .multistart import kept_starts, solve_many
from .ocp import HybridProblem
from .types import Array

__all__ = ["DurationSearch", "resample_controls", "with_durations", "search_durations"]


@dataclass(frozen=True)
class DurationSearch:
    """Outcome of :func:`search_durations`.

    Attributes:
        result: The best solution found (on its own problem, ``result.problem``).
        durations: Phase durations of every point solved ``[n_points, n_phases]`` [s]
            (the first row is the starting solution).
        costs: J of each point (``inf`` where the solve failed).
        best: Row of the best point.
    """

    result: ILQRResult
    durations: Array
    costs: Array
    best: int


def with_durations(problem: HybridProblem, durations: Sequence[float], dt: float) -> HybridProblem:
    """``problem`` with phase ``j`` lasting ``round(durations[j] / dt)`` knots of ``dt``."""
    if len(durations) != problem.n_phases:
        raise ValueError(f"need {problem.n_phases} durations, got {len(durations)}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    phases = tuple(
        dataclasses.replace(ph, n_steps=max(1, int(round(d / dt))), dt=float(dt))
        for ph, d in zip(problem.phases, durations, strict=True)
    )
    return dataclasses.replace(problem, phases=phases)


def resample_controls(u: Array, n_new: int) -> Array:
    """Time-scale a command sequence ``[N, n_u]`` onto ``n_new`` knots (hold at knot centres)."""
    n = u.shape[0]
    idx = np.minimum(((np.arange(n_new) + 0.5) * n / n_new).astype(int), n - 1)
    return np.ascontiguousarray(u[idx])


def search_durations(
    start: ILQRResult,
    grids: Mapping[int, Sequence[float]],
    dt: float,
    settings: ILQRSettings,
    alternatives: Mapping[int, Array] | None = None,
    workers: int | None = None,
    on_solve: Callable[[], None] | None = None,
    screen_iter: int | None = None,
    keep: int = 1,
) -> DurationSearch:
    """Coordinate-wise grid search over the durations of the phases in ``grids``.

    With ``screen_iter``, the points of a coordinate are ranked by successive halving, as the
    multi-start does (:func:`agents.control.multistart.solve_multistart`): every point is
    solved for ``screen_iter`` iterations, and only the ``keep`` lowest go on to the full
    ``settings.max_iter`` (warm-started from their screening). A point that is not continued
    keeps its screened J, an upper bound of what its solve would reach.

    Args:
        start: A solution of the problem at its current durations (``start.problem``), every
            phase on the grid's step ``dt`` (``ValueError`` otherwise): a point regrids only
            the phase searched and keeps the others' commands, and points are told apart by
            their knots, so a start on another step would be misread.
        grids: Phase index → candidate durations [s], searched in index order.
        dt: Step of every phase at the grid points [s].
        settings: iLQR settings of each point's solve (a moderate ``max_iter`` is enough:
            the search ranks points, the caller polishes the best).
        alternatives: Phase index → alternative command sequence for its warm start.
        workers: Worker processes (``None``: one per core).
        on_solve: Called after each solve (progress).
        screen_iter: Screening budget per point (``None``: every point gets ``max_iter``).
        keep: Points per coordinate continued after the screening (``>= 1``).

    Returns:
        A :class:`DurationSearch`.
    """
    positive_int("screen_iter", screen_iter, optional=True)
    positive_int("keep", keep)
    if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    off = [j for j, d in enumerate(start.problem.dts) if not math.isclose(d, dt, rel_tol=1e-12)]
    if off:
        raise ValueError(
            f"the start's phases {off} have steps {[float(start.problem.dts[j]) for j in off]} s, "
            f"not the grid's dt = {dt} s: regrid the start first (e.g. with_durations)"
        )
    alternatives = alternatives or {}
    best = start
    tried: dict[tuple[int, ...], float] = {tuple(start.problem.n_steps): float(start.cost)}
    for j in sorted(grids):
        if not 0 <= j < start.problem.n_phases:
            raise ValueError(f"phase {j} is not in the problem (0..{start.problem.n_phases - 1})")
        jobs, keys = [], []
        for d in grids[j]:
            durations = list(best.problem.durations)
            durations[j] = float(d)
            pr = with_durations(best.problem, durations, dt)
            key = tuple(pr.n_steps)
            if key in tried or key in keys:
                continue
            sources = [best.u[j]] + ([alternatives[j]] if j in alternatives else [])
            cands = [
                [
                    resample_controls(src, pr.n_steps[i]) if i == j else u
                    for i, u in enumerate(best.u)
                ]
                for src in sources
            ]
            costs = [float(rollout(pr, c).cost[0]) for c in cands]
            jobs.append((pr, cands[int(np.argmin(costs))], settings))
            keys.append(key)
        solved = _solve_points(jobs, workers, on_solve, screen_iter, keep)
        for key, res in zip(keys, solved, strict=True):
            c = float(res.cost) if math.isfinite(res.cost) else math.inf
            tried[key] = c
            if c < best.cost:
                best = res
    keys = list(tried)
    return DurationSearch(
        result=best,
        durations=np.array([[n * dt for n in k] for k in keys]),
        costs=np.array([tried[k] for k in keys]),
        best=keys.index(tuple(best.problem.n_steps)),
    )


def _solve_points(
    jobs: list[tuple[HybridProblem, list[Array], ILQRSettings]],
    workers: int | None,
    on_solve: Callable[[], None] | None,
    screen_iter: int | None,
    keep: int,
) -> list[ILQRResult]:
    """Solve a coordinate's points: all in full, or screened and the ``keep`` best continued."""
    if screen_iter is None or not jobs or screen_iter >= jobs[0][2].max_iter:
        return solve_many(jobs, workers, on_solve)
    full = jobs[0][2]
    screen = dataclasses.replace(full, max_iter=screen_iter)
    screened = solve_many([(pr, u, screen) for pr, u, _ in jobs], workers, on_solve)
    go_on = [i for i in kept_starts(screened, keep) if screened[i].status == 2]  # at the cap
    rest = dataclasses.replace(full, max_iter=full.max_iter - screen_iter)
    cont = solve_many([(jobs[i][0], screened[i], rest) for i in go_on], workers, on_solve)
    out = list(screened)
    for i, r in zip(go_on, cont, strict=True):
        out[i] = r
    return out
