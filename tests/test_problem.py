"""The brachiation problem builder: the grasp map, problem shapes, planner cost == env cost.

The Protocol contracts of its pieces (BrachiatorDynamics, BrachiationRunningCost,
GripperTargetCost, GraspTransition: shapes, batching, derivatives vs central differences,
compiled step == discrete_step) are in ``test_contracts.py``.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from helpers import random_commands, random_states

import brachiation_env  # noqa: F401
from agents.brachiation.problem import (
    BrachiatorDynamics,
    GraspTransition,
    GripperTargetCost,
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_problem,
)
from agents.control.ilqr import rollout
from brachiation_env import dynamics as dyn
from brachiation_env.costs import CostWeights
from brachiation_env.hybrid import gripper_to_bar, reseat, target_posture, transition
from brachiation_env.params import nominal_params, true_params


def test_dynamics_fast_path_equals_validating_path(any_params, rng):
    d = BrachiatorDynamics(any_params)
    x, u = random_states(rng, 9), random_commands(rng, 9)
    np.testing.assert_array_equal(d.f(x, u), dyn.f(x, u, any_params))
    np.testing.assert_array_equal(d.f(x[0], u[0]), dyn.f(x[0], u[0], any_params))  # 1-D: slow path
    np.testing.assert_array_equal(d.f(np.asfortranarray(x), u), dyn.f(x, u, any_params))


def test_target_cost_vanishes_on_the_bar():
    """At the SPEC §6 posture for d = 0.42 (gripper on the bar, at rest) φ ≈ 0: the posture is
    printed to 4 decimals, i.e. ≤ 5e-5 rad off, ≤ 1e-4 m at the gripper, so φ ≤ 1e5·(1e-4)²."""
    c = GripperTargetCost(0.42, CostWeights().terminal, nominal_params().subsystem(2).robot)
    x = np.zeros(8)
    x[:2] = [0.4741, 2.1934]
    assert c.phi(x) < 1e5 * 1e-8


def _gamma_closed_form(reseated: bool) -> np.ndarray:
    """Γ = ∂Δ/∂x written from SPEC §5.2's map, not from brachiation_env.hybrid.GAMMA:
    q1⁺ = q1 + q2 − π, q2⁺ = −q2, dq1⁺ = dq1 + dq2, dq2⁺ = −dq2, qm1⁺ = −qm1, qm2⁺ = qm2,
    dqm1⁺ = −dqm1, dqm2⁺ = dqm2. Re-seating first sets (q1, q2) to constants: their columns
    vanish (Γ = Γ_Δ S, S = diag(0, 0, 1, …, 1))."""
    g = np.zeros((8, 8))
    g[0, 0] = g[0, 1] = 1.0
    g[1, 1] = -1.0
    g[2, 2] = g[2, 3] = 1.0
    g[3, 3] = -1.0
    g[4, 4], g[5, 5], g[6, 6], g[7, 7] = -1.0, 1.0, -1.0, 1.0
    if reseated:
        g[:, :2] = 0.0
    return g


@pytest.mark.parametrize("reseated", [False, True], ids=["plain", "reseat"])
def test_grasp_transition_jacobian_closed_form(reseated, rng):
    """GraspTransition.Gamma equals the closed form of SPEC §5.2 (exactly: integer entries)
    for one state and a batch; Δ(x) − Δ(x') = Γ (x − x') (Δ is affine, 1e-12)."""
    robot = true_params().robot
    t = GraspTransition(target_posture(0.40, robot) if reseated else None)
    want = _gamma_closed_form(reseated)
    x = random_states(rng, 4)
    np.testing.assert_array_equal(t.Gamma(x[0]), want)
    np.testing.assert_array_equal(t.Gamma(x), np.broadcast_to(want, (4, 8, 8)))
    np.testing.assert_allclose(
        t.Delta(x[1:]) - t.Delta(x[:1]), (x[1:] - x[:1]) @ want.T, rtol=0, atol=1e-12
    )


def test_reseating_transition_equals_env_reseat_then_transition(rng):
    """With a posture, Δ first snaps (q1, q2) onto the bar: the post-grasp state equals the
    env's reseat + transition (exactly); without a posture Δ is the plain transition."""
    robot = true_params().robot
    t = GraspTransition(target_posture(0.40, robot))
    x = random_states(rng, 3)
    for xi in x:
        np.testing.assert_array_equal(t.Delta(xi), transition(reseat(xi, 0.40, robot)))
    np.testing.assert_array_equal(GraspTransition().Delta(x), transition(x))
    # q1⁺ = q1* + q2* − π: the re-seated gripper becomes the new pivot
    q = target_posture(0.40, robot)
    assert t.Delta(x[0])[0] == pytest.approx(q[0] + q[1] - math.pi, abs=1e-15)


SHAPES = {
    "swing-up": (lambda s: phase_problem(true_params(), 0, settings=s), ("swing_up_steps",)),
    "brachiation": (
        lambda s: phase_problem(true_params(), 1, settings=s),
        ("single_brachiation_steps",),
    ),
    "multi": (
        lambda s: multi_phase_problem(true_params(), settings=s),
        ("swing_up_steps", "brachiation_steps", "brachiation_steps"),
    ),
}


@pytest.mark.parametrize("task", list(SHAPES), ids=list(SHAPES))
def test_problem_shapes(task):
    settings = TaskSettings()
    build, steps = SHAPES[task]
    pr = build(settings)
    assert pr.n_steps == tuple(getattr(settings, s) for s in steps)
    np.testing.assert_allclose(pr.u_min, [-np.pi / 2, 0.0])
    np.testing.assert_allclose(pr.u_max, [np.pi / 2, np.pi / 2])
    assert all(ph.integrator == "rk4" for ph in pr.phases)
    if task == "brachiation":  # starts at rest with the gripper on the rear bar (SPEC §6)
        r = dyn.gripper_position(pr.x0[:2], pr.phases[0].dynamics.params.robot)
        np.testing.assert_allclose(r, [-0.40, 0.0], atol=1e-12)
    else:
        np.testing.assert_array_equal(pr.x0, np.zeros(8))


@pytest.mark.parametrize("phase", [5, 1.0, -1], ids=["too-large", "float", "negative"])
def test_bad_phase(phase):
    with pytest.raises(ValueError, match="phase must be"):
        phase_problem(true_params(), phase)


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


@pytest.mark.parametrize("gauss_newton", [True, False], ids=["gauss-newton", "exact"])
def test_compiled_costs_equal_the_reference_cost_functions(gauss_newton, rng):
    """The compiled batch paths of the planner's costs (``h``, its derivatives, φ and its
    derivatives; one call per batch in the line search and linearisation) equal the readable
    reference functions of :mod:`brachiation_env.costs` (rel. 1e-13: same formulas, same
    order; measured bit-identical except φ's matmul order, 2e-16)."""
    from agents.brachiation.problem import BrachiationRunningCost
    from brachiation_env.costs import (
        running_cost_derivatives,
        running_cost_terms,
        target_cost_derivatives,
        target_cost_terms,
    )

    params = true_params()
    sub = params.subsystem(1)
    w = CostWeights()
    x, u = random_states(rng, 300), random_commands(rng, 300)
    rc = BrachiationRunningCost(w, sub.maccepa, gauss_newton)
    t = running_cost_terms(x, u, w, sub.maccepa)
    np.testing.assert_allclose(rc.h(x, u), t["effort"] + t["tension"], rtol=1e-13)
    for got, want in zip(
        rc.h_derivatives(x, u),
        running_cost_derivatives(x, u, w, sub.maccepa, gauss_newton),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13 * np.abs(want).max())
    c = GripperTargetCost(0.42, w.terminal, sub.robot)
    t = target_cost_terms(x, c.y_target, c.q_diag, c.robot)
    np.testing.assert_allclose(c.phi(x), t["position"] + t["velocity"], rtol=1e-13)
    g, h = c.phi_derivatives(x)
    g_ref, h_ref = target_cost_derivatives(x, c.y_target, c.q_diag, c.robot)
    np.testing.assert_allclose(g, g_ref, rtol=1e-13, atol=1e-13 * np.abs(g_ref).max())
    np.testing.assert_allclose(h, h_ref, rtol=1e-13, atol=1e-13 * np.abs(h_ref).max())
    # a bad shape never reaches the compiled kernels (no bounds checks there): a clear error
    for call in (
        lambda: rc.h(x[:, :4], u), lambda: rc.h_derivatives(x, np.zeros((300, 3))),
        lambda: c.phi(x[:, :5]), lambda: c.phi_derivatives(x[:, :7]),
        lambda: c.phi_derivatives(x[:6].reshape(2, 3, 8)),  # not flattened into 6 states
    ):  # fmt: skip
        with pytest.raises(ValueError, match="must have shape"):
            call()
