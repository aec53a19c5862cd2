"""``brachiation plan``: plan with the hybrid iLQR (+ temporal optimisation), execute on an env.

Writes ``results.json``, ``trajectory.npz``, ``phase_plot.png`` and ``stick_figure.png``.
"""

from __future__ import annotations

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
)
from agents.brachiation.problem import TASKS, TaskSettings
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import ILQRResult
from brachiation_env.hybrid import DEFAULT_BARS, task_phases
from brachiation_env.params import BrachiatorParams, nominal_params, true_params

from .records import write_json, write_npz

__all__ = ["PlanConfig", "PlanOutcome", "plan_task", "run_plan"]

MODELS = ("true", "nominal")


@dataclass(frozen=True)
class PlanConfig:
    """Configuration of one ``brachiation plan`` run."""

    task: str = "multi"  # "swing-up" | "brachiation" | "multi"
    plan_model: str = "true"  # model the planner uses
    plant: str = "true"  # env the plan runs on
    mass_change: float = -0.15  # Δm of the true plant [kg]
    temporal: bool = True  # optimise the durations (eq. 20)
    seed: int = 0
    phase: int = 1  # which brachiation for task="brachiation"
    bars: tuple[float, ...] = DEFAULT_BARS
    settings: TaskSettings = field(default_factory=TaskSettings)
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.plan_model not in MODELS or self.plant not in MODELS:
            raise ValueError(
                f"plan_model and plant must be in {MODELS}, got {self.plan_model!r}, {self.plant!r}"
            )
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.task == "brachiation" and not (1 <= self.phase < len(self.bars)):
            raise ValueError(
                f"phase must be in [1, {len(self.bars) - 1}] for a brachiation, got {self.phase!r}"
            )

    def model_params(self, which: str) -> BrachiatorParams:
        """Parameters of the ``"true"`` or ``"nominal"`` model."""
        return true_params(self.mass_change) if which == "true" else nominal_params()

    @property
    def phase_indices(self) -> list[int]:
        """Task phases covered by the plan."""
        if self.task == "multi":
            return list(range(len(self.bars)))
        return [0] if self.task == "swing-up" else [self.phase]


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
    settings = replace(cfg.planner, optimise_time=cfg.temporal)
    bar = tqdm(
        desc=f"planning {cfg.task}", unit=" iLQR it", disable=not cfg.progress, mininterval=1.0
    )

    def callback(record) -> None:
        bar.update(1)
        bar.set_postfix(J=f"{record.cost:.3f}", refresh=False)

    try:
        if cfg.task == "multi":
            return plan_multi(params, cfg.bars, cfg.settings, settings, callback)
        return plan_phase(params, cfg.phase_indices[0], cfg.bars, cfg.settings, settings, callback)
    finally:
        bar.close()


def run_plan(cfg: PlanConfig, out: Path) -> PlanOutcome:
    """Plan, execute on the chosen env and write the records and figures to ``out``."""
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
    plan_time = time.perf_counter() - t0
    problem, result = plan.problem, plan.result
    env = gym.make(
        "brachiation_env/VSABrachiator-v0",
        mass_change=cfg.mass_change if cfg.plant == "true" else 0.0,
        bars=cfg.bars,
        **cfg.env_kwargs,
    )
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
    print(f"wrote {out}/results.json, trajectory.npz, phase_plot.png, stick_figure.png")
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
        "config": asdict(cfg),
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
            "swing_up_starts_tried": plan.starts_tried,
            "status": res.message,
            "success": bool(res.success),
            "plan_wall_time_s": plan_time,
        },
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
    if plan.single_results is not None:
        costs = [float(r.cost) for r in plan.single_results]
        s = float(np.sum(costs))
        out["single_phase_costs"] = costs
        out["single_phase_distances_m"] = [
            final_distances(r.problem, r)[0] for r in plan.single_results
        ]
        out["J_sum_single_phases"] = s
        out["J_multi_over_sum_single"] = float(res.cost) / s
    return out


def write_trajectory(path: Path, outcome: PlanOutcome) -> None:
    """``trajectory.npz``: the executed rollout and the planned x̄, ū (stacked, with phase ids)."""
    ex, res = outcome.execution, outcome.result
    first = outcome.config.phase_indices[0]
    plan_t = np.concatenate([t[:-1] if j < len(res.t) - 1 else t for j, t in enumerate(res.t)])
    plan_x = np.concatenate([x[:-1] if j < len(res.x) - 1 else x for j, x in enumerate(res.x)])
    plan_phase = np.concatenate(
        [np.full(len(x) - (1 if j < len(res.x) - 1 else 0), first + j) for j, x in enumerate(res.x)]
    )
    write_npz(
        path,
        t=ex.t,
        x=ex.x,
        u=ex.u,
        phase=ex.phase + first,
        reward=ex.rewards,
        plan_t=plan_t,
        plan_x=plan_x,
        plan_u=np.concatenate(res.u),
        plan_phase=plan_phase,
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
    line = f"J = {summary['J_total']:.3f} (on the env: {'missed a bar' if je is None else f'{je:.3f}'})"
    if "J_sum_single_phases" in summary:
        line += f"; sum of single phases {summary['J_sum_single_phases']:.3f}, ratio {summary['J_multi_over_sum_single']:.3f}"
    print(line)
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
