"""The brachiation problem builder: interfaces, derivatives, and planner cost == env cost."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from conftest import random_commands, random_states
from test_dynamics import central_diff

import brachiation_env  # noqa: F401
from agents.brachiation.problem import (
    TASKS,
    BrachiationRunningCost,
    BrachiatorDynamics,
    GraspTransition,
    GripperTargetCost,
    TaskSettings,
    build_problem,
    initial_controls,
    phase_problem,
)
from agents.control.discretisation import discrete_step
from agents.control.ilqr import rollout
from agents.control.types import Dynamics, PointCost, RunningCost, Transition
from brachiation_env import dynamics as dyn
from brachiation_env.costs import CostWeights
from brachiation_env.hybrid import GAMMA, gripper_to_bar
from brachiation_env.params import nominal_params, true_params


def test_protocols():
    p = nominal_params()
    assert isinstance(BrachiatorDynamics(p), Dynamics)
    assert isinstance(BrachiationRunningCost(CostWeights(), p.maccepa), RunningCost)
    assert isinstance(GripperTargetCost(0.4, (1, 1, 1, 1), p.robot), PointCost)
    assert isinstance(GraspTransition(), Transition)


def test_dynamics_fast_path_equals_validating_path(any_params, rng):
    d = BrachiatorDynamics(any_params)
    x, u = random_states(rng, 9), random_commands(rng, 9)
    np.testing.assert_array_equal(d.f(x, u), dyn.f(x, u, any_params))
    np.testing.assert_array_equal(d.f(x[0], u[0]), dyn.f(x[0], u[0], any_params))  # 1-D: slow path
    np.testing.assert_array_equal(d.f(np.asfortranarray(x), u), dyn.f(x, u, any_params))


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_compiled_step_equals_discrete_step(any_params, rng, integrator):
    """BrachiatorDynamics.step (compiled) == agents.control.discretisation.discrete_step (generic) to 1e-13."""
    d = BrachiatorDynamics(any_params)
    x, u = random_states(rng, 6), random_commands(rng, 6)

    class Plain:  # the same dynamics without the optional step hook
        n_x, n_u = 8, 2
        f = staticmethod(d.f)
        linearize = staticmethod(d.linearize)

    np.testing.assert_allclose(
        d.step(x, u, 0.013, integrator),
        discrete_step(Plain(), x, u, 0.013, integrator),
        rtol=0,
        atol=1e-13,
    )


def test_running_cost_derivatives(rng):
    p = true_params()
    c = BrachiationRunningCost(CostWeights(), p.maccepa, gauss_newton=False)
    x, u = random_states(rng, 4), random_commands(rng, 4)
    d = c.h_derivatives(x, u)
    for i in range(4):
        np.testing.assert_allclose(
            d.h_x[i],
            central_diff(lambda z, i=i: c.h(z[None], u[i : i + 1])[0], x[i]),
            rtol=1e-6,
            atol=1e-8,
        )
        # FD noise ~ 1e-16 h / eps ~ 1e-9 with h ~ 10: atol 1e-8
        np.testing.assert_allclose(
            d.h_u[i],
            central_diff(lambda v, i=i: c.h(x[i : i + 1], v[None])[0], u[i]),
            rtol=1e-6,
            atol=1e-8,
        )
        hxx = central_diff(
            lambda z, i=i: c.h_derivatives(z[None], u[i : i + 1]).h_x[0], x[i], eps=1e-5
        )
        np.testing.assert_allclose(d.h_xx[i], hxx, rtol=1e-5, atol=1e-6)
    gn = BrachiationRunningCost(CostWeights(), p.maccepa).h_derivatives(x, u).h_xx
    assert np.linalg.eigvalsh(gn).min() > -1e-12  # Gauss-Newton Hessian is PSD


def test_target_cost_derivatives(rng):
    p = nominal_params().subsystem(2)
    c = GripperTargetCost(0.42, CostWeights().terminal, p.robot)
    for x in random_states(rng, 4):
        np.testing.assert_allclose(c.phi_x(x), central_diff(c.phi, x), rtol=1e-6, atol=1e-4)
        assert np.linalg.eigvalsh(c.phi_xx(x)).min() > -1e-9
    x = np.zeros(8)
    x[:2] = [0.4741, 2.1934]  # SPEC §6 posture for d = 0.42: on the bar, at rest
    assert c.phi(x) < 1e5 * 1e-8


def test_transition_jacobian():
    t = GraspTransition()
    np.testing.assert_array_equal(t.Gamma(np.zeros(8)), GAMMA)
    assert t.Gamma(np.zeros((3, 8))).shape == (3, 8, 8)


@pytest.mark.parametrize("task", TASKS)
def test_build_problem_shapes(task):
    settings = TaskSettings()
    pr = build_problem(task, true_params(), settings=settings)
    expected = {
        "swing-up": (settings.swing_up_steps,),
        "brachiation": (settings.single_brachiation_steps,),
        "multi": (settings.swing_up_steps, settings.brachiation_steps, settings.brachiation_steps),
    }[task]
    assert pr.n_steps == expected
    np.testing.assert_allclose(pr.u_min, [-np.pi / 2, 0.0])
    np.testing.assert_allclose(pr.u_max, [np.pi / 2, np.pi / 2])
    assert all(ph.integrator == "rk4" for ph in pr.phases)
    if task == "brachiation":  # starts at rest with the gripper on the rear bar (SPEC §6)
        r = dyn.gripper_position(pr.x0[:2], pr.phases[0].dynamics.params.robot)
        np.testing.assert_allclose(r, [-0.40, 0.0], atol=1e-12)
    else:
        np.testing.assert_array_equal(pr.x0, np.zeros(8))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: build_problem("walk", true_params()), "task must be one of"),
        (lambda: build_problem("brachiation", true_params(), phase=0), "phase"),
        (lambda: phase_problem(true_params(), 5), "phase must be"),
        (lambda: phase_problem(true_params(), 1.0), "phase must be"),
    ],
)
def test_bad_inputs(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_planner_rollout_equals_env_rollout():
    """The planner's rollout and the env step through the same physics and the same cost.

    Env with RK4 and one substep (the planner's discretisation): the same commands give the
    same states (1e-10) and the same running cost (1e-12 relative) over the 60-step swing-up.
    """
    params = true_params()
    problem = phase_problem(params, 0, settings=TaskSettings(swing_up_steps=60))
    u = initial_controls(problem, ["swing-up"])
    traj = rollout(problem, u).trajectory(0)
    env = gym.make("brachiation_env/VSABrachiator-v0", integrator="rk4", substeps=1)
    env.reset(seed=0)
    running = 0.0
    for k, uk in enumerate(u[0]):
        _, _, _, _, info = env.step(env.unwrapped.command_to_action(uk, grasp=False))
        running += info["cost_terms"]["effort"] + info["cost_terms"]["tension"]
        np.testing.assert_allclose(env.unwrapped.state, traj.x[0][k + 1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(running, traj.running[0], rtol=1e-12)


def test_regression_brachiation_at_movement_horizon():
    """Regression: brachiation 1 from rest at 0.7 s (fixed), shipped settings. Reference from
    the run that set the defaults (J = 70.734, 0.0228 m short of the bar); tolerance 1e-3."""
    from agents.brachiation.planning import PlannerSettings, plan_phase

    params = true_params()
    pr = phase_problem(params, 1, n_steps=70)
    plan = plan_phase(params, 1, problem=pr, settings=PlannerSettings(optimise_time=False))
    assert plan.result.cost == pytest.approx(70.734, rel=1e-3)
    d = gripper_to_bar(plan.result.x[0][-1], 0.42, pr.phases[0].dynamics.params.robot)
    assert d == pytest.approx(0.0228, abs=5e-4)


def test_reseating_transition():
    """With a posture, Δ first snaps (q1, q2) onto the bar; Γ matches finite differences and
    the post-grasp state equals the env's reseat + transition."""
    from brachiation_env.hybrid import reseat, target_posture, transition

    robot = true_params().robot
    t = GraspTransition(target_posture(0.40, robot))
    x = random_states(np.random.default_rng(1), 1)[0]
    np.testing.assert_array_equal(t.Delta(x), transition(reseat(x, 0.40, robot)))
    np.testing.assert_allclose(t.Gamma(x), central_diff(t.Delta, x), atol=1e-9)
    assert np.all(t.Gamma(x)[:, :2] == 0.0)
    batch = random_states(np.random.default_rng(2), 3)
    np.testing.assert_array_equal(t.Delta(batch)[1], t.Delta(batch[1]))
