"""Running a feedback plan on the env through reset/step: resampling, grasps, errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env  # noqa: F401
from agents.brachiation.executor import execute_plan
from agents.brachiation.problem import TaskSettings, initial_controls, phase_problem
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import ILQRSettings, solve
from brachiation_env.params import true_params

U_MIN, U_MAX = np.array([-np.pi / 2, 0.0]), np.array([np.pi / 2, np.pi / 2])


def _plan(rng, n=(5, 4), dt=(0.01, 0.02)):
    x = [rng.normal(size=(k + 1, 8)) for k in n]
    u = [rng.uniform(-0.5, 0.5, size=(k, 2)) + [0, 0.7] for k in n]
    L = [rng.normal(size=(k, 2, 8)) * 0.1 for k in n]
    return FeedbackPlan(x=x, u=u, L=L, dt=np.array(dt), u_min=U_MIN, u_max=U_MAX)


def test_command_at_knots_and_between(rng):
    plan = _plan(rng)
    x = rng.normal(size=8)
    for k in range(4):  # phase 1, dt 0.02: at knot times the law is exactly ū + L (x − x̄)
        expected = np.clip(plan.u[1][k] + plan.L[1][k] @ (x - plan.x[1][k]), U_MIN, U_MAX)
        np.testing.assert_allclose(plan.command(1, k * 0.02, x), expected, rtol=1e-14)
    # half-way: ZOH on ū and L, x̄ interpolated linearly
    xm = 0.5 * (plan.x[1][1] + plan.x[1][2])
    expected = np.clip(plan.u[1][1] + plan.L[1][1] @ (x - xm), U_MIN, U_MAX)
    np.testing.assert_allclose(plan.command(1, 0.03, x), expected, rtol=1e-12)
    # past the end: the last knot's command; no feedback: the nominal
    np.testing.assert_allclose(
        plan.command(1, 5.0, plan.x[1][-1]), np.clip(plan.u[1][-1], U_MIN, U_MAX)
    )
    np.testing.assert_allclose(
        plan.command(0, 0.0, x, feedback=False), np.clip(plan.u[0][0], U_MIN, U_MAX)
    )


def test_plan_shape_errors(rng):
    plan = _plan(rng)
    with pytest.raises(ValueError, match="one entry per phase"):
        FeedbackPlan(x=plan.x, u=plan.u[:1], L=plan.L, dt=plan.dt, u_min=U_MIN, u_max=U_MAX)
    with pytest.raises(ValueError, match="need x of shape"):
        FeedbackPlan(
            x=[plan.x[0][:-1], plan.x[1]], u=plan.u, L=plan.L, dt=plan.dt, u_min=U_MIN, u_max=U_MAX
        )


@pytest.fixture(scope="module")
def short_swing():
    """A 0.5-s swing-up plan (it cannot reach the bar; the run ends with a missed grasp)."""
    problem = phase_problem(true_params(), 0, settings=TaskSettings(swing_up_steps=50))
    result = solve(
        problem, initial_controls(problem, ["swing-up"]), ILQRSettings(max_iter=5, warn=False)
    )
    return problem, result


def test_execution_reproduces_plan_on_matching_env(short_swing):
    """Same model, same discretisation (RK4, 1 substep), same dt: the executed states equal
    the plan's x̄ and the env's cost equals the planned running cost. Tolerance 1e-6: the
    action space is float32, so commands are quantised to ~6e-8 relative on the way in."""
    problem, result = short_swing
    env = gym.make("brachiation_env/VSABrachiator-v0", substeps=1)
    ex = execute_plan(env, FeedbackPlan.from_result(result, problem.u_min, problem.u_max))
    np.testing.assert_allclose(ex.x, result.x[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(ex.u[:-1], result.u[0], rtol=0, atol=1e-6)
    assert np.all(np.isnan(ex.u[-1]))  # the grasp-instant sample starts no step
    assert len(ex.grasps) == 1 and not ex.grasps[0].success and not ex.completed
    assert ex.grasps[0].time == pytest.approx(0.5)
    running = sum(v for k, v in result.cost_terms.items() if k.startswith("phase0."))
    assert ex.cost == pytest.approx(running, rel=1e-6)  # a missed grasp adds no target cost
    assert np.all(ex.phase == 0) and len(ex.t) == 51


def test_resampling_to_a_coarser_env(short_swing):
    """A plan at Δt = 0.01 s on an env at 0.02 s: half the steps, grasp at the planned 0.5 s."""
    problem, result = short_swing
    env = gym.make("brachiation_env/VSABrachiator-v0", dt=0.02)
    ex = execute_plan(env, FeedbackPlan.from_result(result, problem.u_min, problem.u_max))
    assert (
        len(ex.u) == 26 and np.isfinite(ex.u[:-1]).all() and ex.grasps[0].time == pytest.approx(0.5)
    )


def test_noise_is_seeded(short_swing):
    problem, result = short_swing
    law = FeedbackPlan.from_result(result, problem.u_min, problem.u_max)
    runs = [
        execute_plan(
            gym.make("brachiation_env/VSABrachiator-v0"), law, command_noise=(0.1, 0.05), rng=seed
        )
        for seed in (3, 3, 4)
    ]
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    assert not np.array_equal(runs[0].u[:-1], runs[2].u[:-1])
    u = runs[0].u[:-1]
    assert np.all(u >= problem.u_min) and np.all(u <= problem.u_max)
