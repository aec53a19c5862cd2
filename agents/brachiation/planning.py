"""The brachiation planning recipe: initial guesses, iLQR, temporal optimisation, regridding.

Algorithm 1 of the paper on the problems of :mod:`agents.brachiation.problem`:

1. single phases by multi-start iLQR (:mod:`agents.control.multistart`): the initial commands
   of SPEC §9 (pumping square waves for the swing-up, a forward push for a brachiation), the
   mid-box sequence and seeded smooth random sequences; the best J is kept;
2. the multi-phase movement initialised with the single-phase optima concatenated (paper
   Sect. 4.2), and a *global search over the brachiation durations* (coordinate-wise over a
   grid from 0.5 to 2.6 s, each point warm-started from the movement's first solve with its
   commands time-resampled, screened and the best continued), because the β-gradient of
   step 3 is local; a point that beats the starting durations is planned too;
3. temporal optimisation of the phase durations (eq. 20,
   :func:`agents.control.temporal.optimise_durations`);
4. *regridding*: the optimised steps Δt_j = Δt⁰/β_j are generally not multiples of the
   controller's interval, and zero-order-hold resampling of a bang-bang plan shifts its
   switching instants by up to one interval (measured: a 4.6 cm miss after the 4.4-s
   swing-up). So the optimised durations are rounded to the controller's grid and iLQR
   polishes the plan there (warm-started from the better of the resampled commands and the
   optimum's feedback law run on the grid, :func:`regrid`); both J are reported.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from agents.brachiation.problem import (
    BrachiatorDynamics,
    GripperTargetCost,
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_problem,
    swing_up_controls,
)
from agents.control.checks import positive_int
from agents.control.durations import DurationSearch, search_durations
from agents.control.ilqr import ILQRResult, ILQRSettings, IterationRecord, rollout, solve
from agents.control.multistart import (
    BackgroundPool,
    MultiStartResult,
    MultiStartSettings,
    finish_multistart,
    mid_box_controls,
    random_controls,
    resolve_workers,
    screen_multistart,
    solve_multistart,
)
from agents.control.ocp import HybridProblem
from agents.control.temporal import TemporalResult, TemporalSettings, optimise_durations
from agents.control.types import Array
from brachiation_env.hybrid import DEFAULT_BARS, gripper_to_bar, task_phases
from brachiation_env.params import BrachiatorParams

__all__ = [
    "PlannerSettings",
    "Plan",
    "DurationSearch",
    "plan_phase",
    "plan_multi",
    "optimise_plan",
    "regrid",
    "final_distances",
    "phase_starts",
]

Callback = Callable[[IterationRecord], Any] | None


def _default_ilqr() -> ILQRSettings:
    # λ0 = 1e-3: Q_uu ~ Δt·R1 is tiny (u is a position command). The cap is a safety net:
    # the swing-up needs ~1000 iterations to reach its optimum from the pumping guesses.
    return ILQRSettings(max_iter=3000, lambda_init=1e-3, lambda_factor=1.2, warn=False)


def _default_inner() -> ILQRSettings:
    return ILQRSettings(max_iter=300, lambda_init=1e-3, lambda_factor=1.2, warn=False)


def _default_temporal() -> TemporalSettings:
    # First β step changes the largest β by 0.01: the 4-s pumping swing-up is so sensitive to
    # its step that 0.1 (the generic default) makes every warm-started trial diverge. A stop
    # below 0.1 % of decrease: each trial costs a 300-iteration inner solve, and the polish
    # after regridding moves J by more than that (with seed 0: 26.149 -> 25.841 for the
    # movement; after its second β step, 0.06 % down, all 7 trials of the third were
    # rejected). The 6 backtracks stay: with 2, the lone first brachiation of the comparison
    # stopped early (J 3.636 instead of 3.093 with a drawn seed, 3.104 instead of 3.075 with 0).
    return TemporalSettings(max_outer=10, initial_step=0.01, tol_rel=1e-3, warn=False)


#: (frequency [Hz], u2 [rad]) of the swing-up's square-wave pumping guesses, the planner's
#: and the learning recipe's.
SWING_UP_STARTS: tuple[tuple[float, float], ...] = (
    (0.60, math.pi / 4),
    (0.65, math.pi / 4),
    (0.70, 0.0),
    (0.60, 0.0),
)


@dataclass(frozen=True)
class PlannerSettings:
    """Knobs of the planning recipe (shipped values; see the README for how they were chosen).

    Attributes:
        ilqr: Settings of the full iLQR solves.
        inner: Settings of the warm-started solves inside temporal optimisation.
        temporal: Outer-loop settings of temporal optimisation.
        optimise_time: Run temporal optimisation (Algorithm 1, step 7).
        regrid_dt: Controller interval to regrid onto after temporal optimisation [s];
            ``None`` keeps the optimised steps.
        n_starts: Initial command sequences per single-phase problem (the family's own
            guesses first, then mid-box, then seeded random sequences).
        multistart: Screening budget and worker processes of the multi-start.
        seed: Seed of the random starts (the plan depends on it, not on the worker count).
        swing_up_starts: (frequency [Hz], u2 [rad]) of the square-wave pumping guesses.
        duration_search: Search the brachiation durations of the multi-phase movement.
        brachiation_durations: Grid of that search [s].
        search_iter: iLQR iteration cap of each grid point's solve.
        search_screen_iter: Screening budget of each grid point: the points of a coordinate
            are solved this long, and only the ``search_keep`` lowest go on to
            ``search_iter`` (successive halving, as the multi-start); ``None`` solves every
            point to ``search_iter``.
        search_keep: Grid points per coordinate continued after the screening.
    """

    ilqr: ILQRSettings = field(default_factory=_default_ilqr)
    inner: ILQRSettings = field(default_factory=_default_inner)
    temporal: TemporalSettings = field(default_factory=_default_temporal)
    optimise_time: bool = True
    regrid_dt: float | None = 0.01
    n_starts: int = 6
    multistart: MultiStartSettings = field(default_factory=MultiStartSettings)
    seed: int = 0
    swing_up_starts: tuple[tuple[float, float], ...] = SWING_UP_STARTS
    duration_search: bool = True
    brachiation_durations: tuple[float, ...] = (0.5, 0.7, 1.0, 1.4, 1.9, 2.6)
    search_iter: int = 600
    search_screen_iter: int | None = 100
    search_keep: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.n_starts, bool) or not isinstance(self.n_starts, int):
            raise TypeError(f"n_starts must be an int, got {self.n_starts!r}")
        if self.n_starts < 1:
            raise ValueError(f"n_starts must be >= 1, got {self.n_starts}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        if not self.brachiation_durations or any(
            not (math.isfinite(d) and d > 0) for d in self.brachiation_durations
        ):
            raise ValueError(
                f"brachiation_durations must be positive, got {self.brachiation_durations!r}"
            )
        positive_int("search_iter", self.search_iter)
        positive_int("search_keep", self.search_keep)
        positive_int("search_screen_iter", self.search_screen_iter, optional=True)
        if self.regrid_dt is not None and not (
            math.isfinite(self.regrid_dt) and self.regrid_dt > 0
        ):
            raise ValueError(f"regrid_dt must be positive or None, got {self.regrid_dt!r}")


@dataclass
class Plan:
    """A planned movement.

    Attributes:
        problem: The problem the final result solves (after regridding, if any).
        result: The final iLQR result (feedback law, costs).
        temporal: The temporal optimisation run, if any.
        continuous_result: The result before regridding (the temporal optimum), if regridded.
        multistart: The multi-start of a single-phase plan.
        search: The duration search of a multi-phase plan.
        single_results: For multi-phase plans, each phase planned on its own with the same
            recipe (multi-start, temporal optimisation as in the movement): the fair
            comparison of J.
        single_fixed_results: The same single phases at their fixed horizons (reference).
        starts_tried: Initial guesses tried (all phases).
        wall_time: Wall time of the planning [s].
    """

    problem: HybridProblem
    result: ILQRResult
    temporal: TemporalResult | None = None
    continuous_result: ILQRResult | None = None
    multistart: MultiStartResult | None = None
    search: DurationSearch | None = None
    single_results: list[ILQRResult] | None = None
    single_fixed_results: list[ILQRResult] | None = None
    starts_tried: int = 1
    wall_time: float = 0.0

    @property
    def distances(self) -> list[float]:
        """Planned final gripper-to-bar distance of each phase [m]."""
        return final_distances(self.problem, self.result)


def with_delay(plan: Plan, delay: int, settings: ILQRSettings | None = None) -> Plan:
    """``plan`` re-solved for a plant that applies each command ``delay`` control periods late.

    The problem lifted onto the state with the ``delay`` pending commands
    (:func:`agents.control.history.with_command_history`, the history mapped into each new
    subsystem's coordinates at a grasp, as the env maps its pending commands; the commands
    before the start hold the start state's servos), warm-started from the plan's commands
    given ``delay`` knots earlier within each phase, at the plan's durations. The result's law
    acts on ``(x, u_{k-d}, ..., u_{k-1})`` (the executor builds that state).
    """
    from agents.control.history import with_command_history

    from .problem import COMMAND_AT_GRASP, hold_command

    prob = plan.problem
    hold = hold_command(prob.x0, prob.u_min, prob.u_max)
    lifted = with_command_history(
        prob, np.tile(hold, (delay, 1)), delay=delay, command_map=COMMAND_AT_GRASP
    )
    warm = [
        np.concatenate([u[delay:], np.repeat(u[-1:], min(delay, len(u)), axis=0)])[: len(u)]
        for u in plan.result.u
    ]
    res = solve(lifted, warm, settings or PlannerSettings().ilqr)
    return dataclasses.replace(plan, problem=lifted, result=res)


def final_distances(problem: HybridProblem, result: ILQRResult) -> list[float]:
    """Gripper-to-bar distance at the end of each phase of a brachiation plan [m]."""
    out = []
    for j, ph in enumerate(problem.phases):
        # the brachiation problem's via and terminal costs and dynamics (problem.py)
        cost = problem.switches[j].via_cost if j < problem.n_phases - 1 else problem.terminal_cost
        interval = float(cast(GripperTargetCost, cost).y_target[0])
        robot = cast(BrachiatorDynamics, ph.dynamics).params.robot
        # the robot's state is the first 8 entries (a model may append a command history)
        out.append(float(gripper_to_bar(result.x[j][-1][:8], interval, robot)))
    return out


def regrid(
    problem: HybridProblem, result: ILQRResult, dt: float
) -> tuple[HybridProblem, list[Array]]:
    """Round each phase's duration to a multiple of ``dt`` and warm-start the new grid.

    Two warm starts are rolled out on the new grid and the one with the lower J is returned:

    * *zero-order hold*: ū resampled at the new knot centres (shifts a bang-bang plan's
      switching instants by up to one interval);
    * *closed loop*: the optimum's own feedback law (eq. 18) run on the new grid,
      ``u_k = clip(ū_k + L(t_k) (x_k − x̄(t_k)))`` with ū held as above, L of the old knot
      at or before t_k and x̄ interpolated linearly, which keeps the state on the path (measured on
      the 4.0-s swing-up: J 16.11 instead of 40.6 at the start of the polish, 225 iterations
      instead of 2602 to the same optimum); across a grasp, where the rounded phase ends
      off the optimum's switching instant, the hold can be the better one.

    Returns:
        The problem on the new grid and the warm-start commands for it.
    """
    phases, u_hold, x_bar, gains = [], [], [], []
    for j, ph in enumerate(problem.phases):
        n_new = max(1, int(round(ph.n_steps * ph.dt / dt)))
        t_mid = (np.arange(n_new) + 0.5) * dt
        idx = np.minimum((t_mid / ph.dt).astype(int), ph.n_steps - 1)
        phases.append(dataclasses.replace(ph, n_steps=n_new, dt=float(dt)))
        u_hold.append(result.u[j][idx])
        # the law at knot k (time t_k): the held ū, x̄(t_k) interpolated between the old
        # knots around t_k, and the gain L of the old knot at or before t_k
        s = np.arange(n_new + 1) * dt / ph.dt
        i = np.minimum(s.astype(int), ph.n_steps - 1)
        w = np.clip(s - i, 0.0, 1.0)[:, None]
        x_bar.append((1.0 - w) * result.x[j][i] + w * result.x[j][i + 1])
        gains.append(result.L[j][i[:-1]])
    grid = dataclasses.replace(problem, phases=tuple(phases))
    hold_cost = float(rollout(grid, u_hold).cost[0])
    law = rollout(grid, u_hold, x_nom=x_bar, L=np.concatenate(gains), alphas=[1.0]).trajectory(0)
    if law.cost < hold_cost:
        return grid, [np.ascontiguousarray(u) for u in law.u]
    return grid, u_hold


def optimise_plan(
    problem: HybridProblem, start, settings: PlannerSettings, callback: Callback = None
) -> Plan:
    """Solve from ``start``, then (optionally) temporal optimisation, regridding and polish.

    Algorithm 1's steps after the initial guess, on any problem (e.g. one whose phases plan
    on learned models); ``start`` is commands or an :class:`ILQRResult` (a converged result
    on ``problem``'s grid is not re-solved).
    """
    result = (
        start if _converged_on(start, problem) else solve(problem, start, settings.ilqr, callback)
    )
    if not settings.optimise_time:
        return Plan(problem, result)
    tres = optimise_durations(
        problem, result, settings.inner, settings.temporal, inner_callback=callback
    )
    if settings.regrid_dt is None:
        return Plan(tres.problem, tres.result, temporal=tres)
    grid_problem, u_grid = regrid(tres.problem, tres.result, settings.regrid_dt)
    polished = solve(grid_problem, u_grid, settings.ilqr, callback)
    return Plan(grid_problem, polished, temporal=tres, continuous_result=tres.result)


def _converged_on(start: object, problem: HybridProblem) -> bool:
    """A converged result on this problem's grid (e.g. a multi-start's best): no re-solve."""
    return (
        isinstance(start, ILQRResult)
        and start.success
        and tuple(start.problem.n_steps) == tuple(problem.n_steps)
    )


def _seeds(settings: PlannerSettings, key: int, n: int) -> list[np.random.SeedSequence]:
    return np.random.SeedSequence([settings.seed, key]).spawn(n)


def phase_starts(
    problem: HybridProblem, kind: str, settings: PlannerSettings, key: int = 0
) -> list[list[Array]]:
    """The ``settings.n_starts`` initial command sequences of a one-phase problem.

    The family's own guesses first (SPEC §9: the pumping square waves of
    :attr:`PlannerSettings.swing_up_starts` for a swing-up; a forward push for a brachiation),
    then the mid-box sequence, then smooth random sequences seeded by ``(seed, key)``.
    """
    if kind == "swing-up":
        own = [[swing_up_controls(problem.phases[0], f, u2)] for f, u2 in settings.swing_up_starts]
    else:
        own = [initial_controls(problem, [kind])]
    starts = own[: settings.n_starts]
    if len(starts) < settings.n_starts:
        starts.append(mid_box_controls(problem))
    n_rand = settings.n_starts - len(starts)
    starts += [
        random_controls(problem, np.random.default_rng(s)) for s in _seeds(settings, key, n_rand)
    ]
    return [[problem.clip(u) for u in st] for st in starts]


def plan_phase(
    params: BrachiatorParams,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: PlannerSettings | None = None,
    callback: Callback = None,
    problem: HybridProblem | None = None,
    on_solve: Callable[[], None] | None = None,
) -> Plan:
    """Plan one phase on its own: multi-start iLQR, then temporal optimisation (if enabled).

    Args:
        params: Subsystem-1 parameters of the planning model.
        phase: Task phase index (0 = swing-up).
        bars: Bar intervals [m].
        task: Horizons and weights.
        settings: Recipe settings.
        callback: Called with every iLQR iteration record of the in-process solves.
        problem: A prebuilt problem (e.g. with learned dynamics) instead of the analytic one.
        on_solve: Called after each multi-start solve (progress bars).
    """
    t0 = time.perf_counter()
    settings = settings or PlannerSettings()
    problem = problem or phase_problem(params, phase, bars, task)
    kind = task_phases(tuple(bars))[phase].kind
    starts = phase_starts(problem, kind, settings, key=phase)
    ms = solve_multistart(problem, starts, settings.ilqr, settings.multistart, on_solve)
    plan = optimise_plan(problem, ms.best, settings, callback)
    plan.multistart = ms
    plan.starts_tried = ms.n_starts
    plan.wall_time = time.perf_counter() - t0
    return plan


def _tick(on_solve: Callable[[], None] | None, n: int = 1) -> None:
    """Report ``n`` finished solves to the progress hook."""
    for _ in range(n if on_solve is not None else 0):
        on_solve()  # type: ignore[misc]


def _alone_job(job: tuple) -> tuple[MultiStartResult, Plan | None]:
    """Worker entry point: a lone phase's multi-start continuation, then its plan.

    The plan is temporal optimisation, regrid and polish (:func:`optimise_plan`) when
    ``optimise``; otherwise ``None``.
    """
    problem, firsts, settings, optimise = job
    ms = finish_multistart(
        [(problem, ())],
        [firsts],
        settings.ilqr,
        dataclasses.replace(settings.multistart, workers=1),
    )[0]
    return ms, (optimise_plan(problem, ms.best, settings, None) if optimise else None)


def _search_job(job: tuple) -> DurationSearch:
    """Worker entry point: the movement's duration search, its points solved in this worker."""
    start, grids, dt, cap, alone_u, settings = job
    return search_durations(
        start, grids, dt, cap, alone_u, 1,
        screen_iter=settings.search_screen_iter, keep=settings.search_keep,
    )  # fmt: skip


def _optimise_job(job: tuple) -> Plan:
    """Worker entry point: `optimise_plan` without a callback (module level, picklable)."""
    problem, start, settings = job
    return optimise_plan(problem, start, settings, None)


def plan_multi(
    params: BrachiatorParams,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: PlannerSettings | None = None,
    callback: Callback = None,
    compare_singles: bool = True,
    on_solve: Callable[[], None] | None = None,
) -> Plan:
    """The multi-phase movement (eq. 9), initialised as in the paper (Sect. 4.2).

    1. Each phase on its own (multi-start, :func:`phase_starts`) at the movement's horizons
       gives the initial commands, concatenated. The swing-up's single-phase problem is the
       movement's first phase, so its multi-start also serves the comparison below. The
       screening rounds of all multi-starts share one pool of workers.
    2. The movement is solved from them, then temporal optimisation, regridding and polish
       (:func:`optimise_plan`). The global duration search
       (:func:`agents.control.durations.search_durations`) starts from the same solution in a
       background worker; if one of its grid points beats the starting durations, the
       movement is also planned from that point and the lower J is kept.
    3. ``compare_singles``: every phase planned on its own as if it were the whole task (from
       rest, its own horizon, :attr:`TaskSettings.single_brachiation_steps`) with the same
       multi-start budget, at fixed horizons (:attr:`Plan.single_fixed_results`) and with
       temporal optimisation when the movement has it (:attr:`Plan.single_results`). These
       lone phases (the rest of their multi-starts, then their temporal optimisation) and the
       duration search run in background workers (all workers but one) while this process
       finishes the movement's own multi-starts and plans the movement. The plan does not
       depend on the number of workers.
    """
    t0 = time.perf_counter()
    settings = settings or PlannerSettings()
    task = task or TaskSettings()
    n_phases = len(tuple(bars))
    specs = task_phases(tuple(bars))
    problem = multi_phase_problem(params, bars, task)
    # 1. single-phase multi-starts: inside the movement (its horizons) and alone
    items, keys = [], []
    for j in range(n_phases):
        inside = phase_problem(params, j, bars, task, n_steps=problem.phases[j].n_steps)
        items.append((inside, phase_starts(inside, specs[j].kind, settings, key=j)))
        keys.append(("inside", j))
        alone = phase_problem(params, j, bars, task)
        if compare_singles and alone.phases[0].n_steps != inside.phases[0].n_steps:
            items.append((alone, phase_starts(alone, specs[j].kind, settings, key=j)))
            keys.append(("alone", j))
    n_tried = sum(len(st) for _, st in items)
    workers = resolve_workers(settings.multistart.workers)
    # the screening round of every multi-start in one batch of workers
    firsts = dict(
        zip(
            keys,
            screen_multistart(items, settings.ilqr, settings.multistart, on_solve),
            strict=True,
        )
    )
    problems = dict(zip(keys, (pr for pr, _ in items), strict=True))
    optimise_singles = compare_singles and settings.optimise_time
    search_on = settings.duration_search and n_phases > 1
    n_alone = sum(k[0] == "alone" for k in keys)
    n_background = n_alone + int(optimise_singles and ("alone", 0) not in keys) + int(search_on)
    with BackgroundPool(max(0, min(n_background, workers - 1))) as background:
        # 3 (in the background). each phase alone, for the comparison: the rest of its
        # multi-start, then temporal optimisation. Independent of the movement, so it runs in a
        # background worker while this process plans the movement (with one worker in all, it
        # runs here at the end)
        lone_jobs = {
            k[1]: background.submit(
                _alone_job, (problems[k], firsts[k], settings, optimise_singles)
            )
            for k in keys
            if k[0] == "alone"
        }
        inside_keys = [k for k in keys if k[0] == "inside"]
        rest = dataclasses.replace(
            settings.multistart, workers=max(1, workers - min(n_alone, workers - 1))
        )
        ms = dict(
            zip(
                inside_keys,
                finish_multistart(
                    [(problems[k], ()) for k in inside_keys],
                    [firsts[k] for k in inside_keys],
                    settings.ilqr,
                    rest,
                    on_solve,
                ),
                strict=True,
            )
        )
        # a phase whose lone problem is its movement problem (the swing-up) is its own single
        same = {
            j: background.submit(
                _optimise_job, (ms[("inside", j)].best.problem, ms[("inside", j)].best, settings)
            )
            for j in range(n_phases)
            if j not in lone_jobs and optimise_singles
        }
        # 2. the movement: from the concatenated optima, then temporal optimisation, regrid
        # and polish. The global duration search starts from the same solution, queued in
        # the background behind the single phases: it rarely wins, so it is kept off the
        # critical path.
        inits = [ms[("inside", j)].best.u[0] for j in range(n_phases)]
        base = solve(problem, inits, settings.ilqr, callback)
        search_pending = None
        if search_on:
            alone_u = {
                j: (lone_jobs[j].result()[0] if j in lone_jobs else ms[("inside", j)]).best.u[0]
                for j in range(1, n_phases)
            }
            grids = {j: settings.brachiation_durations for j in range(1, n_phases)}
            cap = dataclasses.replace(settings.ilqr, max_iter=settings.search_iter)
            search_pending = background.submit(
                _search_job, (base, grids, task.dt, cap, alone_u, settings)
            )
        if not base.success:  # converge before the β-gradient (it assumes an optimum)
            base = solve(problem, base, settings.ilqr, callback)
        plan = optimise_plan(base.problem, base, settings, callback)
        _tick(on_solve)
        search = None if search_pending is None else search_pending.result()
        if search is not None:
            _tick(on_solve, len(search.costs) - 1)
            if search.best != 0:  # a grid point beat the starting durations: plan from it too
                point = solve(search.result.problem, search.result, settings.ilqr, callback)
                alt = optimise_plan(point.problem, point, settings, callback)
                if alt.result.cost < plan.result.cost:
                    plan = alt
        lone = {j: p.result() for j, p in lone_jobs.items()}  # (multi-start, plan) per phase
        lone_plans = {j: lone_plan for j, (_, lone_plan) in lone.items()}
        lone_plans |= {j: p.result() for j, p in same.items()}
        _tick(on_solve, len(lone) + len(same))
    singles = [lone[j][0] if j in lone else ms[("inside", j)] for j in range(n_phases)]
    plan.search = search
    plan.starts_tried = n_tried
    if compare_singles:
        plan.single_fixed_results = [r.best for r in singles]
        plan.single_results = (
            [cast(Plan, lone_plans[j]).result for j in range(n_phases)]
            if optimise_singles
            else plan.single_fixed_results
        )
    plan.wall_time = time.perf_counter() - t0
    return plan
