"""``brachiation plan``: plan with the hybrid iLQR (+ temporal optimisation), execute on an env.

Writes ``results.json``, ``trajectory.npz`` (arrays: :data:`experiments.records.TRAJECTORY_SCHEMA`),
``phase_plot.png`` and ``stick_figure.png``.
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.brachiation.executor import Execution, execute_plan
from agents.brachiation.planning import (
    Plan,
    PlannerSettings,
    final_distances,
    plan_multi,
    plan_phase,
    with_delay,
)
from agents.brachiation.problem import TASKS, Task, TaskSettings
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import ILQRResult
from brachiation_env.constants import DEFAULT_MASS_CHANGE, ENV_ID, MODEL_NAMES, ModelName
from brachiation_env.hybrid import DEFAULT_BARS, task_phases
from brachiation_env.params import BrachiatorParams, nominal_params
from brachiation_env.plant import PLANT_BASES, Plant, resolve_plant

from .options import (
    BRACHIATION_TASKS,
    add_plant_argument,
    check_choice,
    check_positive_int,
    check_seed,
    check_workers,
    literal_choices,
    split_task,
    warn_deprecated_task,
)
from .records import TRAJECTORY_SCHEMA, write_json, write_npz

__all__ = [
    "HELP",
    "PlanConfig",
    "PlanOutcome",
    "plan_task",
    "run_plan",
    "add_arguments",
    "from_args",
    "run",
]

HELP = "hybrid iLQR (+ temporal optimisation), executed on an env"


#: The most initial command sequences per phase problem ``--starts`` accepts (the default is
#: ``PlannerSettings.n_starts``; each start is one solve of up to the solver's iteration cap).
MAX_STARTS = 1000


@dataclass(frozen=True)
class PlanConfig:
    """Configuration of one ``brachiation plan`` run."""

    task: Task = "multi"
    plan_model: ModelName = "true"  # "true": the plant's own model (the oracle); "nominal"
    plant: Any = "true"  # the plant the plan runs on (resolved to a Plant on construction)
    mass_change: float | None = None  # Δm [kg]: shorthand for plant={"mass_change": Δm}
    temporal: bool = True  # optimise the durations (eq. 20)
    seed: int = 0  # of env.reset, in [0, 2**32)
    phase: int | None = None  # which brachiation for task="brachiation" (None: 1); else None
    bars: tuple[float, ...] = DEFAULT_BARS
    settings: TaskSettings = field(default_factory=TaskSettings)
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    progress: bool = True
    starts: int = PlannerSettings.n_starts  # initial command sequences per phase problem
    workers: int | None = None  # worker processes of the multi-start (None: one per core)

    def __post_init__(self) -> None:
        check_positive_int("starts", self.starts)
        if self.starts > MAX_STARTS:  # each start is a solve of up to the solver's cap
            raise ValueError(f"starts must be at most {MAX_STARTS}, got {self.starts}")
        check_workers(self.workers, ray_hint=False)
        check_choice("plan_model", self.plan_model, MODEL_NAMES)
        check_choice("task", self.task, TASKS)
        if self.mass_change is not None:
            if not (isinstance(self.plant, str) and self.plant in PLANT_BASES):
                raise ValueError("give either mass_change or a plant spec, not both")
            # ValueError if Δm is not finite or not physical
            object.__setattr__(self, "plant", Plant.true(self.mass_change))
        object.__setattr__(self, "plant", resolve_plant(self.plant))
        check_seed(self.seed)
        if self.task != "brachiation":
            if self.phase is not None:
                raise ValueError(
                    f"phase is only used by task 'brachiation', got phase={self.phase!r} "
                    f"with task {self.task!r}"
                )
            return
        if self.phase is None:
            object.__setattr__(self, "phase", 1)
        if (
            isinstance(self.phase, bool)
            or not isinstance(self.phase, int)
            or not (1 <= self.phase < len(self.bars))
        ):
            raise ValueError(
                f"phase must be in [1, {len(self.bars) - 1}] for a brachiation, got {self.phase!r}"
            )

    def model_params(self, which: str) -> BrachiatorParams:
        """Parameters of the plant's own model (``"true"``) or the ``"nominal"`` one."""
        return self.plant.params if which == "true" else nominal_params()

    @property
    def phase_indices(self) -> list[int]:
        """Task phases covered by the plan."""
        if self.task == "multi":
            return list(range(len(self.bars)))
        return [0] if self.task == "swing-up" else [int(self.phase or 1)]


@dataclass
class PlanOutcome:
    """Everything a plan run produced (the CLI writes it to disk)."""

    config: PlanConfig
    plan: Plan
    execution: Execution
    wall_time: float

    @property
    def result(self) -> ILQRResult:
        """The executed plan's iLQR result."""
        return self.plan.result


def plan_task(cfg: PlanConfig) -> Plan:
    """Solve the planning problem of ``cfg`` with the recipe of :mod:`agents.brachiation.planning`."""
    from tqdm import tqdm

    params = cfg.model_params(cfg.plan_model)
    settings = replace(
        cfg.planner,
        optimise_time=cfg.temporal,
        n_starts=cfg.starts,
        seed=cfg.seed,
        multistart=replace(cfg.planner.multistart, workers=cfg.workers),
    )
    bar = tqdm(desc=f"planning {cfg.task}", unit=" solve", disable=not cfg.progress)

    def callback(record) -> None:  # iterations of the solves in this process
        bar.set_postfix(J=f"{record.cost:.3f}", it=record.iteration, refresh=False)

    def on_solve() -> None:  # each solve of a multi-start or duration search (any process)
        bar.update(1)

    try:
        if cfg.task == "multi":
            return plan_multi(params, cfg.bars, cfg.settings, settings, callback, on_solve=on_solve)
        return plan_phase(
            params,
            cfg.phase_indices[0],
            cfg.bars,
            cfg.settings,
            settings,
            callback,
            on_solve=on_solve,
        )
    finally:
        bar.close()


def run_plan(cfg: PlanConfig, out: Path) -> PlanOutcome:
    """Plan, execute on the chosen env and write the records and figures into the folder ``out``."""
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        plan = plan_task(cfg)
    for w in caught:
        print(f"warning: {w.message}")
    if cfg.plan_model == "true" and cfg.plant.delay_steps:  # the oracle of a delayed plant
        plan = with_delay(plan, cfg.plant.delay_steps, cfg.planner.ilqr)
    plan_time = time.perf_counter() - t0
    problem, result = plan.problem, plan.result
    env = gym.make(ENV_ID, plant=cfg.plant, bars=cfg.bars, **cfg.env_kwargs)
    law = FeedbackPlan.from_result(result, problem.u_min, problem.u_max)
    first = cfg.phase_indices[0]
    execution = execute_plan(env, law, seed=cfg.seed, options={"phase": first})
    outcome = PlanOutcome(cfg, plan, execution, time.perf_counter() - t0)
    summary = summarise(outcome, plan_time)
    write_json(out / "results.json", summary)
    write_trajectory(out / "trajectory.npz", outcome)
    from .plots import phase_plot, stick_figure

    phase_plot(outcome, out / "phase_plot.png")
    stick_figure(outcome, out / "stick_figure.png")
    print_summary(summary)
    return outcome


def summarise(outcome: PlanOutcome, plan_time: float) -> dict[str, Any]:
    """The ``results.json`` record."""
    cfg, res, ex, plan = outcome.config, outcome.result, outcome.execution, outcome.plan
    specs = task_phases(cfg.bars)
    phases = []
    planned_d = plan.distances
    for local, j in enumerate(cfg.phase_indices):
        spec = specs[j]
        planned = planned_d[local]
        executed = next((g for g in ex.grasps if g.phase == local), None)
        phases.append(
            {
                "phase": j,
                "kind": spec.kind,
                "subsystem": spec.subsystem,
                "bar_interval_m": spec.interval,
                "planned_final_distance_m": planned,
                "executed_final_distance_m": None if executed is None else executed.distance,
                "grasped": None if executed is None else executed.success,
                "duration_s": float(res.u[local].shape[0] * res.dt[local]),
                "dt_s": float(res.dt[local]),
                "cost_J": float(res.phase_costs[local]),
            }
        )
    out: dict[str, Any] = {
        "config": _config_record(cfg),
        "phases": phases,
        "J_total": float(res.cost),
        "J_terms": res.cost_terms,
        "J_executed_on_env": ex.cost if ex.completed else None,
        "J_executed_running_only": None if ex.completed else ex.cost,
        "switching_times_s": res.switching_times,
        "final_time_s": float(res.final_time),
        "all_bars_reached": bool(ex.completed),
        "solver": {
            "iterations_final_solve": int(res.nit),
            "starts_tried": plan.starts_tried,
            "starts_per_phase": cfg.starts,
            "workers": cfg.workers,
            "status_code": int(res.status),
            "status": res.message,
            "success": bool(res.success),
            "iteration_cap_hit": bool(res.status == 2),
            "plan_wall_time_s": plan_time,
        },
    }
    if plan.multistart is not None:
        ms = plan.multistart
        out["multistart"] = {
            "best_start": ms.index,
            "screened_J": ms.screened_costs,
            "final_J": ms.final_costs,
        }
    if plan.search is not None:
        out["duration_search"] = {
            "durations_s": plan.search.durations,
            "J": plan.search.costs,
            "best": plan.search.best,
        }
    if plan.temporal is not None:
        t = plan.temporal
        out["temporal"] = {
            "beta": t.beta,
            "durations_initial_s": t.durations_initial,
            "durations_optimised_s": t.durations_final,
            "durations_executed_s": [
                float(u.shape[0] * dt) for u, dt in zip(res.u, res.dt, strict=True)
            ],
            "J_fixed_durations": float(t.initial_result.cost),
            "J_optimised_durations": float(t.result.cost),
            "J_after_regrid": float(res.cost) if plan.continuous_result is not None else None,
            "outer_iterations": int(t.n_outer),
            "inner_solves": int(t.n_inner_solves),
            "message": t.message,
            "wall_time_s": t.wall_time,
        }
    if plan.single_results is not None and plan.single_fixed_results is not None:
        out["comparison"] = _comparison(plan)
    return out


def _comparison(plan: Plan) -> dict[str, Any]:
    """J of the movement vs the sum of the phases planned alone, both with the same recipe.

    ``temporal``: the singles with temporal optimisation and the same multi-start budget as the
    movement (the fair comparison when the movement has temporal optimisation); ``fixed``: the
    singles at their fixed horizons (4.0 / 2.2 / 2.2 s), for reference. Per phase, the cost terms
    show where the difference comes from.
    """
    res = plan.result
    out: dict[str, Any] = {"J_multi": float(res.cost)}
    for name, singles in (("temporal", plan.single_results), ("fixed", plan.single_fixed_results)):
        costs = [float(r.cost) for r in singles]  # type: ignore[union-attr]
        total = float(np.sum(costs))
        out[name] = {
            "J_single_phases": costs,
            "J_sum": total,
            "ratio_multi_over_sum": float(res.cost) / total,
            "durations_s": [float(r.final_time) for r in singles],  # type: ignore[union-attr]
            "distances_m": [final_distances(r.problem, r)[0] for r in singles],  # type: ignore[union-attr]
            "terms": [_phase_terms(r.cost_terms, 0, 0) for r in singles],  # type: ignore[union-attr]
        }
    out["multi_terms"] = [_phase_terms(res.cost_terms, j, j) for j in range(len(res.u))]
    out["paper"] = {"J_multi": 39.17, "J_sum": 58.23, "ratio": 39.17 / 58.23}
    return out


def _phase_terms(terms: dict[str, float], j: int, switch: int) -> dict[str, float]:
    """Running terms of phase ``j`` plus its end cost (via point ``switch + 1`` or terminal)."""
    out = {k.split(".", 1)[1]: v for k, v in terms.items() if k.startswith(f"phase{j}.")}
    end = {k.split(".", 1)[1]: v for k, v in terms.items() if k.startswith(f"switch{switch + 1}.")}
    if not end:
        end = {k.split(".", 1)[1]: v for k, v in terms.items() if k.startswith("terminal.")}
    out.update({f"end.{k}": v for k, v in end.items()})
    return out


def _config_record(cfg: PlanConfig) -> dict[str, Any]:
    """``asdict(cfg)`` with the plant as its resolved spec (``config.plant_spec``)."""
    record = {k: v for k, v in asdict(cfg).items() if k != "plant"}
    record["plant_spec"] = cfg.plant.spec()
    return record


def write_trajectory(path: Path, outcome: PlanOutcome) -> None:
    """``trajectory.npz``: the executed samples and the plan, as :data:`TRAJECTORY_SCHEMA` says."""
    ex, res = outcome.execution, outcome.result
    first = outcome.config.phase_indices[0]
    steps = ~np.isnan(ex.u).any(axis=1)  # samples that start an env step, one per reward
    reward = np.full(len(ex.t), np.nan)
    reward[steps] = ex.rewards
    nan_u = np.full((1, res.u[0].shape[1]), np.nan)  # a phase's last knot starts no step
    write_npz(
        path,
        TRAJECTORY_SCHEMA,
        t=ex.t,
        x=ex.x[:, :8],  # the robot's state (a delayed plant's law also keeps its commands)
        u=ex.u,
        phase=ex.phase + first,
        reward=reward,
        grasp_sample=np.array([g.sample for g in ex.grasps], dtype=np.int64),
        grasp_success=np.array([g.success for g in ex.grasps], dtype=bool),
        grasp_distance=np.array([g.distance for g in ex.grasps], dtype=np.float64),
        plan_t=np.concatenate(res.t),
        plan_x=np.concatenate(res.x)[:, :8],
        plan_u=np.concatenate([np.vstack([u, nan_u]) for u in res.u]),
        plan_phase=np.concatenate([np.full(len(x), first + j) for j, x in enumerate(res.x)]),
        plan_dt=np.asarray(res.dt),
    )


def print_summary(summary: dict[str, Any]) -> None:
    """A short table on stdout."""
    print(
        f"{'phase':>5} {'kind':>12} {'bar [m]':>8} {'T [s]':>6} {'J_j':>8} {'planned [m]':>12} {'executed [m]':>13}"
    )
    for p in summary["phases"]:
        ex = p["executed_final_distance_m"]
        print(
            f"{p['phase']:>5} {p['kind']:>12} {p['bar_interval_m']:>8.2f} {p['duration_s']:>6.2f} "
            f"{p['cost_J']:>8.3f} {p['planned_final_distance_m']:>12.4f} {'-' if ex is None else f'{ex:.4f}':>13}"
        )
    je = summary["J_executed_on_env"]
    print(
        f"J = {summary['J_total']:.3f} (on the env: {'missed a bar' if je is None else f'{je:.3f}'})"
    )
    sol = summary["solver"]
    cap = "  ** iteration cap hit **" if sol["iteration_cap_hit"] else ""
    print(
        f"solver: {sol['status']} ({sol['iterations_final_solve']} iterations in the final solve; "
        f"{sol['starts_tried']} starts; plan {sol['plan_wall_time_s']:.1f} s){cap}"
    )
    if "comparison" in summary:
        c = summary["comparison"]
        for name, label in (("temporal", "temporal, same starts"), ("fixed", "fixed horizons")):
            v = c[name]
            print(
                f"singles ({label}): "
                + " + ".join(f"{x:.3f}" for x in v["J_single_phases"])
                + f" = {v['J_sum']:.3f} ({' / '.join(f'{d:.2f}' for d in v['durations_s'])} s); "
                f"J_multi / sum = {v['ratio_multi_over_sum']:.3f}"
            )
        print(f"paper: 39.17 / 58.23 = {c['paper']['ratio']:.3f}")
    if "temporal" in summary:
        t = summary["temporal"]
        print(
            f"temporal: J {t['J_fixed_durations']:.3f} -> {t['J_optimised_durations']:.3f}; durations "
            f"{np.round(t['durations_initial_s'], 3).tolist()} -> {np.round(t['durations_optimised_s'], 3).tolist()} s"
            + (
                f"; regridded J {t['J_after_regrid']:.3f}"
                if t["J_after_regrid"] is not None
                else ""
            )
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation plan`` (``--seed``/``--out``/``--overwrite`` come from the CLI)."""
    models = literal_choices(ModelName)
    parser.add_argument(
        "--plan-model",
        choices=models,
        default=PlanConfig.plan_model,
        help="model to plan with: the plant's own (true, the oracle) or the nominal one",
    )
    add_plant_argument(parser, "the plant to execute on")
    parser.add_argument(
        "--task",
        choices=(*literal_choices(Task), *BRACHIATION_TASKS),
        default=PlanConfig.task,
        help="what to plan (default multi); brachiation-N: the lone brachiation of phase N",
    )
    parser.add_argument(
        "--phase",
        type=int,
        default=None,
        help="brachiation phase index for --task brachiation (default 1)",
    )
    parser.add_argument(
        "--mass-change",
        type=float,
        default=None,
        help=f"Δm of link 1 [kg], shorthand for --plant '{{\"mass_change\": KG}}' (default: "
        f"the plant's; Table 1's true plant is {DEFAULT_MASS_CHANGE:g})",
    )
    parser.add_argument("--no-temporal", action="store_true", help="keep the initial durations")
    parser.add_argument(
        "--starts",
        type=int,
        default=PlanConfig.starts,
        help=f"initial command sequences per phase problem (default {PlanConfig.starts})",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes for the multi-start and duration search (default: one per core)",
    )
    parser.add_argument(
        "--no-reseat",
        action="store_true",
        help="grasps only re-label the state (no re-seating onto the bar) in the env and the plan",
    )


def from_args(args: argparse.Namespace) -> PlanConfig:
    """The config of the parsed arguments (``ValueError`` if invalid)."""
    task, phase = split_task(args.task, args.phase)
    config = PlanConfig(
        settings=TaskSettings(reseat=not args.no_reseat),
        env_kwargs={"reseat": not args.no_reseat},
        task=task,  # type: ignore[arg-type]  # checked by PlanConfig
        plan_model=args.plan_model,
        plant="true" if args.plant is None else args.plant,
        mass_change=args.mass_change,
        temporal=not args.no_temporal,
        seed=args.seed,
        phase=phase,
        starts=args.starts,
        workers=args.workers,
    )
    warn_deprecated_task(args.task, "plan")
    return config


def run(config: PlanConfig, out: Path) -> PlanOutcome:
    """The command's entry point (:func:`run_plan`)."""
    return run_plan(config, out)
