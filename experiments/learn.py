"""``brachiation learn``: one iLQG-LD run (Algorithm 2) on the true plant, per phase.

Writes into ``OUT``: ``results.json`` (config, phases, ``final_distance_m``, ``final_nmse``,
``episodes``), ``trajectory.npz`` (the final executed rollout: ``t, x, u, phase``), the LWPR
models ``lwpr_phase{j}.npz`` and the saved agent ``agent/`` (:class:`ILQGLDAgent`), and
``learning.png`` (error and nMSE per episode).

``episodes`` has one record per true-plant episode (one ``reset``), in order: ``kind``
("pre-training" / "ilqg-ld"), ``phase``, ``env_steps``, ``final_distance_m`` (per phase:
``{phase: distance}``), ``nmse`` (per phase: one-step prediction nMSE on the episode before
training, and the nMSE on the true optimum after it), ``J`` and ``J_terms`` (planned),
``switching_times_s``, ``receptive_fields`` per model and ``wall_time_s``. The final rollout is
the best iLQG-LD episode's law run once more on the (deterministic) env; it is not counted.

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
    ILQGLDAgent,
    LearningSettings,
    TrueOptimum,
    true_optimum,
    true_optimum_nmse,
)
from brachiation_env.constants import DEFAULT_MASS_CHANGE, ENV_ID
from brachiation_env.hybrid import DEFAULT_BARS, task_phases

from .records import write_json, write_npz

__all__ = ["HELP", "LEARN_TASKS", "LearnConfig", "add_arguments", "from_args", "run", "run_learn"]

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
        mass_change: Δm of the true plant [kg].
        seed: Seed of the noise and the artificial targets.
        settings: The recipe's knobs (:class:`LearningSettings`).
        evaluate: Record the nMSE on the true optimum (plans once on the true model; evaluation only).
        progress: Show a progress bar.
    """

    task: str = "brachiation-1"
    mass_change: float = DEFAULT_MASS_CHANGE
    seed: int = 0
    settings: LearningSettings = field(default_factory=LearningSettings)
    evaluate: bool = True
    progress: bool = True
    plant: str = ENV_ID

    def __post_init__(self) -> None:
        if self.task not in LEARN_TASKS:
            raise ValueError(f"task must be one of {tuple(LEARN_TASKS)}, got {self.task!r}")
        if not (isinstance(self.mass_change, (int, float)) and math.isfinite(self.mass_change)):
            raise ValueError(f"mass_change must be a finite number [kg], got {self.mass_change!r}")
        if not -0.5 < float(self.mass_change) < 1.0:
            raise ValueError(f"mass_change must be in (-0.5, 1.0) kg, got {self.mass_change!r}")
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
    parser.add_argument(
        "--mass-change",
        type=float,
        default=DEFAULT_MASS_CHANGE,
        help=f"Δm of the true plant [kg] (default {DEFAULT_MASS_CHANGE:g})",
    )
    parser.add_argument(
        "--max-episodes", type=int, default=None, help="cap on iLQG-LD episodes per phase"
    )
    parser.add_argument(
        "--no-evaluate", action="store_true", help="skip the nMSE on the true optimum"
    )


def from_args(args: argparse.Namespace) -> LearnConfig:
    """The config of the parsed arguments (``ValueError`` if invalid)."""
    s = LearningSettings()
    if getattr(args, "max_episodes", None) is not None:
        if args.max_episodes < 1:
            raise ValueError(f"--max-episodes must be >= 1, got {args.max_episodes}")
        s = dataclasses.replace(s, loop=dataclasses.replace(s.loop, max_episodes=args.max_episodes))
    return LearnConfig(
        task=args.task, mass_change=args.mass_change, seed=args.seed, settings=s,
        evaluate=not args.no_evaluate,
    )  # fmt: skip


def run(config: LearnConfig, out: Path) -> dict[str, Any]:
    """The command's entry point (:func:`run_learn`)."""
    return run_learn(config, out)


def run_learn(cfg: LearnConfig, out: Path) -> dict[str, Any]:
    """Learn every phase of ``cfg.task``, write the records into ``out``; returns results.json."""
    import gymnasium as gym
    from tqdm import tqdm

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.executor import execute_plan

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bars = DEFAULT_BARS
    env = gym.make(cfg.plant, mass_change=cfg.mass_change, bars=bars)
    opts: dict[int, TrueOptimum] = {}
    if cfg.evaluate:
        for j in cfg.phases:
            opts[j] = true_optimum(j, cfg.mass_change, bars, settings=cfg.settings)
    agent = ILQGLDAgent(env, cfg.phases, cfg.settings, seed=cfg.seed)
    bar = tqdm(desc=f"iLQG-LD {cfg.task}", unit=" episode", disable=not cfg.progress)
    records: list[dict[str, Any]] = []

    def callback(e) -> None:
        bar.update(1)
        bar.set_postfix(err=f"{e.final_distance_m * 1e3:.1f}mm", refresh=False)

    specs = task_phases(bars)
    agent.learn(callback=callback, evaluate=opts)
    for j in cfg.phases:
        for e in agent.results[j].result.episodes:
            records.append(
                {
                    "index": len(records), "kind": e.kind, "phase": j, "env_steps": e.env_steps,
                    "final_distance_m": {str(j): e.final_distance_m},
                    "planned_distance_m": {str(j): e.planned_distance_m},
                    "nmse": {str(j): {"one_step": e.model_nmse, "true_optimum": e.eval_nmse}},
                    "J": e.J, "J_terms": e.J_terms, "J_env": e.J_env, "noisy": e.noisy,
                    "switching_times_s": e.info.get("switching_times_s"),
                    "receptive_fields": {str(j): e.receptive_fields},
                    "target_offset_m": e.target, "wall_time_s": e.wall_time_s,
                }
            )  # fmt: skip
    bar.close()

    phases, worst = [], 0.0
    arrays: dict[str, list[np.ndarray]] = {"t": [], "x": [], "u": [], "phase": []}
    final_nmse: dict[str, float] = {}
    t_off = 0.0
    for j in cfg.phases:
        pl = agent.results[j]
        law = agent.laws.get(j)
        executed = None
        grasped = None
        if law is not None:
            ex = execute_plan(env, law, seed=cfg.seed, options={"phase": j})
            executed = ex.grasps[0].distance if ex.grasps else None
            grasped = ex.grasps[0].success if ex.grasps else None
            arrays["t"].append(ex.t + t_off)
            arrays["x"].append(ex.x)
            arrays["u"].append(ex.u)
            arrays["phase"].append(ex.phase + j)
            t_off = float(arrays["t"][-1][-1])
        worst = max(worst, math.inf if executed is None else executed)
        if j in opts:
            final_nmse[str(j)] = true_optimum_nmse(pl.composite, opts[j])
        best = pl.result.best
        phases.append(
            {
                "phase": j, "kind": specs[j].kind, "subsystem": specs[j].subsystem,
                "bar_interval_m": specs[j].interval,
                "planned_final_distance_m": None if best is None else best.predicted_error,
                "executed_final_distance_m": executed, "grasped": grasped,
                # None: Algorithm 2 runs no nominal real-target plan (`brachiation plan` does)
                "nominal_plan_distance_m": None,
                "true_optimum_distance_m": opts[j].distance_m if j in opts else None,
                "ilqgld_episodes": pl.result.n_ilqgld, "converged": pl.result.converged,
                "stop_reason": pl.result.reason, "env_steps": pl.result.env_steps,
                "receptive_fields": [int(k) for k in pl.composite.residual.num_rfs],
                "cost_J": None if best is None else best.cost,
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
            "task": cfg.task, "mass_change": cfg.mass_change, "plant": cfg.plant,
            "seed": cfg.seed, "version": _version(),
            "settings": dataclasses.asdict(cfg.settings), "evaluate": cfg.evaluate,
        },
        "phases": phases,
        "final_distance_m": worst,
        "final_nmse": final_nmse,
        "env_steps": int(sum(r["env_steps"] for r in records)),
        "episodes": records,
        "wall_time_s": time.perf_counter() - t0,
    }  # fmt: skip
    write_json(out / "results.json", summary)
    try:
        _figure(records, out / "learning.png")
    except Exception as exc:  # pragma: no cover - figures are optional
        print(f"warning: figure not written: {exc}")
    for p in phases:
        dist: float | None = p["executed_final_distance_m"]  # type: ignore[assignment]
        print(
            f"phase {p['phase']} ({p['kind']}): {p['ilqgld_episodes']} iLQG-LD episodes, "
            f"{p['env_steps']} env steps, final distance "
            f"{'-' if dist is None else f'{dist * 1e3:.2f} mm'}"
            + (f", nMSE {final_nmse[str(p['phase'])]:.2e}" if str(p["phase"]) in final_nmse else "")
        )
    return summary


def _figure(records: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for j in sorted({r["phase"] for r in records}):
        rs = [r for r in records if r["phase"] == j]
        idx = np.arange(len(rs))
        d = np.array([r["final_distance_m"][str(j)] for r in rs]) * 1e3
        ax[0].semilogy(idx, d, ".-", label=f"phase {j}")
        n = np.array([r["nmse"][str(j)]["true_optimum"] for r in rs], dtype=float)
        ok = np.isfinite(n)
        ax[1].semilogy(idx[ok], n[ok], "o-", label=f"phase {j}")
    ax[0].axhline(40, color="grey", lw=0.8, ls="--")
    ax[0].set(xlabel="episode", ylabel="final gripper distance [mm]")
    ax[1].set(xlabel="episode", ylabel="nMSE on the true optimum")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
