"""Beyond the paper: iLQG-LD against other discrepancies than the mass change (docs/plant.md).

For each kind of discrepancy the paper names (and the mass change it measures), at three
magnitudes, one phase is run three ways on the same plant: the nominal-model plan (the
paper's starting point), the plan on the plant's own rigid-body model (the oracle, the
ceiling), and iLQG-LD with the one recipe of :class:`agents.brachiation.recipe.LearningSettings`
(same settings for every plant). Each row: the three grasp misses, iLQG-LD's episodes to
ε_T and to the 2-mm goal, its env steps and its nMSE on the oracle's trajectory.

``python -m experiments.discrepancies --task brachiation-1 --out runs/disc`` writes
``results.json`` (one record per row, with the resolved ``plant_spec``) and ``table.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

#: Kind -> (small, the paper's scale, large) plant specs, each on the nominal model. The
#: "paper's scale" of the kinds the paper only names is the size at which the nominal plan
#: misses by tens of mm on the first brachiation (the mass change's 57 mm).
KINDS: dict[str, tuple[dict[str, Any], dict[str, Any], dict[str, Any]]] = {
    "mass": ({"mass_change": -0.05}, {"mass_change": -0.15}, {"mass_change": 0.30}),
    "maccepa B": (
        {"scale": {"maccepa.lever_length": 1.1}},
        {"scale": {"maccepa.lever_length": 1.2}},
        {"scale": {"maccepa.lever_length": 1.4}},
    ),
    "servo bandwidth": (
        {"scale": {"servo.bandwidth": 0.9}},
        {"scale": {"servo.bandwidth": 0.7}},
        {"scale": {"servo.bandwidth": 0.5}},
    ),
    "servo load": (
        {"servo.load_sensitivity": [0.1, 0.4]},
        {"servo.load_sensitivity": [0.5, 2.0]},
        {"servo.load_sensitivity": [2.0, 8.0]},
    ),
    "viscous damping": (
        {"scale": {"link1.damping": 1.25, "link2.damping": 1.25}},
        {"scale": {"link1.damping": 1.5, "link2.damping": 1.5}},
        {"scale": {"link1.damping": 2.0, "link2.damping": 2.0}},
    ),
    "coulomb friction": (
        {"link1.coulomb": 0.005, "link2.coulomb": 0.005},
        {"link1.coulomb": 0.02, "link2.coulomb": 0.02},
        {"link1.coulomb": 0.05, "link2.coulomb": 0.05},
    ),
    # the noise kinds on the paper's plant: learning its mass error through noisy data
    "sensor noise": (
        {"base": "true", "sensor_noise": [1e-4] * 8},
        {"base": "true", "sensor_noise": [1e-3] * 8},
        {"base": "true", "sensor_noise": [3e-3] * 8},
    ),
    "command noise": (
        {"base": "true", "command_noise": [0.01, 0.005]},
        {"base": "true", "command_noise": [0.03, 0.015]},
        {"base": "true", "command_noise": [0.1, 0.05]},
    ),
    "command delay": ({"delay_steps": 1}, {"delay_steps": 2}, {"delay_steps": 4}),
}
MAGNITUDES = ("small", "paper", "large")
TASK_PHASE = {"swing-up": 0, "brachiation-1": 1, "brachiation-2": 2}


def _first(errors: Sequence[float], bound: float) -> int | None:
    return next((i + 1 for i, e in enumerate(errors) if e <= bound), None)


def discrepancy_row(
    spec: dict[str, Any],
    phase: int,
    seed: int = 0,
    max_episodes: int | None = None,
    recipe: str = "paper",
) -> dict[str, Any]:
    """Nominal plan, oracle and iLQG-LD on the plant of ``spec`` for one phase (one row).

    ``recipe``: a named recipe of :data:`agents.brachiation.recipe.RECIPES` (default the
    shipped one, ``"paper"``). ``max_episodes`` replaces its cap on iLQG-LD episodes (8), as
    ``brachiation learn --max-episodes`` does; every other setting stays the recipe's.
    """
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.learning import (
        SERVO_ROWS,
        BrachiationInterface,
        BrachiationPlanner,
        ILQGLDAgent,
        oracle_plan,
        true_optimum,
        true_optimum_nmse,
    )
    from agents.learning.ilqgld import run_episode
    from brachiation_env.constants import ENV_ID
    from brachiation_env.plant import Plant

    t0 = time.perf_counter()
    plant = Plant.from_spec(spec)
    from agents.brachiation.recipe import RECIPES

    s = RECIPES[recipe]()
    if max_episodes is not None:
        s = dataclasses.replace(s, loop=dataclasses.replace(s.loop, max_episodes=max_episodes))
    env = gym.make(ENV_ID, plant=plant)
    agent = ILQGLDAgent(env, (phase,), s, seed=seed)
    n = agent.horizon(phase)
    planner = BrachiationPlanner(phase, agent.bars, agent.task, s, n_steps=n)
    iface = BrachiationInterface(env, phase, s.command_history)
    env.reset(seed=seed)  # the plant's noise from here on (reset()s without a seed continue it)
    nominal = run_episode(env, planner.nominal_plan(), iface)
    opt = true_optimum(phase, plant, agent.bars, agent.task, s, n_steps=n)
    oracle_res = oracle_plan(phase, plant, agent.bars, agent.task, s, n)
    oracle_iface = BrachiationInterface(env, phase, plant.delay_steps)
    oracle = run_episode(env, planner._planned(oracle_res), oracle_iface)
    agent.learn(evaluate={phase: opt})
    res = agent.results[phase].result
    eps = [e for e in res.episodes if e.kind == "ilqg-ld"]
    errs = [e.final_distance_m for e in eps]
    return {
        "phase": phase,
        "seed": seed,
        "plant_spec": plant.spec(),
        "nominal_miss_m": nominal.error,
        "oracle_miss_m": oracle.error,
        "oracle_planned_miss_m": opt.distance_m,
        "ilqgld_miss_m": res.best_error,
        "fell_back": res.fell_back,  # the miss is the nominal plan's fallback episode
        "ilqgld_errors_m": errs,
        "episodes": len(eps),
        "episodes_to_eps_T": _first(errs, 0.04),
        "episodes_to_goal": _first(errs, 0.002),
        "env_steps": res.env_steps,
        "max_episodes": s.loop.max_episodes,
        "recipe": recipe,
        # re-plans also made from the cold guesses (recipe.cold_restart_distance), and won
        "cold_restarts": sum(bool(e.info.get("cold_restart")) for e in eps),
        "cold_won": sum(bool(e.info.get("cold_won")) for e in eps),
        "nmse_oracle_trajectory": eps[-1].eval_nmse if eps else math.nan,
        "nmse_servo_rows": true_optimum_nmse(agent.results[phase].composite, opt, SERVO_ROWS),
        "wall_time_s": time.perf_counter() - t0,
    }


def drift_run(phase: int = 1, seed: int = 0, episodes: int = 20) -> dict[str, Any]:
    """iLQG-LD on a plant that drifts between its episodes (LWPR's forgetting follows it).

    The loop of :func:`agents.brachiation.learning.learn_drifting`: iLQG-LD episode k
    (1, 2, ...) runs on drift episode k − 1's plant, for ``episodes`` episodes whatever their
    errors (the recipe otherwise: same settings as every plant). Each row k reports the
    plant of drift episode k and, at three rows, the miss of the plan on that plant's own
    model (the oracle), i.e. one drift step ahead of the plant episode k ran on.
    """
    import dataclasses

    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.learning import (
        BrachiationInterface,
        BrachiationPlanner,
        LearningSettings,
        learn_drifting,
        oracle_plan,
    )
    from agents.brachiation.robustness import DRIFT_SPEC
    from agents.learning.ilqgld import run_episode
    from brachiation_env.constants import ENV_ID
    from brachiation_env.plant import Plant

    plant = Plant.from_spec(DRIFT_SPEC)
    s = LearningSettings()
    env = gym.make(ENV_ID, plant=plant)
    pl = learn_drifting(env, phase, settings=s, seed=seed, episodes=episodes)
    eps = [e for e in pl.result.episodes if e.kind == "ilqg-ld"]
    rows = []
    planner = BrachiationPlanner(phase, settings=s)
    for k, e in enumerate(eps, start=1):
        p_k = plant.at_episode(k)
        row = {
            "episode": k,
            "coulomb_Nm": p_k.params.robot.link1.coulomb,
            "ilqgld_miss_m": e.final_distance_m,
        }
        if k in (1, episodes // 2, episodes):
            oracle_env = gym.make(ENV_ID, plant=dataclasses.replace(p_k, drift=()))
            res = oracle_plan(phase, dataclasses.replace(p_k, drift=()), settings=s)
            row["oracle_miss_m"] = run_episode(
                oracle_env, planner._planned(res), BrachiationInterface(oracle_env, phase, 0)
            ).error
        rows.append(row)
    return {"plant_spec": plant.spec(), "episodes": rows, "env_steps": pl.result.env_steps}


def _row_job(job: tuple[str, str, int, int, int | None, str]) -> dict[str, Any]:
    """One row of the grid (a job of :func:`agents.jobs.run_jobs`).

    The job is (kind, magnitude, phase, seed, max_episodes, recipe).
    """
    kind, mag, phase, seed, max_episodes, recipe = job
    spec = KINDS[kind][MAGNITUDES.index(mag)]
    row = discrepancy_row(spec, phase, seed, max_episodes, recipe)
    return {"kind": kind, "magnitude": mag, "spec": spec, **row}


def _mm(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{1e3 * v:.2f}"


def table(rows: list[dict[str, Any]]) -> str:
    """The markdown table of the rows (misses in mm)."""
    lines = [
        "| kind | magnitude | seed | nominal plan [mm] | oracle [mm] | iLQG-LD [mm] | "
        "episodes to ε_T / 2 mm | env steps | nMSE on the oracle's trajectory: joint / servo rows |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['kind']} | {r['magnitude']} | {r['seed']} | {_mm(r['nominal_miss_m'])} | "
            f"{_mm(r['oracle_miss_m'])} | {_mm(r['ilqgld_miss_m'])}"
            f"{' (nominal law kept)' if r.get('fell_back') else ''} | "
            f"{r['episodes_to_eps_T'] or '—'} / {r['episodes_to_goal'] or '—'} | "
            f"{r['env_steps']} | {r['nmse_oracle_trajectory']:.1e} / {r['nmse_servo_rows']:.1e} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the grid (``--kinds``, ``--magnitudes``, ``--seeds``) and write the folder ``--out``."""
    from tqdm import tqdm

    from agents.brachiation.recipe import RECIPES
    from agents.jobs import JobOutcome, run_jobs

    from .learn import MAX_EPISODES
    from .options import check_workers
    from .records import check_out, run_folder, write_json

    parser = argparse.ArgumentParser(prog="python -m experiments.discrepancies")
    parser.add_argument("--task", choices=tuple(TASK_PHASE), default="brachiation-1")
    parser.add_argument("--kinds", default=",".join(KINDS), help="comma-separated kinds")
    parser.add_argument("--magnitudes", default=",".join(MAGNITUDES))
    parser.add_argument("--seeds", default="0", help="comma-separated seeds")
    parser.add_argument(
        "--workers", type=int, default=1,
        help="rows run in parallel processes (agents.jobs; each row's result is the same)",
    )  # fmt: skip
    parser.add_argument(
        "--max-episodes", type=int, default=None, metavar="N",
        help="cap on iLQG-LD episodes per row (default: the recipe's, 8)",
    )  # fmt: skip
    parser.add_argument(
        "--recipe", choices=tuple(RECIPES), default="paper",
        help="the learning recipe (agents.brachiation.recipe.RECIPES; default: the shipped one)",
    )  # fmt: skip
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument(
        "--drift",
        action="store_true",
        help="run the drift experiment (robustness.DRIFT_SPEC) instead",
    )
    args = parser.parse_args(argv)
    kinds = args.kinds.split(",")
    mags = args.magnitudes.split(",")
    bad = [k for k in kinds if k not in KINDS] + [m for m in mags if m not in MAGNITUDES]
    if bad:
        parser.error(f"unknown kind(s)/magnitude(s) {bad}; allowed {list(KINDS)}, {MAGNITUDES}")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
        check_workers(args.workers, ray_hint=False)
        if args.max_episodes is not None and not 1 <= args.max_episodes <= MAX_EPISODES:
            raise ValueError(
                f"--max-episodes must be in [1, {MAX_EPISODES}], got {args.max_episodes}"
            )
        check_out(args.out, args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    if args.drift:
        with run_folder(args.out, args.overwrite) as tmp:
            out = drift_run(TASK_PHASE[args.task], seeds[0])
            write_json(tmp / "results.json", {"task": args.task, **out})
        for r in out["episodes"]:
            print(r)
        return 0
    phase = TASK_PHASE[args.task]
    jobs = [
        (k, m, phase, s, args.max_episodes, args.recipe) for k in kinds for m in mags for s in seeds
    ]
    with run_folder(args.out, args.overwrite) as tmp:
        bar = tqdm(total=len(jobs), desc=f"discrepancies {args.task}", unit=" plant")

        def done(i: int, outcome: JobOutcome) -> None:
            bar.update(1)
            if outcome.ok:
                tqdm.write(table([outcome.result]).splitlines()[-1])
            else:
                tqdm.write(f"{jobs[i]} failed:\n{outcome.error}")

        outcomes = run_jobs(_row_job, jobs, "local", min(args.workers, len(jobs)), on_done=done)
        bar.close()
        failed = [o for o in outcomes if not o.ok]
        if failed:
            raise RuntimeError(f"{len(failed)} of {len(jobs)} rows failed:\n{failed[0].error}")
        rows = [o.result for o in outcomes]  # job order, whatever the finishing order
        write_json(tmp / "results.json", {"task": args.task, "rows": rows})
        (tmp / "table.md").write_text(table(rows))
    print(table(rows))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
