"""The planning recipe: regridding, multi-start, and the paper's multi-phase results (slow)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env  # noqa: F401
from agents.brachiation.executor import execute_plan
from agents.brachiation.planning import final_distances, plan_multi, regrid
from agents.brachiation.problem import (
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_kinds,
)
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import ILQRSettings, solve
from brachiation_env.params import true_params


def test_regrid_rounds_durations_and_resamples():
    problem = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=30, brachiation_steps=20)
    )
    scaled = problem.with_dts([0.0113, 0.0097, 0.01])  # 0.339 s, 0.194 s, 0.2 s
    u = [np.arange(n, dtype=float)[:, None].repeat(2, axis=1) for n in scaled.n_steps]

    class R:
        pass

    r = R()
    r.u = u
    grid, ug = regrid(scaled, r, 0.01)
    assert grid.n_steps == (34, 19, 20)
    np.testing.assert_allclose(grid.dts, 0.01)
    # knot k of the new grid takes the old knot containing its midpoint (k + 0.5) * 0.01
    np.testing.assert_array_equal(
        ug[0][:, 0], np.minimum(((np.arange(34) + 0.5) * 0.01 / 0.0113).astype(int), 29)
    )
    np.testing.assert_array_equal(ug[2], u[2])


def test_final_distances_match_gripper_positions():
    problem = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=20, brachiation_steps=10)
    )
    res = solve(
        problem,
        initial_controls(problem, phase_kinds("multi")),
        ILQRSettings(max_iter=1, warn=False),
    )
    d = final_distances(problem, res)
    assert len(d) == 3 and all(0.0 < v < 2.0 for v in d)


@pytest.mark.slow
def test_multi_phase_exact_model_reaches_every_bar():
    """Plan on the true model, execute on the true env: every bar within 0.002 m (the paper's
    number), J_multi below the sum of the individually optimised phases, and temporal
    optimisation not worse than the fixed durations. ~35 s."""
    plan = plan_multi(true_params())
    env = gym.make("brachiation_env/VSABrachiator-v0")
    ex = execute_plan(
        env, FeedbackPlan.from_result(plan.result, plan.problem.u_min, plan.problem.u_max)
    )
    assert ex.completed
    assert max(ex.final_distances()) <= 0.002
    assert plan.result.cost < sum(r.cost for r in plan.single_results)
    assert plan.temporal.result.cost <= plan.temporal.initial_result.cost
    assert max(plan.distances) <= 0.002
    assert ex.cost == pytest.approx(plan.result.cost, rel=0.02)
