r"""Where iLQG-LD's episodes leave their plans, and how wrong the model was before (docs/plant.md).

Learns one task on one plant with a recipe (as ``brachiation learn`` does, one phase), then
reports per iLQG-LD episode (and the fallback episode, if it ran):

* the planned miss (on the model that planned it) and the executed one;
* where the run *departs*: the first knot at which an executed joint angle is more than
  ``--threshold`` rad from the plan's (never: the run followed its plan to the end);
* the model's one-step error on each learned row (the residual's rows, e.g. q̈1, q̈2, q̈m1,
  q̈m2), before training on the episode: mean |ŷ − y| over the ``--window`` knots before the
  departure and over the knots before those, in units of the targets' std over the episode.

A run that departs after a window of large one-step errors went where the model was wrong;
one that departs after small errors is the closed loop amplifying small ones.

    python -m experiments.departures --task swing-up \
        --plant '{"servo.load_sensitivity": [0.5, 2.0]}' --recipe servo-loads-ridge --seed 1 \
        --out runs/departures

writes ``results.json``, ``table.md`` and ``departures.png`` (per episode, the largest joint
angle gap to the plan over time).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["angle_gap", "departure", "window_errors", "episode_rows", "study", "table", "main"]

#: Joint angles of the brachiator's state (q1, q2): the entries compared with the plan.
ANGLES = (0, 1)


def angle_gap(x: np.ndarray, x_plan: np.ndarray) -> np.ndarray:
    """Per knot, the largest gap between an executed and a planned joint angle [rad].

    ``x`` (N + 1, n) executed, ``x_plan`` (N + 1, n) planned, over their common length.
    """
    n = min(len(x), len(x_plan))
    return np.abs(x[:n, ANGLES] - x_plan[:n, ANGLES]).max(axis=1)


def departure(x: np.ndarray, x_plan: np.ndarray, threshold: float) -> int | None:
    """The first knot where :func:`angle_gap` exceeds ``threshold`` (``None``: never)."""
    hit = np.flatnonzero(angle_gap(x, x_plan) > threshold)
    return int(hit[0]) if hit.size else None


def window_errors(
    y: np.ndarray, y_hat: np.ndarray, k: int | None, window: int
) -> tuple[list[float] | None, list[float] | None]:
    """Mean |ŷ − y| per row over knots [k − window, k) and [0, k − window), in std of y.

    ``k``: the departure knot (``None``: the episode's end). A range with no knot gives
    ``None``.
    """
    end = len(y) if k is None else min(int(k), len(y))
    std = np.maximum(y.std(axis=0), 1e-12)
    err = np.abs(y_hat - y) / std
    w0 = max(0, end - int(window))

    def mean(a: int, b: int) -> list[float] | None:
        return [float(v) for v in err[a:b].mean(axis=0)] if b > a else None

    return mean(w0, end), mean(0, w0)


def episode_rows(episodes: Sequence[Any], threshold: float, window: int) -> list[dict[str, Any]]:
    """One row per recorded iLQG-LD or fallback episode (module doc)."""
    rows = []
    for e in episodes:
        if e.trajectory is None or e.plan_trajectory is None:
            continue
        k = departure(e.trajectory, e.plan_trajectory, threshold)
        before = earlier = None
        if e.one_step is not None:
            y, y_hat = e.one_step
            before, earlier = window_errors(y, y_hat, k, window)
        rows.append(
            {
                "episode": e.index, "kind": e.kind,
                "planned_distance_m": e.planned_distance_m, "final_distance_m": e.final_distance_m,
                "J_planned": e.J, "departs_at": k, "knots": len(e.plan_trajectory) - 1,
                "one_step_error_window": before, "one_step_error_earlier": earlier,
                "gap": angle_gap(e.trajectory, e.plan_trajectory).tolist(),
            }
        )  # fmt: skip
    return rows


def study(
    task: str, plant: Any, recipe: str, seed: int, threshold: float, window: int
) -> dict[str, Any]:
    """Learn the task on the plant with the recipe, then :func:`episode_rows`."""
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.learning import ILQGLDAgent
    from agents.brachiation.recipe import RECIPES
    from brachiation_env.constants import ENV_ID

    from .discrepancies import TASK_PHASE

    phase = TASK_PHASE[task]
    env = gym.make(ENV_ID, plant=plant)
    agent = ILQGLDAgent(env, (phase,), RECIPES[recipe](), seed=seed)
    t0 = time.perf_counter()
    agent.learn()
    res = agent.results[phase].result
    return {
        "task": task, "recipe": recipe, "seed": seed, "threshold_rad": threshold,
        "window_knots": window, "plant_spec": plant.spec(), "best_distance_m": res.best_error,
        "episodes": episode_rows(res.episodes, threshold, window),
        "wall_time_s": time.perf_counter() - t0,
    }  # fmt: skip


def _errs(v: list[float] | None) -> str:
    return "—" if v is None else " / ".join(f"{e:.2f}" for e in v)


def table(result: dict[str, Any]) -> str:
    """The markdown table of :func:`study`'s episodes."""
    lines = [
        "| episode | planned [mm] | executed [mm] | planned J | departs at knot | "
        f"one-step error, {result['window_knots']} knots before [std] | earlier [std] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["episodes"]:
        dep = "never" if r["departs_at"] is None else f"{r['departs_at']} / {r['knots']}"
        lines.append(
            f"| {r['episode']}{' (fallback)' if r['kind'] == 'fallback' else ''} | "
            f"{1e3 * r['planned_distance_m']:.2f} | {1e3 * r['final_distance_m']:.2f} | "
            f"{r['J_planned']:.2f} | {dep} | {_errs(r['one_step_error_window'])} | "
            f"{_errs(r['one_step_error_earlier'])} |"
        )
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Any) -> None:
    """Per episode, the largest joint-angle gap to the plan over time (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in result["episodes"]:
        gap = np.maximum(np.asarray(r["gap"]), 1e-9)
        label = (
            f"ep {r['episode']}{' (fallback)' if r['kind'] == 'fallback' else ''}: "
            f"planned {1e3 * r['planned_distance_m']:.1f}, executed "
            f"{1e3 * r['final_distance_m']:.1f} mm"
        )
        ax.semilogy(np.arange(len(gap)), gap, label=label, lw=1)
    ax.axhline(result["threshold_rad"], color="k", ls="--", lw=0.8)
    ax.set_xlabel("knot")
    ax.set_ylabel("max |q − q̄| [rad]")
    ax.set_title(f"{result['task']}, {result['recipe']}, seed {result['seed']}")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study and write the folder ``--out``."""
    from agents.brachiation.recipe import RECIPES

    from .discrepancies import TASK_PHASE
    from .options import add_plant_argument, check_seed
    from .records import check_out, run_folder, write_json

    parser = argparse.ArgumentParser(prog="python -m experiments.departures")
    parser.add_argument("--task", choices=tuple(TASK_PHASE), default="swing-up")
    add_plant_argument(parser)
    parser.add_argument("--recipe", choices=tuple(RECIPES), default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threshold", type=float, default=0.1, help="joint-angle gap to the plan [rad]"
    )
    parser.add_argument("--window", type=int, default=50, help="knots before the departure")
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        check_seed(args.seed)
        if not (math.isfinite(args.threshold) and args.threshold > 0):
            raise ValueError(f"--threshold must be a finite angle > 0 [rad], got {args.threshold}")
        if args.window < 1:
            raise ValueError(f"--window must be >= 1 knot, got {args.window}")
        check_out(args.out, args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    from brachiation_env.plant import resolve_plant

    plant = args.plant if args.plant is not None else resolve_plant("true")
    print(f"seed: {args.seed}")
    with run_folder(args.out, args.overwrite) as tmp:
        result = study(args.task, plant, args.recipe, args.seed, args.threshold, args.window)
        write_json(tmp / "results.json", result)
        (tmp / "table.md").write_text(table(result))
        plot(result, tmp / "departures.png")
    print(table(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
