"""``brachiation learn``: one iLQG-LD run (Algorithm 2) on the true plant.

``--task swing-up|brachiation-1|brachiation-2`` learns that phase on its own (its own
horizon). ``--task multi`` learns each phase on its own at the movement's horizons, then plans
the whole movement on the learned models (temporal optimisation) and continues iLQG-LD on the
movement until every grasp holds (:mod:`agents.brachiation.movement`).

Writes into ``OUT``: ``results.json`` (config, phases, ``final_distance_m``, ``final_nmse``
(the joint-acceleration rows, the paper's outputs; ``final_nmse_servo_rows`` the servo rows),
``movement``, ``episodes``), ``trajectory.npz`` (the final executed rollout: ``t, x, u,
phase``), the LWPR models ``lwpr_phase{j}.npz``, the saved agent ``agent/``
(:class:`ILQGLDAgent`) and the figures of :mod:`experiments.learn_plots`: ``learning.png``
(Fig. 4), ``phase{j}.png`` (Figs. 5/7) and, for ``multi``, ``movement.png`` (Fig. 6) and
``movement.gif``.

``episodes`` has one record per true-plant episode (one ``reset``), in order: ``kind``
("pre-training" / "ilqg-ld" / "fallback" / "multi-phase"; a fallback episode is the nominal
plan run once after a phase that missed the 2-mm goal, ``fell_back`` per phase: it beat the
learned laws and is the phase's law), ``phase`` (``null`` for a multi-phase episode),
``env_steps``, ``final_distance_m`` (per phase: ``{phase: distance}``, ``null`` for a phase the
run did not reach), ``nmse`` (per phase: one-step prediction nMSE on the episode before
training, and the nMSE on the true optimum after it), ``J`` and ``J_terms`` (planned),
``J_env`` (executed), ``switching_times_s``, ``receptive_fields`` per model and
``wall_time_s``. The final rollout is the best law run once more on the (deterministic) env;
it is not counted. The figures' reference — the nominal-model plan of each phase run once on
the true plant — is not learned from and is counted apart (``reference_env_steps``).

Command-module contract of :mod:`experiments.cli`: ``HELP``, :func:`add_arguments`,
:func:`from_args`, :func:`run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from agents.brachiation.learning import (
    RECIPES,
    SERVO_ROWS,
    BrachiationInterface,
    BrachiationPlanner,
    ILQGLDAgent,
    LearningSettings,
    TrueOptimum,
    true_optimum,
    true_optimum_nmse,
)
from agents.brachiation.movement import MovementSettings
from agents.control.feedback import FeedbackPlan
from agents.learning.ilqgld import run_episode
from brachiation_env.constants import DEFAULT_MASS_CHANGE, ENV_ID
from brachiation_env.hybrid import DEFAULT_BARS, task_phases
from brachiation_env.plant import PLANT_BASES, Plant, resolve_plant

from .options import add_plant_argument
from .records import write_json, write_npz

__all__ = ["HELP", "LEARN_TASKS", "LearnConfig", "add_arguments", "from_args", "run", "run_learn"]

#: Largest ``--max-episodes``: each episode is a plan and a rollout (seconds to a minute), and
#: the loop stops at its goal long before (docs/learning.md).
MAX_EPISODES = 1000
HELP = "iLQG-LD: learn the plant's dynamics through the env and re-plan (Algorithm 2)"

#: Tasks of ``brachiation learn`` and the phases each learns.
LEARN_TASKS: dict[str, tuple[int, ...]] = {
    "swing-up": (0,),
    "brachiation-1": (1,),
    "brachiation-2": (2,),
    "multi": (0, 1, 2),
}


def _version() -> str:
    try:
        return version("brachiation")
    except PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown"


@dataclass(frozen=True)
class LearnConfig:
    """One ``brachiation learn`` run.

    Attributes:
        task: One of :data:`LEARN_TASKS`.
        mass_change: Δm of the true plant [kg], shorthand for ``plant={"mass_change": Δm}``
            (``None``: the plant as given).
        seed: Seed of the noise and the artificial targets.
        settings: The recipe's knobs (:class:`LearningSettings`).
        evaluate: Record the nMSE on the true optimum (plans once on the true model; evaluation only).
        progress: Show a progress bar.
        plant: The plant learned on (:class:`brachiation_env.plant.Plant`, or anything
            :func:`brachiation_env.plant.resolve_plant` takes; resolved on construction).
        env_id: Env id the plant runs in.
        movement: Knobs of the multi-phase continuation (task ``multi`` only).
        figures: Write the figures (and run the nominal reference episodes they show).
    """

    task: str = "brachiation-1"
    mass_change: float | None = None
    seed: int = 0
    settings: LearningSettings = field(default_factory=LearningSettings)
    evaluate: bool = True
    progress: bool = True
    plant: Any = "true"
    env_id: str = ENV_ID
    movement: MovementSettings = field(default_factory=MovementSettings)
    figures: bool = True

    def __post_init__(self) -> None:
        if self.task not in LEARN_TASKS:
            raise ValueError(f"task must be one of {tuple(LEARN_TASKS)}, got {self.task!r}")
        if self.mass_change is not None:
            dm = self.mass_change
            if not (isinstance(dm, (int, float)) and math.isfinite(dm)):
                raise ValueError(f"mass_change must be a finite number [kg], got {dm!r}")
            if not -0.5 < float(dm) < 1.0:
                raise ValueError(f"mass_change must be in (-0.5, 1.0) kg, got {dm!r}")
            if not (isinstance(self.plant, str) and self.plant in PLANT_BASES):
                raise ValueError("give either mass_change or a plant spec, not both")
            object.__setattr__(self, "plant", Plant.true(float(dm)))
        object.__setattr__(self, "plant", resolve_plant(self.plant))
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, (int, np.integer))
            or self.seed < 0
        ):
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")

    @property
    def phases(self) -> tuple[int, ...]:
        """Task phases learned."""
        return LEARN_TASKS[self.task]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation learn`` (``--seed``/``--out``/``--overwrite`` are the CLI's)."""
    parser.add_argument(
        "--task", choices=tuple(LEARN_TASKS), default="brachiation-1", help="what to learn"
    )
    add_plant_argument(parser, "the plant learned on")
    parser.add_argument(
        "--mass-change",
        type=float,
        default=None,
        help=f"Δm of link 1 [kg], shorthand for --plant '{{\"mass_change\": KG}}' (default: "
        f"the plant's; Table 1's true plant is {DEFAULT_MASS_CHANGE:g})",
    )
    parser.add_argument(
        "--recipe", choices=tuple(RECIPES), default="paper",
        help="paper: Algorithm 2 with its pre-training (5 targets x 11 runs; the reproduction "
        "default); lean: no pre-training (the same goal in ~5 %% of the true-plant steps, "
        "docs/learning.md); servo-loads: the paper's with the servo loads among the servo "
        "model's inputs (a candidate, docs/plant.md); servo-loads-ridge: that with a ridge "
        "prior on the servo model (a candidate)",
    )  # fmt: skip
    parser.add_argument(
        "--max-episodes", type=int, default=None, help="cap on iLQG-LD episodes per phase"
    )
    parser.add_argument(
        "--no-evaluate", action="store_true", help="skip the nMSE on the true optimum"
    )
    parser.add_argument(
        "--trust-weight",
        type=float,
        default=None,
        help="initial weight ρ of the trust region between episodes (0: off, else within the "
        "recipe's trust_bounds, [1, 1000]; default: LearningSettings.loop.trust_weight, 1)",
    )
    parser.add_argument(
        "--cold-restarts", action="store_true",
        help="also re-plan every iLQG-LD episode from the cold guesses and keep the cheaper "
        "plan (LearningSettings.cold_restarts; by default only where the re-plan and the plan it "
        "started from both miss by more than ε_T on their models; docs/plant.md)",
    )  # fmt: skip


def from_args(args: argparse.Namespace) -> LearnConfig:
    """The config of the parsed arguments (``ValueError`` if invalid)."""
    s = RECIPES[getattr(args, "recipe", "paper")]()
    if getattr(args, "max_episodes", None) is not None:
        if not 1 <= args.max_episodes <= MAX_EPISODES:
            raise ValueError(
                f"--max-episodes must be in [1, {MAX_EPISODES}], got {args.max_episodes}"
            )
        s = dataclasses.replace(s, loop=dataclasses.replace(s.loop, max_episodes=args.max_episodes))
    if getattr(args, "trust_weight", None) is not None:
        try:  # ILQGLDSettings checks it (finite, 0 or within its trust_bounds)
            loop = dataclasses.replace(s.loop, trust_weight=args.trust_weight)
        except ValueError as e:
            raise ValueError(f"--trust-weight: {e}") from None
        s = dataclasses.replace(s, loop=loop)
    if getattr(args, "cold_restarts", False):
        s = dataclasses.replace(s, cold_restarts=True)
    plant = "true" if args.plant is None else args.plant
    if args.mass_change is not None and args.plant is not None:
        raise ValueError("give either --mass-change or --plant, not both")
    return LearnConfig(
        task=args.task, mass_change=args.mass_change, seed=args.seed, settings=s,
        evaluate=not args.no_evaluate, plant=plant,
    )  # fmt: skip


def run(config: LearnConfig, out: Path) -> dict[str, Any]:
    """The command's entry point (:func:`run_learn`)."""
    return run_learn(config, out)


def _nominal_references(env: Any, agent: ILQGLDAgent, cfg: LearnConfig) -> dict[int, Any]:
    """Per phase, the nominal-model plan run once on the true plant (Figs. 5 and 7).

    Algorithm 2 never runs the nominal real-target plan on the plant; these reference
    episodes (after learning, on the deterministic env) are for the figures only, are not
    learned from and are counted apart (``reference_env_steps``). The plan is the one the
    recipe warm-started from (planned again only with ``warm_from_nominal`` off).
    """
    refs = {}
    for j in cfg.phases:
        planned = agent.results[j].nominal
        if planned is None:
            planner = BrachiationPlanner(
                j, agent.bars, agent.task, cfg.settings, n_steps=agent.horizon(j)
            )
            planned = planner.nominal_plan()
        refs[j] = run_episode(
            env, planned, BrachiationInterface(env, j, cfg.settings.command_history)
        )
    return refs


def _phase_records(agent: ILQGLDAgent) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for j in agent.phases:
        for e in agent.results[j].result.episodes:
            records.append(
                {
                    "index": len(records), "kind": e.kind, "phase": j, "env_steps": e.env_steps,
                    "final_distance_m": {str(j): e.final_distance_m},
                    "planned_distance_m": {str(j): e.planned_distance_m},
                    "nmse": {str(j): {"one_step": e.model_nmse, "true_optimum": e.eval_nmse}},
                    "J": e.J, "J_terms": e.J_terms, "J_env": e.J_env, "noisy": e.noisy,
                    "switching_times_s": e.info.get("switching_times_s"),
                    "cold_restart": e.info.get("cold_restart"),
                    "cold_won": e.info.get("cold_won"),
                    "receptive_fields": {str(j): e.receptive_fields},
                    "target_offset_m": e.target, "wall_time_s": e.wall_time_s,
                }
            )  # fmt: skip
    return records


def _movement_records(agent: ILQGLDAgent, start: int) -> list[dict[str, Any]]:
    ml = agent.movement_result
    if ml is None:
        return []
    keys = [str(j) for j in agent.phases]
    return [
        {
            "index": start + i,
            "kind": "multi-phase",
            "phase": None,
            "env_steps": e.env_steps,
            "final_distance_m": dict(zip(keys, e.final_distance_m, strict=True)),
            "grasped": dict(zip(keys, e.grasped, strict=True)),
            "planned_distance_m": dict(zip(keys, e.planned_distance_m, strict=True)),
            "nmse": {
                k: {"one_step": a, "true_optimum": b}
                for k, a, b in zip(keys, e.model_nmse, e.eval_nmse, strict=True)
            },
            "J": e.J,
            "J_terms": e.J_terms,
            "J_env": e.J_env,
            "noisy": False,
            "durations_s": e.durations_s,
            "switching_times_s": e.switching_times_s,
            "receptive_fields": dict(zip(keys, e.receptive_fields, strict=True)),
            "wall_time_s": e.wall_time_s,
        }  # fmt: skip
        for i, e in enumerate(ml.episodes)
    ]


def _movement_summary(agent: ILQGLDAgent, execution: Any) -> dict[str, Any] | None:
    """Fig. 6's numbers: J of the movement on the learned models vs Σ of the per-phase optima."""
    ml = agent.movement_result
    if ml is None:
        return None
    inits = ml.single_costs
    first, best = ml.first.result, ml.best.result
    return {
        "J_multi_first": first.cost, "J_multi": best.cost, "J_multi_terms": dict(best.cost_terms),
        "J_phase_inits": inits, "J_multi_env": execution.cost,
        "durations_first_s": [float(n * dt) for n, dt in zip(first.problem.n_steps, first.dt, strict=True)],
        "durations_s": [float(n * dt) for n, dt in zip(best.problem.n_steps, best.dt, strict=True)],
        "episodes": len(ml.episodes), "env_steps": ml.env_steps, "converged": ml.converged,
        "stop_reason": ml.reason, "grasp_distances_m": [g.distance for g in execution.grasps],
        "completed": execution.completed, "wall_time_s": ml.wall_time_s,
        "note": "J_phase_inits: each phase's own optimum on its learned model at the "
        "movement's horizons (from its nominal start; the movement's initialisation, paper "
        "Sect. 4.2) -- not the fair comparison, which `reproduce` makes against the phases "
        "learned on their own horizons. J_multi: the movement on the learned models with "
        "temporal optimisation; J_multi_env: its executed cost on the true plant.",
    }  # fmt: skip


def run_learn(cfg: LearnConfig, out: Path) -> dict[str, Any]:
    """Learn every phase of ``cfg.task`` (and the movement for ``multi``); write the records."""
    import gymnasium as gym
    from tqdm import tqdm

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.executor import execute_plan

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bars = DEFAULT_BARS
    env = gym.make(cfg.env_id, plant=cfg.plant, bars=bars)
    movement = cfg.movement if cfg.task == "multi" else None
    agent = ILQGLDAgent(env, cfg.phases, cfg.settings, seed=cfg.seed, movement=movement)
    opts: dict[int, TrueOptimum] = {}
    if cfg.evaluate:
        for j in cfg.phases:
            opts[j] = true_optimum(
                j, cfg.plant, bars, settings=cfg.settings, n_steps=agent.horizon(j)
            )
    bar = tqdm(desc=f"iLQG-LD {cfg.task}", unit=" episode", disable=not cfg.progress)

    def callback(e) -> None:
        bar.update(1)
        bar.set_postfix(err=f"{e.final_distance_m * 1e3:.1f}mm", refresh=False)

    def movement_callback(e) -> None:
        bar.update(1)
        bar.set_postfix(movement=f"{e.worst * 1e3:.1f}mm", refresh=False)

    specs = task_phases(bars)
    try:  # closed before the CLI's one line on an interrupt, not when the process ends
        agent.learn(callback=callback, evaluate=opts, movement_callback=movement_callback)
    finally:
        bar.close()
    refs = _nominal_references(env, agent, cfg) if cfg.figures else {}
    records = _phase_records(agent)
    records += _movement_records(agent, len(records))

    # the final rollout: the best law run once more on the (deterministic) env, not counted
    arrays: dict[str, list[np.ndarray]] = {"t": [], "x": [], "u": [], "phase": []}
    executed: dict[int, tuple[float | None, bool | None]] = {}
    movement_ex = None
    if agent.movement_result is not None:
        law = FeedbackPlan.from_result(agent.movement_result.best.result)
        movement_ex = execute_plan(env, law, seed=cfg.seed, options={"phase": 0})
        for g in movement_ex.grasps:
            executed[g.phase] = (g.distance, g.success)
        for k, v in (("t", movement_ex.t), ("x", movement_ex.x[:, :8]), ("u", movement_ex.u),
                     ("phase", movement_ex.phase)):  # fmt: skip
            arrays[k].append(v)
    else:
        t_off = 0.0
        for j in cfg.phases:
            law = agent.laws.get(j)
            if law is None:
                continue
            ex = execute_plan(env, law, seed=cfg.seed, options={"phase": j})
            executed[j] = (
                (ex.grasps[0].distance, ex.grasps[0].success) if ex.grasps else (None, None)
            )
            arrays["t"].append(ex.t + t_off)
            arrays["x"].append(ex.x[:, :8])
            arrays["u"].append(ex.u)
            arrays["phase"].append(ex.phase + j)
            t_off = float(arrays["t"][-1][-1])

    phases, worst = [], 0.0
    final_nmse: dict[str, float] = {}  # the joint-acceleration rows (the paper's outputs)
    final_nmse_servo: dict[str, float] = {}
    for j in cfg.phases:
        pl = agent.results[j]
        dist, grasped = executed.get(j, (None, None))
        worst = max(worst, math.inf if dist is None else dist)
        if j in opts:
            final_nmse[str(j)] = true_optimum_nmse(pl.composite, opts[j])
            final_nmse_servo[str(j)] = true_optimum_nmse(pl.composite, opts[j], SERVO_ROWS)
        best = pl.result.best
        phases.append(
            {
                "phase": j, "kind": specs[j].kind, "subsystem": specs[j].subsystem,
                "bar_interval_m": specs[j].interval, "n_steps": agent.horizon(j),
                "planned_final_distance_m": None if best is None else best.predicted_error,
                "executed_final_distance_m": dist, "grasped": grasped,
                "phase_alone_final_distance_m": pl.result.best_error,
                "nominal_plan_distance_m": refs[j].error if j in refs else None,
                "true_optimum_distance_m": opts[j].distance_m if j in opts else None,
                "ilqgld_episodes": pl.result.n_ilqgld, "converged": pl.result.converged,
                "stop_reason": pl.result.reason, "fell_back": pl.result.fell_back,
                "env_steps": pl.result.env_steps,
                "receptive_fields": [int(k) for k in pl.composite.residual.num_rfs],
                "cost_J": None if best is None else best.cost,
                "executed_cost_J": None if pl.result.best_data is None else -pl.result.best_data.reward,
                "duration_s": None if best is None else best.n_steps * best.dt,
                "wall_time_s": pl.wall_time_s,
            }
        )  # fmt: skip
        pl.composite.residual.save(out / f"lwpr_phase{j}.npz")
    agent.save(out / "agent")
    if arrays["t"]:
        write_npz(out / "trajectory.npz", **{k: np.concatenate(v) for k, v in arrays.items()})
    summary = {
        "config": {
            "task": cfg.task, "mass_change": cfg.mass_change, "env_id": cfg.env_id,
            "plant_spec": cfg.plant.spec(),
            "seed": cfg.seed, "version": _version(),
            "settings": dataclasses.asdict(cfg.settings), "evaluate": cfg.evaluate,
            "movement_settings": None if movement is None else dataclasses.asdict(movement),
        },
        "phases": phases,
        "final_distance_m": worst,
        "final_nmse": final_nmse,
        "final_nmse_servo_rows": final_nmse_servo,
        "movement": None if movement_ex is None else _movement_summary(agent, movement_ex),
        "env_steps": int(sum(r["env_steps"] for r in records)),
        "reference_env_steps": int(sum(r.env_steps for r in refs.values())),
        "episodes": records,
        "wall_time_s": time.perf_counter() - t0,
    }  # fmt: skip
    write_json(out / "results.json", summary)
    if cfg.figures:
        _figures(cfg, agent, refs, records, movement_ex, out)
    _print(phases, final_nmse, summary["movement"])
    return summary


def _figures(cfg, agent, refs, records, movement_ex, out: Path) -> None:
    from . import learn_plots

    label = _plant_label(cfg)

    learn_plots.learning_curves(records, out / "learning.png")
    for j in cfg.phases:
        res = agent.results[j].result
        eps = [e.trajectory for e in res.episodes if e.trajectory is not None]
        final = None if res.best_data is None else res.best_data.x
        learn_plots.phase_portraits(
            j, refs[j].x if j in refs else None, eps, final,
            None if res.best is None else res.best.law.x[0], out / f"phase{j}.png",
            f"phase {j}: {label} — nominal plan vs iLQG-LD on the true plant",
        )  # fmt: skip
    if movement_ex is not None and agent.movement_result is not None:
        res = agent.movement_result.best.result
        params = cfg.plant.params
        learn_plots.movement_figure(
            res.x, res.dt, movement_ex, agent.bars, params, out / "movement.png",
            "multi-phase movement: planned on the learned models vs executed on the true plant",
        )  # fmt: skip
        learn_plots.movement_gif(movement_ex, agent.bars, params, out / "movement.gif")


def _plant_label(cfg: LearnConfig) -> str:
    """A short name of the plant for figure titles."""
    if cfg.mass_change is not None:
        return f"Δm = {cfg.mass_change:+.2f} kg"
    if cfg.plant == Plant.true():
        return "Δm = -0.15 kg"
    return "plant spec"


def _print(phases, final_nmse, movement) -> None:
    for p in phases:
        dist = p["executed_final_distance_m"]
        print(
            f"phase {p['phase']} ({p['kind']}): {p['ilqgld_episodes']} iLQG-LD episodes, "
            f"{p['env_steps']} env steps, final distance "
            f"{'-' if dist is None else f'{dist * 1e3:.2f} mm'}"
            + (f", nMSE {final_nmse[str(p['phase'])]:.2e}" if str(p["phase"]) in final_nmse else "")
            + (" (no learned law beat the nominal plan: kept it)" if p.get("fell_back") else "")
        )
    if movement is not None:
        print(
            f"movement on the learned models: {movement['episodes']} multi-phase episodes, "
            f"grasps {', '.join(f'{1e3 * d:.2f} mm' for d in movement['grasp_distances_m'])}, "
            f"J = {movement['J_multi']:.3f} planned, {movement['J_multi_env']:.3f} executed"
        )
