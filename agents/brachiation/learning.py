"""The brachiator's iLQG-LD recipe (paper §4, Algorithm 2; SPEC §10): one learned model per phase.

Puts the generic loop of :mod:`agents.learning.ilqgld` on the brachiation env:

* **plant**: the true env (``brachiation_env.constants.ENV_ID``), only ``reset``/``step``; a phase
  runs on its own from its nominal start (``reset(options={"phase": j})``) and ends with the
  commanded grasp; its error is the env's ``grasp_distance``;
* **model**: nominal Table-1 dynamics + an LWPR residual of the planner's RK4 step
  (:class:`agents.learning.composite.StepResidualDynamics`, built by
  :func:`agents.brachiation.recipe.make_composite`): the joint and the servo accelerations
  (rows 2, 3, 6, 7; the paper's 2 joint rows are the narrower case), angle rows coupled by
  Δt²/2, the last commands kept in the planner's state, with the fused compiled rollout;
* **planner**: the planning recipe of :mod:`agents.brachiation.planning` at a fixed horizon
  (temporal optimisation off by default), warm-started from the previous plan;
* **agent**: :class:`ILQGLDAgent`, shaped like a Stable-Baselines3 model (``learn``,
  ``predict``, ``save``, ``load``).

Every knob is in :class:`agents.brachiation.recipe.LearningSettings`, with its default and
the reason for it, and so is the model it learns (:func:`~agents.brachiation.recipe.make_composite`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.brachiation.movement import (
    MovementEpisode,
    MovementLearning,
    MovementSettings,
    learn_movement,
)
from agents.brachiation.planning import (
    Plan,
    PlannerSettings,
    final_distances,
    plan_phase,
    with_delay,
)
from agents.brachiation.problem import (
    COMMAND_AT_GRASP,
    TaskSettings,
    hold_command,
    initial_controls,
    phase_problem,
    swing_up_controls,
)
from agents.brachiation.recipe import (  # noqa: F401  (the recipe, re-exported here)
    COMMAND_HISTORY,
    COUPLED_ROWS,
    HISTORY_D,
    NORM_FEATURES,
    NORM_IN,
    RECIPES,
    RESIDUAL_ROWS,
    SERVO_INIT_D,
    SERVO_INPUTS,
    SERVO_ROWS,
    LearningSettings,
    _sub_params,
    lean_settings,
    make_composite,
    quick_settings,
)
from agents.control.feedback import FeedbackPlan
from agents.control.history import with_command_history
from agents.control.ilqr import ILQRResult, solve
from agents.control.ocp import HybridProblem
from agents.learning.composite import StepResidualDynamics, nmse
from agents.learning.ilqgld import (
    EpisodeRecord,
    ILQGLDResult,
    ILQGLDSettings,
    PlannedLaw,
    ProximalRunningCost,
    ResidualLearner,
    TrustRegion,
    run_ilqgld,
)
from agents.learning.lwpr import LWPR
from agents.learning.stack import ResidualStack
from brachiation_env import _kernels
from brachiation_env.hybrid import DEFAULT_BARS, task_phases
from brachiation_env.params import BrachiatorParams, nominal_params
from brachiation_env.plant import Plant

__all__ = [
    "LearningSettings",
    "BrachiationPlanner",
    "cost_without",
    "BrachiationInterface",
    "PhaseLearning",
    "learn_phase",
    "phase_loop",
    "make_composite",
    "true_optimum",
    "true_optimum_nmse",
    "oracle_plan",
    "PAPER_ROWS",
    "SERVO_ROWS",
    "TrueOptimum",
    "ILQGLDAgent",
]


def cost_without(cost: float, term: float, others: dict[str, float]) -> float:
    """J without one of its terms: ``cost − term``, or the sum of the ``others`` where that cancels.

    Where the term dominates J the difference keeps none of the rest's digits (measured: a
    swing-up re-plan on a learned model far from its data, trust term 1.3e35 in J, reported
    J 0.0 against the other terms' 100,337); elsewhere it is kept as it was computed.
    """
    diff = float(cost) - float(term)
    rest = math.fsum(others.values())
    return diff if math.isclose(diff, rest, rel_tol=1e-9, abs_tol=1e-12) else rest


class BrachiationPlanner:
    """Plans one phase on the nominal or a composite model (the loop's :class:`Planner`).

    ``n_steps``: the phase's knots (default: the phase planned on its own,
    :meth:`TaskSettings.steps`; the multi-phase task learns each phase at the movement's
    horizons, as :func:`agents.brachiation.planning.plan_multi` initialises it).
    """

    def __init__(
        self,
        phase: int,
        bars: Sequence[float] = DEFAULT_BARS,
        task: TaskSettings | None = None,
        settings: LearningSettings | None = None,
        callback: Callable[[Any], Any] | None = None,
        n_steps: int | None = None,
    ) -> None:
        self.phase = int(phase)
        self.n_steps = None if n_steps is None else int(n_steps)
        self.bars = tuple(bars)
        self.task = task or TaskSettings()
        self.settings = settings or LearningSettings()
        self.callback = callback
        self.kind = task_phases(self.bars)[self.phase].kind

    def problem(self, model: Any | None, target: Any | None) -> HybridProblem:
        """The phase's problem, with ``model`` as its dynamics and the target offset by ``target``."""
        prob = phase_problem(
            nominal_params(), self.phase, self.bars, self.task,
            target_offset=(0.0, 0.0) if target is None else tuple(target), n_steps=self.n_steps,
        )  # fmt: skip
        if self.settings.command_history:
            hold = hold_command(prob.x0, prob.u_min, prob.u_max)
            past = np.tile(hold, (self.settings.command_history, 1))
            return with_command_history(prob, past, dynamics=None if model is None else [model])
        if model is None:
            return prob
        ph = dataclasses.replace(prob.phases[0], dynamics=model)
        return dataclasses.replace(prob, phases=(ph,))

    def _cold(self, prob: HybridProblem) -> ILQRResult:
        """Solve from the recipe's initial guesses (SPEC §9).

        The swing-up tries each pumping pattern of :attr:`LearningSettings.swing_up_starts`
        and keeps the best J.
        """
        ilqr = self.settings.ilqr
        if self.kind != "swing-up":
            return solve(prob, initial_controls(prob, [self.kind]), ilqr, self.callback)
        best: ILQRResult | None = None
        for freq, u2 in self.settings.swing_up_starts:
            cand = solve(prob, [swing_up_controls(prob.phases[0], freq, u2)], ilqr, self.callback)
            if best is None or cand.cost < best.cost:
                best = cand
        assert best is not None
        return best

    def nominal_plan(self) -> PlannedLaw:
        """The real-target plan on the nominal model by ``settings.optimum_planner``."""
        if self.settings.optimum_planner is None:
            return self.plan(None, None, None)
        res = _optimum(
            None, self.phase, self.bars, self.task, self.settings.optimum_planner, self.n_steps
        )
        if self.settings.command_history:  # the same optimum on the state with the history
            res = solve(self.problem(None, None), res, self.settings.ilqr, self.callback)
        return self._planned(res)

    def plan(
        self, model: Any | None, target: Any | None, warm: Any | None,
        trust: TrustRegion | None = None,
    ) -> PlannedLaw:  # fmt: skip
        """Plan cold from the initial guesses, or warm from a previous :class:`ILQRResult`.

        Warm: the previous result re-solved on the new model, and also cold when
        :meth:`_restart_cold` says so (the cheaper J is kept; ``info["cold_restart"]``,
        ``info["cold_won"]``). ``trust``: add the proximal term
        of :class:`ProximalRunningCost` to the cost (anchored at ``trust.x``'s knots, scales
        ``settings.trust_scales``); the reported J and terms exclude it (its value is in
        ``info["trust_cost"]``).
        """
        prob = self.problem(model, target)
        if trust is not None and trust.weight > 0:
            ph = prob.phases[0]
            ref = np.asarray(trust.x, dtype=float)[: ph.n_steps]
            scales = tuple(self.settings.trust_scales) + NORM_IN[8:10] * ((ref.shape[1] - 8) // 2)
            proximal = ProximalRunningCost(ph.running_cost, ref, trust.weight, scales, ph.n_steps)
            ph = dataclasses.replace(ph, running_cost=proximal)
            prob = dataclasses.replace(prob, phases=(ph,))
        restart = {"cold_restart": False, "cold_won": False}
        if isinstance(warm, ILQRResult) and warm.u[0].shape[0] == prob.n_steps[0]:
            res = solve(prob, warm, self.settings.ilqr, self.callback)
            if self._restart_cold(res, warm, learned=model is not None):
                restart["cold_restart"] = True
                cold = self._cold(prob)
                if cold.cost < res.cost or not math.isfinite(res.cost):
                    res, restart["cold_won"] = cold, True
            if not math.isfinite(res.cost):
                # the model's rollout diverges from every start (far from its data): run the
                # previous plan again, whose episode teaches the model where it is wrong
                res = warm
        else:
            res = self._cold(prob)
        planned = self._planned(res)
        planned.info.update(restart)
        return planned

    def _restart_cold(self, res: ILQRResult, warm: ILQRResult, learned: bool) -> bool:
        """Whether to re-plan from the cold guesses too (docs/plant.md, "cold restarts").

        Always with ``settings.cold_restarts`` or a non-finite J. On a learned model also when
        the warm re-plan ``res`` *and* the plan it started from, ``warm``, each miss the bar on
        their own model by more than ``settings.cold_restart_distance``: the model has seen an
        episode of that basin and still plans a miss there, so the basin is stuck. (A first
        re-plan from the nominal plan, near the pre-training data, is not restarted: a cold
        plan far from the data that the model wrongly believes won the swing-up with the
        load-dependent servo and missed by 21 mm instead of 3.2; docs/plant.md.)
        """
        if self.settings.cold_restarts or not math.isfinite(res.cost):
            return True
        limit = self.settings.cold_restart_distance
        if not learned or limit is None:
            return False
        return bool(
            final_distances(res.problem, res)[0] > limit
            and final_distances(warm.problem, warm)[0] > limit
        )

    def _planned(self, res: ILQRResult) -> PlannedLaw:
        """The loop's view of a solve: its feedback law, J without the trust term, distance."""
        law = FeedbackPlan.from_result(res)
        info: dict[str, Any] = {
            "switching_times_s": [float(res.final_time)], "iterations": int(res.nit)
        }  # fmt: skip
        dist = final_distances(res.problem, res)[0]
        terms = dict(res.cost_terms)
        cost = float(res.cost)
        if "phase0.trust" in terms:
            info["trust_cost"] = terms.pop("phase0.trust")
            cost = cost_without(cost, info["trust_cost"], terms)
        return PlannedLaw(law, cost, terms, float(dist), res, info)

    def sample_target(self, rng: np.random.Generator) -> tuple[float, float]:
        """Bar position offset uniformly within ±target_box."""
        bx, by = self.settings.target_box
        return (float(rng.uniform(-bx, bx)), float(rng.uniform(-by, by)))


class BrachiationInterface:
    """The loop's :class:`PlantInterface` on the brachiation env.

    Env contract (see :mod:`agents.brachiation.executor`): the observation starts with the
    state; ``command_to_action`` maps commands; the last step commands the grasp; the error is
    the env's ``grasp_distance``; after a successful grasp the state is ``pre_grasp_state``.

    With ``history`` (``LearningSettings.command_history``) the state also holds the previous
    command the env was given (at the first step: :func:`hold_command` of the phase's start,
    what the planner's problem starts from too).
    """

    def __init__(self, env: Any, phase: int, history: int = COMMAND_HISTORY) -> None:
        self.base = env.unwrapped
        self.phase = int(phase)
        self.history = int(history)
        self._past = np.zeros((self.history, 2))  # the last commands given, oldest first

    def reset_options(self) -> dict[str, Any]:
        """Start the phase at its nominal start."""
        if self.history:
            box = self.base.params.box
            hold = hold_command(self.base.default_start_state(self.phase), box.low, box.high)
            self._past = np.tile(hold, (self.history, 1))
        return {"phase": self.phase}

    def state(self, obs: Any, info: dict[str, Any]) -> np.ndarray:
        """The 8-dim state in the phase's own frame (then the last commands, with history)."""
        if "pre_grasp_state" in info:
            x = np.asarray(info["pre_grasp_state"], dtype=float)
        else:
            x = np.asarray(obs[:8], dtype=float)
        return np.concatenate([x, self._past.ravel()]) if self.history else x

    def action(self, u: np.ndarray, last: bool) -> np.ndarray:
        """The env action; grasp on the last step."""
        a = self.base.command_to_action(u, last)
        if self.history:  # the command the env applies (after the action's float32 rounding)
            self._past = np.vstack([self._past[1:], self.base.action_to_command(a)[None]])
        return a

    def error(self, obs: Any, info: dict[str, Any]) -> float:
        """Gripper-to-bar distance at the commanded grasp [m]."""
        return float(info.get("grasp_distance", info.get("distance_to_bar", math.nan)))


def _true_step(x: np.ndarray, u: np.ndarray, sub: BrachiatorParams, dt: float, substeps: int):
    out = np.empty_like(x)
    c = np.ascontiguousarray
    _kernels.step_batch(c(x), c(u), sub.packed, float(dt), int(substeps), True, out)
    return out


def _plant_of(plant: Plant | float) -> Plant:
    """``plant``, or the plant of a mass change Δm [kg] (shorthand of ``{"mass_change": Δm}``)."""
    return plant if isinstance(plant, Plant) else Plant.true(plant)


@dataclass
class TrueOptimum:
    """The true-model optimum of a phase and the exact residual targets along it (evaluation)."""

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    distance_m: float
    cost: float


@functools.lru_cache(maxsize=32)
def _optimum(
    params: BrachiatorParams | None,
    phase: int,
    bars: tuple[float, ...],
    task: TaskSettings,
    planner: PlannerSettings,
    n_steps: int | None,
) -> ILQRResult:
    """The multi-start optimum of ``phase`` at the real target, on a model.

    The model of ``params`` (a plant's rigid-body model), or the nominal one (``None``).
    Cached per process: every sweep run of a phase shares the nominal one; callers must not
    modify it.
    """
    params = nominal_params() if params is None else params
    prob = phase_problem(params, phase, bars, task, n_steps=n_steps)
    return plan_phase(params, phase, bars, task, planner, problem=prob).result


def oracle_plan(
    phase: int,
    plant: Plant | float,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    n_steps: int | None = None,
) -> ILQRResult:
    """The plan on the plant's own model (the oracle): the ceiling a learner is measured against.

    The multi-start optimum on the plant's rigid-body model; for a plant with a command delay
    of d steps, that optimum re-solved on the model whose state keeps the d pending commands
    (:class:`agents.control.history.CommandHistory` with delay d; its law's state is
    ``(x, u_{k-d}, ..., u_{k-1})``, warm-started from the rigid optimum's commands given d
    steps earlier). Noise, pulses and drift are not in any model.
    """
    task = task or TaskSettings()
    s = settings or LearningSettings()
    pl = _plant_of(plant)
    prob = phase_problem(pl.params, phase, bars, task, n_steps=n_steps)
    if s.optimum_planner is None:
        res = BrachiationPlanner(phase, bars, task, s, n_steps=n_steps)._cold(prob)
    else:
        res = _optimum(pl.params, phase, tuple(bars), task, s.optimum_planner, n_steps)
    if pl.delay_steps:
        res = with_delay(Plan(prob, res), pl.delay_steps, s.ilqr).result
    return res


def true_optimum(
    phase: int,
    plant: Plant | float,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    env_substeps: int = 2,
    n_steps: int | None = None,
) -> TrueOptimum:
    """The oracle's trajectory of ``phase`` and the exact residual targets along it.

    :func:`oracle_plan` (evaluation only, as the paper's nMSE on the true optimum; a float is
    a mass change Δm, the paper's plants), then the exact step-residual targets of the plant
    (RK4 with ``env_substeps``, the applied command delayed as the plant delays it) in the
    learner's layout: the state with the previous command when ``settings.command_history``.
    """
    task = task or TaskSettings()
    s = settings or LearningSettings()
    pl = _plant_of(plant)
    sub = _sub_params(pl.params, phase, bars, task)
    res = oracle_plan(phase, pl, bars, task, s, n_steps)
    comp = make_composite(phase, bars, task, s)
    xs, u = res.x[0][:-1], res.u[0]
    x = np.ascontiguousarray(xs[:, :8])
    applied = u if pl.delay_steps == 0 else np.ascontiguousarray(xs[:, 8:10])
    dt = float(res.dt[0])
    x_next = _true_step(x, applied, sub, dt, env_substeps)
    h = s.command_history
    if h:  # the learner's state: the last h commands given (the hold command before the start)
        prob = res.problem
        hold = hold_command(prob.x0, prob.u_min, prob.u_max)
        given = np.vstack([np.tile(hold, (h, 1)), u])  # given[i + h] = u_i
        past = np.hstack([given[i : i + len(u)] for i in range(h)])  # u_{k-h}..u_{k-1}
        x = np.hstack([x, past])
        x_next = np.hstack([x_next, past[:, 2:], u])
    y = comp.targets(x, u, x_next, dt, task.integrator)
    return TrueOptimum(x, u, y, final_distances(res.problem, res)[0], float(res.cost))


#: The state rows whose nMSE is the paper's (§4.1: the two joint accelerations the model
#: learns there); the servo rows' is recorded apart (``true_optimum_nmse(..., SERVO_ROWS)``).
PAPER_ROWS = (2, 3)


def true_optimum_nmse(
    composite: StepResidualDynamics, opt: TrueOptimum, rows: Sequence[int] = PAPER_ROWS
) -> float:
    """nMSE of the residual's prediction against the exact residual on the true optimum.

    Over the outputs of the state ``rows`` (default the joint accelerations, the paper's
    outputs, so the number compares with §4.1's and with models that learn only those).
    """
    pick = [o for o, r in enumerate(composite.rows) if r in tuple(rows)]
    if not pick:
        return math.nan
    y_hat = composite.residual.predict(composite.z(opt.x, opt.u), composite.cutoff)
    return nmse(opt.y[:, pick], y_hat[:, pick])


@dataclass
class PhaseLearning:
    """What :func:`learn_phase` produced for one phase."""

    phase: int
    composite: StepResidualDynamics
    result: ILQGLDResult
    wall_time_s: float
    learner: ResidualLearner | None = None
    nominal: PlannedLaw | None = None  # the nominal real-target plan (warm start), if made


def phase_loop(
    settings: LearningSettings, phase: int, bars: Sequence[float] = DEFAULT_BARS, seed: int = 0
) -> ILQGLDSettings:
    """The loop knobs of ``phase``.

    ``settings.loop`` with ``seed``, the trust region off unless the phase's kind is in
    ``settings.trust_phases``, and the kind's ``settings.min_episodes_by_kind``.
    """
    loop = dataclasses.replace(settings.loop, seed=seed)
    kind = task_phases(tuple(bars))[phase].kind
    if kind not in settings.trust_phases:
        loop = dataclasses.replace(loop, trust_weight=0.0)
    for k, n in settings.min_episodes_by_kind:
        if k == kind:
            loop = dataclasses.replace(loop, min_episodes=n)
    return loop


def learn_phase(
    env: Any,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    task: TaskSettings | None = None,
    settings: LearningSettings | None = None,
    evaluate: TrueOptimum | None = None,
    callback: Callable[[EpisodeRecord], Any] | None = None,
    seed: int = 0,
    n_steps: int | None = None,
    interface: BrachiationInterface | None = None,
) -> PhaseLearning:
    """Algorithm 2 on one phase of the brachiator (env: the true plant; ``n_steps``: knots).

    ``interface``: how the loop meets the env (default :class:`BrachiationInterface` with the
    recipe's command history), e.g. one that sets reset options of its own.
    """
    t0 = time.perf_counter()
    task = task or TaskSettings()
    s = settings or LearningSettings()
    loop = phase_loop(s, phase, bars, seed)
    comp = make_composite(phase, bars, task, s)
    # LWPR's norm_out: the std of the pre-training targets, set once before training
    learner = ResidualLearner(
        comp, task.integrator, replay=s.replay, seed=seed, norm_out_from_data=True
    )
    bp = BrachiationPlanner(phase, bars, task, s, n_steps=n_steps)
    if interface is None:
        interface = BrachiationInterface(env, phase, s.command_history)
    evaluator = None if evaluate is None else (lambda: true_optimum_nmse(comp, evaluate))
    nominal = bp.nominal_plan() if s.warm_from_nominal else None
    warm = None if nominal is None else nominal.warm
    res = run_ilqgld(
        env, bp, learner, interface, loop, pretrain_passes=s.pretrain_passes,
        episode_passes=s.episode_passes, evaluator=evaluator, callback=callback, warm=warm,
        reference=nominal,
    )  # fmt: skip
    return PhaseLearning(phase, comp, res, time.perf_counter() - t0, learner, nominal)


def learn_drifting(
    env: Any,
    phase: int,
    bars: Sequence[float] = DEFAULT_BARS,
    settings: LearningSettings | None = None,
    seed: int = 0,
    episodes: int = 20,
) -> PhaseLearning:
    """Algorithm 2 on a plant that drifts between episodes, for ``episodes`` iLQG-LD episodes.

    Pre-training and the first iLQG-LD episode run on drift episode 0's plant, iLQG-LD
    episode k (1, 2, ...) on drift episode k − 1's (``reset(options={"episode": k - 1})``;
    the index advances after each iLQG-LD episode). The loop goes on whatever the errors
    (goal 0, patience and minimum ``episodes``; no fallback episode: the last plan is what
    follows the plant), so LWPR's forgetting follows the plant; the recipe is otherwise
    ``settings``.
    """
    s = settings or LearningSettings()
    loop = dataclasses.replace(
        s.loop, max_episodes=episodes, goal=0.0, patience=episodes, fallback=False
    )
    kinds = tuple((k, episodes) for k in ("brachiation", "swing-up"))
    s = dataclasses.replace(s, loop=loop, min_episodes_by_kind=kinds)
    counter = {"episode": 0}

    class DriftInterface(BrachiationInterface):
        def reset_options(self) -> dict[str, Any]:
            return {**super().reset_options(), "episode": counter["episode"]}

    def callback(rec: EpisodeRecord) -> None:
        if rec.kind == "ilqg-ld":
            counter["episode"] += 1

    iface = DriftInterface(env, phase, s.command_history)
    return learn_phase(
        env, phase, bars, settings=s, seed=seed + phase, callback=callback, interface=iface
    )


class ILQGLDAgent:
    """iLQG-LD as an SB3-shaped agent: ``learn`` / ``predict`` / ``save`` / ``load``.

    The agent learns each of its ``phases`` on its own (Algorithm 2) on the env it was given;
    :meth:`predict` then runs the best feedback law of the phase the observation belongs to,
    with the time index of the law in ``state``.

    With ``movement`` settings the agent learns the whole multi-phase movement (``phases``
    must be every phase of the task): each phase on its own at the movement's horizons, then
    the movement planned on the learned models and iLQG-LD continued on it
    (:func:`agents.brachiation.movement.learn_movement`); :meth:`predict` then runs the best
    movement law, phase by phase.

    Args:
        env: The true plant (a Gymnasium env of :mod:`brachiation_env`).
        phases: Task phases to learn (0 = swing-up, 1 = first brachiation, ...).
        settings: Recipe knobs.
        task: Horizons and weights.
        seed: Seed of noise and artificial targets.
        movement: Learn the multi-phase movement (``None``: the phases each on their own).
    """

    def __init__(
        self,
        env: Any,
        phases: Sequence[int] = (1,),
        settings: LearningSettings | None = None,
        task: TaskSettings | None = None,
        seed: int = 0,
        movement: MovementSettings | None = None,
    ) -> None:
        self.env = env
        self.phases = tuple(int(p) for p in phases)
        self.movement = movement
        self.settings = settings or LearningSettings()
        self.task = task or TaskSettings()
        self.seed = int(seed)
        self.bars = (
            tuple(getattr(env.unwrapped, "bars", DEFAULT_BARS)) if env is not None else DEFAULT_BARS
        )
        self.models: dict[int, LWPR | ResidualStack] = {}
        self.laws: dict[int, FeedbackPlan] = {}
        self.results: dict[int, PhaseLearning] = {}
        self.movement_result: MovementLearning | None = None
        self.num_timesteps = 0
        n_task = len(task_phases(self.bars))
        if movement is not None and self.phases != tuple(range(n_task)):
            raise ValueError(
                f"movement learning needs every phase {tuple(range(n_task))}, got {self.phases}"
            )

    def horizon(self, phase: int) -> int:
        """Knots of ``phase`` as learned: the movement's, or the phase's own."""
        spec = task_phases(self.bars)[phase]
        return self.task.steps(spec, single=self.movement is None)

    def learn(
        self,
        total_timesteps: int | None = None,
        callback: Callable[[EpisodeRecord], Any] | None = None,
        progress_bar: bool = False,
        evaluate: dict[int, TrueOptimum] | None = None,
        movement_callback: Callable[[MovementEpisode], Any] | None = None,
    ) -> ILQGLDAgent:
        """Run Algorithm 2 on every phase (then on the movement, with ``movement`` settings).

        ``total_timesteps`` is ignored: the loop stops on its own criteria; the env steps used
        are in :attr:`num_timesteps`. ``evaluate``: per phase, the true optimum the nMSE is
        recorded on (at :meth:`horizon`'s knots).
        """
        for j in self.phases:
            pl = learn_phase(
                self.env, j, self.bars, self.task, self.settings,
                evaluate=None if evaluate is None else evaluate.get(j), callback=callback,
                seed=self.seed + j, n_steps=self.horizon(j),
            )  # fmt: skip
            self.results[j] = pl
            self.models[j] = pl.composite.residual
            if pl.result.best is not None:
                self.laws[j] = pl.result.best.law
            self.num_timesteps += pl.result.env_steps
        if self.movement is not None:
            self._learn_movement(evaluate, movement_callback)
        return self

    def _learn_movement(
        self,
        evaluate: dict[int, TrueOptimum] | None,
        callback: Callable[[MovementEpisode], Any] | None,
    ) -> None:
        pls = [self.results[j] for j in self.phases]
        missing = [p.phase for p in pls if p.result.best is None or p.learner is None]
        if missing:
            raise RuntimeError(f"no learned plan for phases {missing}; cannot plan the movement")
        evaluators = None
        if evaluate is not None and all(j in evaluate for j in self.phases):
            evaluators = [
                (lambda c=p.composite, o=evaluate[p.phase]: true_optimum_nmse(c, o)) for p in pls
            ]
        ml = learn_movement(
            self.env, [p.learner for p in pls], [p.result.best.law.u[0] for p in pls],  # type: ignore[union-attr]
            [p.result.best.cost for p in pls], self.bars, self.task, self.movement,  # type: ignore[union-attr]
            evaluators, callback, seed=self.seed,
        )  # fmt: skip
        self.movement_result = ml
        law = FeedbackPlan.from_result(ml.best.result)
        for j in self.phases:
            self.laws[j] = FeedbackPlan(
                [law.x[j]], [law.u[j]], [law.L[j]], law.dt[j : j + 1], law.u_min, law.u_max
            )
        self.num_timesteps += ml.env_steps

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The action of the learned feedback law; ``state = (phase, k, past)`` is its clock.

        The phase is read from the observation's ``phase_fraction``; ``k`` restarts at 0 on
        ``episode_start`` or a phase change; the grasp is commanded at the law's last knot.
        ``past``: the commands given before (a law whose state keeps the last commands; at an
        episode's start, the command that holds the observed servo positions; across a grasp,
        mapped into the new subsystem's coordinates as the executor and the env do).
        """
        obs = np.asarray(observation, dtype=float)
        n_ph = len(self.bars)
        phase = int(round(float(obs[10]) * max(1, n_ph - 1)))
        new_episode = state is None or bool(np.any(episode_start))
        restart = new_episode or state[0] != phase
        k = 0 if restart else int(state[1])
        law = self.laws.get(phase)
        if law is None:
            raise ValueError(
                f"no learned law for phase {phase}; learned phases: {sorted(self.laws)}"
            )
        base = self.env.unwrapped
        n_hist = (law.n_x - 8) // 2  # a law on the state with the last commands (oldest first)
        if new_episode or len(state) < 3 or np.size(state[2]) != 2 * n_hist:
            box = base.params.box
            past = np.tile(hold_command(obs[:8], box.low, box.high), (n_hist, 1))
        else:
            past = np.asarray(state[2], dtype=float).reshape(n_hist, 2)
            if restart:  # a grasp: the kept commands in the new subsystem's coordinates
                past = past @ COMMAND_AT_GRASP.T
        x = np.concatenate([obs[:8], past.ravel()])
        u = law.command(0, k * float(law.dt[0]), x)
        action = base.command_to_action(u, k + 1 >= law.u[0].shape[0])
        if n_hist:
            past = np.vstack([past[1:], base.action_to_command(action)[None]])
        return action, (phase, k + 1, past)

    def save(self, path: str | Path) -> None:
        """A directory: ``lwpr_phase{j}.npz`` (LWPR format), ``law_phase{j}.npz``, ``agent.json``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        for j, m in self.models.items():
            m.save(path / f"lwpr_phase{j}.npz")
        for j, law in self.laws.items():
            np.savez(
                path / f"law_phase{j}.npz", x=law.x[0], u=law.u[0], L=law.L[0],
                dt=np.asarray(law.dt), u_min=law.u_min, u_max=law.u_max,
            )  # fmt: skip
        meta = {
            "phases": list(self.phases),
            "bars": list(self.bars),
            "seed": self.seed,
            "num_timesteps": self.num_timesteps,
            "movement": self.movement is not None,
            "settings": _jsonable(dataclasses.asdict(self.settings)),
        }
        (path / "agent.json").write_text(json.dumps(meta, indent=2))

    @classmethod
    def load(cls, path: str | Path, env: Any = None) -> ILQGLDAgent:
        """Read a directory written by :meth:`save`, checking every file before use.

        ``agent.json`` (phases: distinct task phases of the bars; bars: increasing positive
        intervals; seed and counts: non-negative ints; settings: what the dataclasses accept),
        the LWPR models (:meth:`LWPR.load`'s checks) and the laws (real, finite, shapes
        consistent with each other, the state of the phase's model, the box of the env).

        Raises:
            ArtifactError: (a ``ValueError``) naming the file, the entry and what was expected.
        """
        from agents.artifacts import ArtifactError, NpzReader, decode_dataclass, read_json_file

        path = Path(path)
        if not path.is_dir():
            raise ArtifactError(f"agent folder {str(path)!r} does not exist or is not a folder")
        meta_file = path / "agent.json"
        meta = read_json_file(meta_file, "agent file")
        where = f"agent file {str(meta_file)!r}"
        bars = _checked_bars(meta.get("bars"), where)
        n_task = len(task_phases(bars))
        phases = meta.get("phases")
        if (
            not isinstance(phases, list) or not phases
            or not all(isinstance(j, int) and not isinstance(j, bool) for j in phases)
            or not all(0 <= j < n_task for j in phases) or len(set(phases)) != len(phases)
        ):  # fmt: skip
            raise ArtifactError(
                f"{where}: 'phases' must be distinct ints in [0, {n_task - 1}], got {phases!r}"
            )
        for key in ("seed", "num_timesteps"):
            v = meta.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ArtifactError(f"{where}: {key!r} must be an int >= 0, got {v!r}")
        if not isinstance(meta.get("movement", False), bool):
            raise ArtifactError(
                f"{where}: 'movement' must be true or false, got {meta['movement']!r}"
            )
        # every field by its type, then LearningSettings' own checks; the solver settings are
        # the defaults (not round-tripped)
        settings = decode_dataclass(
            LearningSettings, meta.get("settings"), f"{where}, 'settings'", skip=("ilqr",)
        )
        if env is not None and tuple(getattr(env.unwrapped, "bars", bars)) != bars:
            raise ArtifactError(
                f"{where}: the agent was learned for the bars {list(bars)}; the env given has "
                f"{list(env.unwrapped.bars)}"
            )
        agent = cls(
            env, phases, settings, seed=meta["seed"],
            movement=MovementSettings() if meta.get("movement") else None,
        )  # fmt: skip
        agent.bars = bars
        agent.num_timesteps = int(meta["num_timesteps"])
        box = nominal_params().box
        for j in agent.phases:
            f = path / f"lwpr_phase{j}.npz"
            if f.exists():
                parts = [LWPR.load(f)]
                while (g := f.with_name(f"{f.stem}.part{len(parts)}{f.suffix}")).exists():
                    parts.append(LWPR.load(g))
                try:
                    agent.models[j] = (
                        parts[0] if len(parts) == 1 else make_composite(
                            j, agent.bars, agent.task, agent.settings, lwpr=parts
                        ).residual
                    )  # fmt: skip
                except ValueError as e:
                    raise ArtifactError(
                        f"LWPR models {str(f)!r} do not fit phase {j}: {e}"
                    ) from None
            f = path / f"law_phase{j}.npz"
            if f.exists():
                with NpzReader(f, "feedback law") as d:
                    u = d.array("u", "f")
                    if u.ndim != 2 or u.shape[0] < 1 or u.shape[1] != 2:
                        raise ArtifactError(f"feedback law {str(f)!r}: 'u' must be (N >= 1, 2)")
                    n = u.shape[0]
                    x = d.array("x", "f")
                    if x.ndim != 2 or x.shape[0] != n + 1 or x.shape[1] < 8 or x.shape[1] % 2:
                        raise ArtifactError(
                            f"feedback law {str(f)!r}: 'x' must be ({n + 1}, 8 + 2h), got {x.shape}"
                        )
                    L = d.array("L", "f", (n, 2, x.shape[1]))
                    dt = d.array("dt", "f", (1,))
                    lo, hi = d.array("u_min", "f", (2,)), d.array("u_max", "f", (2,))
                if (
                    not (dt[0] > 0 and np.all(lo <= hi))
                    or np.any(lo < box.low - 1e-9)
                    or np.any(hi > box.high + 1e-9)
                ):
                    raise ArtifactError(
                        f"feedback law {str(f)!r}: dt must be > 0 and u_min <= u_max inside the "
                        f"command box {box.low.tolist()}..{box.high.tolist()}"
                    )
                agent.laws[j] = FeedbackPlan([x], [u], [L], dt, lo, hi)
        return agent


def _checked_bars(bars: Any, where: str) -> tuple[float, ...]:
    """``bars`` of an agent file: a non-empty list of finite positive floats."""
    from agents.artifacts import ArtifactError

    ok = isinstance(bars, list) and 0 < len(bars) <= 64 and all(
        isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) and b > 0
        for b in bars
    )  # fmt: skip
    if not ok:
        raise ArtifactError(f"{where}: 'bars' must be finite positive numbers, got {bars!r}")
    return tuple(float(b) for b in bars)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
