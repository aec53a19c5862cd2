"""The brachiation planning recipe: initial guesses, iLQR, temporal optimisation, regridding.

Algorithm 1 of the paper on the problems of :mod:`agents.brachiation.problem`:

1. single phases from the initial commands of SPEC §9 — the swing-up, whose cost landscape
   has many local minima, from a few pumping patterns (multi-start, best J kept);
2. the multi-phase movement initialised with the single-phase optima concatenated (paper
   Sect. 4.2);
3. temporal optimisation of the phase durations (eq. 20, :func:`agents.control.temporal.optimise_durations`);
4. *regridding*: the optimised steps Δt_j = Δt⁰/β_j are generally not multiples of the
   controller's interval, and zero-order-hold resampling of a bang-bang plan shifts its
   switching instants by up to one interval (measured: a 4.6 cm miss after the 4.4-s
   swing-up). So the optimised durations are rounded to the controller's grid and iLQR
   polishes the plan there (warm-started from the resampled commands); both J are reported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.brachiation.problem import (
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_problem,
    swing_up_controls,
)
from agents.control.ilqr import ILQRResult, ILQRSettings, IterationRecord, solve
from agents.control.ocp import HybridProblem
from agents.control.temporal import TemporalResult, TemporalSettings, optimise_durations
from agents.control.types import Array
from brachiation_env.hybrid import DEFAULT_BARS, gripper_to_bar, task_phases
from brachiation_env.params import BrachiatorParams

__all__ = ["PlannerSettings", "Plan", "plan_phase", "plan_multi", "regrid", "final_distances"]

Callback = Callable[[IterationRecord], Any] | None


def _default_ilqr() -> ILQRSettings:
    # Converged when an accepted step improves J by less than 1e-6·J (J ≈ 20-30 here): with
    # the absolute 1e-7 alone the 540-knot solves run into max_iter while J changes in the
    # 5th digit. λ0 = 1e-3: Q_uu ~ Δt·R1 is tiny (u is a position command).
    return ILQRSettings(max_iter=400, lambda_init=1e-3, tol_fun_rel=1e-6, warn=False)


def _default_inner() -> ILQRSettings:
    return ILQRSettings(max_iter=100, lambda_init=1e-3, tol_fun_rel=1e-6, warn=False)


def _default_temporal() -> TemporalSettings:
    # First β step changes the largest β by 0.01: the 4-s pumping swing-up is so sensitive to
    # its step that 0.1 (the generic default) makes every warm-started trial diverge.
    return TemporalSettings(max_outer=10, initial_step=0.01, warn=False)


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
        swing_up_starts: (frequency [Hz], u2 [rad]) of the square-wave pumping guesses.
        accept_distance: Multi-start stops at the first swing-up plan this close to the bar [m].
    """

    ilqr: ILQRSettings = field(default_factory=_default_ilqr)
    inner: ILQRSettings = field(default_factory=_default_inner)
    temporal: TemporalSettings = field(default_factory=_default_temporal)
    optimise_time: bool = True
    regrid_dt: float | None = 0.01
    swing_up_starts: tuple[tuple[float, float], ...] = (
        (0.60, math.pi / 4),
        (0.65, math.pi / 4),
        (0.70, 0.0),
        (0.60, 0.0),
    )
    accept_distance: float = 0.01


@dataclass
class Plan:
    """A planned movement.

    Attributes:
        problem: The problem the final result solves (after regridding, if any).
        result: The final iLQR result (feedback law, costs).
        temporal: The temporal optimisation run, if any.
        continuous_result: The result before regridding (the temporal optimum), if regridded.
        single_results: For multi-phase plans, the individually optimised phases.
        starts_tried: Number of initial guesses tried for the swing-up.
    """

    problem: HybridProblem
    result: ILQRResult
    temporal: TemporalResult | None = None
    continuous_result: ILQRResult | None = None
    single_results: list[ILQRResult] | None = None
    starts_tried: int = 1

    @property
    def distances(self) -> list[float]:
        """Planned final gripper-to-bar distance of each phase [m]."""
        return final_distances(self.problem, self.result)


def final_distances(problem: HybridProblem, result: ILQRResult) -> list[float]:
    """Gripper-to-bar distance at the end of each phase of a brachiation plan [m]."""
    out = []
    for j, ph in enumerate(problem.phases):
        cost = problem.switches[j].via_cost if j < problem.n_phases - 1 else problem.terminal_cost
        interval = float(cost.y_target[0])
        out.append(float(gripper_to_bar(result.x[j][-1], interval, ph.dynamics.params.robot)))
    return out


def regrid(
    problem: HybridProblem, result: ILQRResult, dt: float
) -> tuple[HybridProblem, list[Array]]:
    """Round each phase's duration to a multiple of ``dt`` and resample the commands (ZOH).

    Returns:
        The problem on the new grid and the resampled commands (a warm start for it).
    """
    phases, controls = [], []
    for ph, u in zip(problem.phases, result.u, strict=True):
        n_new = max(1, int(round(ph.n_steps * ph.dt / dt)))
        t_mid = (np.arange(n_new) + 0.5) * dt
        idx = np.minimum((t_mid / ph.dt).astype(int), ph.n_steps - 1)
        phases.append(dataclasses.replace(ph, n_steps=n_new, dt=float(dt)))
        controls.append(u[idx])
    return dataclasses.replace(problem, phases=tuple(phases)), controls


def _optimise(problem: HybridProblem, u0, settings: PlannerSettings, callback: Callback) -> Plan:
    result = solve(problem, u0, settings.ilqr, callback)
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


def plan_phase(
    params: BrachiatorParams,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: PlannerSettings | None = None,
    callback: Callback = None,
    problem: HybridProblem | None = None,
) -> Plan:
    """Plan one phase on its own (swing-up: multi-start over :attr:`PlannerSettings.swing_up_starts`).

    Args:
        params: Subsystem-1 parameters of the planning model.
        phase: Task phase index (0 = swing-up).
        bars: Bar intervals [m].
        task: Horizons and weights.
        settings: Recipe settings.
        callback: Called with every iLQR iteration record (progress bars).
        problem: A prebuilt problem (e.g. with learned dynamics) instead of the analytic one.
    """
    settings = settings or PlannerSettings()
    problem = problem or phase_problem(params, phase, bars, task)
    kind = task_phases(tuple(bars))[phase].kind
    if kind != "swing-up":
        return _optimise(problem, initial_controls(problem, [kind]), settings, callback)
    best: ILQRResult | None = None
    tried = 0
    for freq, u2 in settings.swing_up_starts:
        tried += 1
        cand = solve(
            problem, [swing_up_controls(problem.phases[0], freq, u2)], settings.ilqr, callback
        )
        if best is None or cand.cost < best.cost:
            best = cand
        if final_distances(problem, cand)[0] <= settings.accept_distance:
            break
    assert best is not None
    plan = (
        _optimise(problem, best, settings, callback)
        if settings.optimise_time
        else Plan(problem, best)
    )
    plan.starts_tried = tried
    return plan


def plan_multi(
    params: BrachiatorParams,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: PlannerSettings | None = None,
    callback: Callback = None,
    compare_singles: bool = True,
) -> Plan:
    """The multi-phase movement (eq. 9), initialised as in the paper (Sect. 4.2).

    The initial commands are the single-phase optima at the movement's own horizons,
    concatenated. For the comparison of J with "the sum of the costs of the individual phase
    solutions", each phase is also planned on its own the way it would be if it were the
    whole task (``compare_singles``): from rest, with its own horizon
    (:attr:`TaskSettings.single_brachiation_steps`), durations fixed; those results go to
    :attr:`Plan.single_results`. (With temporal optimisation a lone brachiation from rest,
    which pays nothing for time, stretches towards the β bound and becomes very cheap; the
    README reports that case too.)
    """
    settings = settings or PlannerSettings()
    task = task or TaskSettings()
    fixed = dataclasses.replace(settings, optimise_time=False)
    n_phases = len(tuple(bars))
    problem = multi_phase_problem(params, bars, task)
    inits = []
    for j in range(n_phases):
        single = phase_problem(params, j, bars, task, n_steps=problem.phases[j].n_steps)
        inits.append(plan_phase(params, j, bars, task, fixed, callback, problem=single).result.u[0])
    plan = _optimise(problem, inits, settings, callback)
    if compare_singles:
        plan.single_results = [
            plan_phase(params, j, bars, task, fixed, callback).result for j in range(n_phases)
        ]
    return plan
