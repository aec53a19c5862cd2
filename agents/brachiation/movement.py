"""iLQG-LD on the whole multi-phase movement (paper §4.2, Fig. 6; SPEC §10-§11).

After each phase's model was learned on its own (:func:`agents.brachiation.learning.learn_phase`
at the movement's horizons, the way :func:`agents.brachiation.planning.plan_multi` initialises
the movement), the movement is planned on the learned models:

1. the problem of eq. (9) with each phase's dynamics replaced by its composite model
   (:func:`movement_problem`; the grasp transitions and costs are the nominal ones);
2. initialised with the per-phase optima concatenated (paper Sect. 4.2), then temporal
   optimisation of the phase durations, regridding onto the controller's 0.01-s interval and
   a polish (:func:`agents.brachiation.planning.optimise_plan`). The global duration search of
   ``brachiation plan`` is not run here: durations far from the ones the models were trained
   at lead the planner into states no model has seen;
3. the feedback law runs on the true env from the start of the movement
   (``reset(options={"phase": 0})``, then ``step``; :func:`agents.brachiation.executor.execute_plan`);
4. the movement visits states the per-phase models never saw (a brachiation now starts with the
   swing-up's velocity), so its plan can miss on the plant. Algorithm 2 then continues on the
   movement itself: the executed transitions of each phase are added to that phase's model
   and the movement is re-planned warm-started — episodes of kind ``"multi-phase"`` — until
   every grasp holds (≤ ε_T) and then on while the worst grasp still improves (``patience``),
   or until ``goal`` / ``max_episodes``. Unlike the per-phase loop, the stop does not test
   ε_M: the models already passed it phase by phase, and each phase's one-step nMSE on the
   movement is recorded (``MovementEpisode.model_nmse``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.brachiation.executor import Execution, execute_plan
from agents.brachiation.planning import Plan, PlannerSettings, final_distances, optimise_plan
from agents.brachiation.problem import (
    COMMAND_AT_GRASP,
    TaskSettings,
    hold_command,
    multi_phase_problem,
)
from agents.control.feedback import FeedbackPlan
from agents.control.history import with_command_history
from agents.control.ilqr import ILQRSettings, solve
from agents.control.ocp import HybridProblem
from agents.control.temporal import TemporalSettings
from agents.control.types import Array
from agents.learning.ilqgld import StoppingRule
from brachiation_env.hybrid import DEFAULT_BARS
from brachiation_env.params import nominal_params

__all__ = [
    "MovementSettings",
    "MovementEpisode",
    "MovementLearning",
    "movement_problem",
    "phase_transitions",
    "learn_movement",
]


def _default_planner() -> PlannerSettings:
    # Warm-started from per-phase optima, so fewer iterations than a cold `plan`; temporal
    # optimisation as `plan` (first β step 0.01: the pumping swing-up is very sensitive).
    return PlannerSettings(
        ilqr=ILQRSettings(max_iter=400, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        inner=ILQRSettings(max_iter=100, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        temporal=TemporalSettings(max_outer=5, initial_step=0.01, warn=False),
        n_starts=1, duration_search=False,
    )  # fmt: skip


@dataclass(frozen=True)
class MovementSettings:
    """Knobs of the multi-phase continuation (defaults and why).

    Attributes:
        max_episodes: Cap on multi-phase episodes on the plant (the first one runs the plan
            made from the per-phase models, before any movement data). Each costs one
            warm-started plan (≈ 7 s) and 540 env steps.
        patience: Once every grasp held, stop after this many episodes without a new best
            (the worst grasp swings between episodes: seed 0 went 36, 11, 5.0, 18 mm).
        eps_T: Grasp tolerance ε_T [m] (paper: 0.04 m).
        goal: Stop as soon as every grasp is within ``goal`` [m] (the issue's 2 mm).
        episode_passes: Training passes over each episode's transitions (as the phases).
        planner: Solver, temporal-optimisation and regridding settings of the movement plans.
        retime: Re-run temporal optimisation in every episode (``False``: only in the first
            plan; later plans keep its durations and are warm-started on its grid).
    """

    max_episodes: int = 10
    patience: int = 3
    eps_T: float = 0.04
    goal: float = 0.002
    episode_passes: int = 5
    planner: PlannerSettings = field(default_factory=_default_planner)
    retime: bool = False

    def __post_init__(self) -> None:
        for name in ("max_episodes", "patience", "episode_passes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        for name in ("eps_T", "goal"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


@dataclass
class MovementEpisode:
    """One run of the movement's law on the plant (one ``reset``).

    ``final_distance_m[j]`` is the grasp error of phase ``j`` (``inf`` for a phase the run
    never reached, after an earlier missed grasp); ``model_nmse[j]`` the one-step nMSE of phase
    ``j``'s model on this run's transitions before training on them; ``eval_nmse[j]`` the
    evaluator's nMSE after training (``nan`` without one).
    """

    index: int
    env_steps: int
    final_distance_m: list[float]
    grasped: list[bool]
    planned_distance_m: list[float]
    J: float
    J_terms: dict[str, float]
    J_env: float
    durations_s: list[float]
    switching_times_s: list[float]
    model_nmse: list[float]
    eval_nmse: list[float]
    receptive_fields: list[list[int]]
    wall_time_s: float

    @property
    def worst(self) -> float:
        """The worst grasp error [m] (``inf`` if a phase was not reached)."""
        return max(self.final_distance_m)

    @property
    def holds(self) -> bool:
        """Every grasp succeeded."""
        return all(self.grasped)


@dataclass
class MovementLearning:
    """Outcome of :func:`learn_movement`.

    Attributes:
        episodes: Every multi-phase episode, in order.
        first: The first plan on the learned models (from the per-phase optima).
        best: The plan whose episode had the smallest worst grasp error.
        best_execution: Its executed rollout.
        single_costs: J of each phase's own optimum on its learned model (the initialisation).
        converged: Every grasp held in some episode.
        reason: Why the continuation stopped.
        wall_time_s: Wall time [s].
    """

    episodes: list[MovementEpisode]
    first: Plan
    best: Plan
    best_execution: Execution
    single_costs: list[float]
    converged: bool
    reason: str
    wall_time_s: float

    @property
    def env_steps(self) -> int:
        """All ``env.step`` calls of the continuation."""
        return int(sum(e.env_steps for e in self.episodes))

    @property
    def best_error(self) -> float:
        """Worst grasp error of the best episode [m]."""
        return max(g.distance for g in self.best_execution.grasps)


def movement_problem(
    composites: Sequence[Any],
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
) -> HybridProblem:
    """Eq. (9) on learned models: the nominal movement with phase ``j``'s dynamics ``composites[j]``."""
    prob = multi_phase_problem(nominal_params(), bars, task)
    if len(composites) != prob.n_phases:
        raise ValueError(f"need {prob.n_phases} phase models, got {len(composites)}")
    n_hist = (int(composites[0].n_x) - prob.n_x) // prob.n_u
    if n_hist:  # models whose state keeps the last commands (LearningSettings.command_history)
        hold = hold_command(prob.x0, prob.u_min, prob.u_max)
        return with_command_history(
            prob, np.tile(hold, (n_hist, 1)), dynamics=list(composites),
            command_map=COMMAND_AT_GRASP,
        )  # fmt: skip
    phases = tuple(
        dataclasses.replace(ph, dynamics=c) for ph, c in zip(prob.phases, composites, strict=True)
    )
    return dataclasses.replace(prob, phases=phases)


def phase_transitions(ex: Execution, n_phases: int) -> list[tuple[Array, Array, Array]]:
    """Observed transitions ``(x_k, u_k, x_{k+1})`` of each phase of an executed movement.

    A transition is a pair of consecutive samples of the same phase with a finite command
    (the pre-grasp sample starts no step, and a grasp changes the frame).
    """
    x, u, ph = ex.x, ex.u, ex.phase
    ok = (
        (ph[:-1] == ph[1:])
        & np.all(np.isfinite(u[:-1]), axis=1)
        & np.all(np.isfinite(x[:-1]), axis=1)
        & np.all(np.isfinite(x[1:]), axis=1)
    )
    out = []
    for j in range(n_phases):
        m = ok & (ph[:-1] == j)
        out.append((x[:-1][m], u[:-1][m], x[1:][m]))
    return out


def _record(
    index: int, plan: Plan, ex: Execution, n_phases: int, model_nmse, eval_nmse, learners, t0
) -> MovementEpisode:
    dist = [math.inf] * n_phases
    grasped = [False] * n_phases
    for g in ex.grasps:
        dist[g.phase] = float(g.distance) if math.isfinite(g.distance) else math.inf
        grasped[g.phase] = bool(g.success)
    res = plan.result
    durations = [float(n * dt) for n, dt in zip(res.problem.n_steps, res.dt, strict=True)]
    return MovementEpisode(
        index=index, env_steps=len(ex.rewards), final_distance_m=dist, grasped=grasped,
        planned_distance_m=final_distances(plan.problem, res), J=float(res.cost),
        J_terms=dict(res.cost_terms), J_env=ex.cost, durations_s=durations,
        switching_times_s=[float(t) for t in np.cumsum(durations)], model_nmse=model_nmse,
        eval_nmse=eval_nmse, receptive_fields=[lr.n_rfs() for lr in learners],
        wall_time_s=time.perf_counter() - t0,
    )  # fmt: skip


def learn_movement(
    env: Any,
    learners: Sequence[Any],
    initial_controls: Sequence[Array],
    single_costs: Sequence[float],
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: MovementSettings | None = None,
    evaluators: Sequence[Callable[[], float]] | None = None,
    callback: Callable[[MovementEpisode], Any] | None = None,
    seed: int = 0,
) -> MovementLearning:
    """Plan the movement on the learned models, run it on the plant, continue iLQG-LD on it.

    Args:
        env: The true plant (only ``reset``/``step`` through the executor).
        learners: One :class:`agents.learning.ilqgld.ResidualLearner` per phase; its composite
            model is the phase's dynamics, and it receives the phase's observed transitions.
        initial_controls: The per-phase optima's commands at the movement's horizons.
        single_costs: J of each per-phase optimum (reported beside the movement's J).
        bars: Bar intervals [m].
        task: Horizons and weights.
        settings: Continuation knobs.
        evaluators: Per phase, called after training to record an evaluation nMSE.
        callback: Called with each :class:`MovementEpisode`.
        seed: Passed to ``env.reset``.
    """
    t_start = time.perf_counter()
    s = settings or MovementSettings()
    task = task or TaskSettings()
    composites = [lr.model() for lr in learners]
    problem = movement_problem(composites, bars, task)
    n = problem.n_phases
    dt_env = float(env.unwrapped.dt)
    inits = [problem.clip(np.asarray(u, dtype=float)) for u in initial_controls]
    for j, (u, ph) in enumerate(zip(inits, problem.phases, strict=True)):
        if u.shape != (ph.n_steps, problem.n_u):
            raise ValueError(
                f"initial_controls[{j}] must have shape ({ph.n_steps}, {problem.n_u}) "
                f"(the movement's horizon), got {u.shape}"
            )
    episodes: list[MovementEpisode] = []
    first: Plan | None = None
    best: tuple[Plan, Execution] | None = None
    plan: Plan | None = None
    rule = StoppingRule(s.goal, s.patience)
    reason = "max_episodes"
    for e in range(max(1, s.max_episodes)):
        t0 = time.perf_counter()
        if plan is None:
            plan = optimise_plan(problem, inits, s.planner)
        elif s.retime:
            plan = optimise_plan(plan.problem, plan.result, s.planner)
        else:
            plan = Plan(plan.problem, solve(plan.problem, plan.result, s.planner.ilqr))
        first = first or plan
        law = FeedbackPlan.from_result(plan.result)
        ex = execute_plan(env, law, seed=seed, options={"phase": 0})
        data = phase_transitions(ex, n)
        model_nmse = [
            float(lr.prediction_nmse(x, u, xn, dt_env)) if x.shape[0] else math.nan
            for lr, (x, u, xn) in zip(learners, data, strict=True)
        ]
        for lr, (x, u, xn) in zip(learners, data, strict=True):
            if x.shape[0]:
                lr.add(x, u, xn, dt_env, passes=s.episode_passes)
        ev = [float(f()) for f in evaluators] if evaluators is not None else [math.nan] * n
        rec = _record(e, plan, ex, n, model_nmse, ev, learners, t0)
        episodes.append(rec)
        if callback is not None:
            callback(rec)
        is_best, stop = rule.update(rec.worst, rec.holds and rec.worst <= s.eps_T)
        if is_best or best is None:
            best = (plan, ex)
        if stop is not None:
            reason = stop
            break
    assert first is not None and best is not None
    return MovementLearning(
        episodes, first, best[0], best[1], [float(c) for c in single_costs], rule.converged,
        reason, time.perf_counter() - t_start,
    )  # fmt: skip
