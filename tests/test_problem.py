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


# --- hold_command: the servo positions (qm1, qm2) = x[4:6], clipped to the box
def test_hold_command_holds_the_servo_positions_clipped_to_the_box():
    """Hand values: x = (q1, q2, dq1, dq2, qm1, qm2, dqm1, dqm2) with distinct entries, so a
    wrong slice shows; the box [−π/2, π/2] × [0, π/2] clips qm1 = 2.0 and qm2 = −0.3."""
    from agents.brachiation.problem import hold_command

    box = true_params().box
    x = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
    np.testing.assert_array_equal(hold_command(x, box.low, box.high), [0.5, 0.6])
    x[4:6] = [2.0, -0.3]
    np.testing.assert_array_equal(hold_command(x, box.low, box.high), [np.pi / 2, 0.0])
    np.testing.assert_array_equal(hold_command(x, None, None), [2.0, -0.3])


# --- COMMAND_AT_GRASP: the servo block of the grasp map
def test_command_at_grasp_is_the_servo_block_of_the_grasp_map():
    """A command lives in servo coordinates, so at a grasp it maps like (qm1, qm2): SPEC
    §5.2's qm1⁺ = −qm1, qm2⁺ = qm2, i.e. the servo block of the closed-form Γ above."""
    from agents.brachiation.problem import COMMAND_AT_GRASP

    np.testing.assert_array_equal(COMMAND_AT_GRASP, _gamma_closed_form(False)[4:6, 4:6])
    np.testing.assert_array_equal(COMMAND_AT_GRASP @ [0.3, 0.7], [-0.3, 0.7])


# --- GraspTransition.Gamma returns a fresh array
def test_grasp_jacobian_is_a_fresh_array_each_call(rng):
    """A caller that scales Γ in place (e.g. a Riccati sweep) must not corrupt later Γ."""
    t = GraspTransition(target_posture(0.40, true_params().robot))
    t.Gamma(np.zeros(8))[:] = 7.0
    t.Gamma(random_states(rng, 2))[:] = 7.0
    np.testing.assert_array_equal(t.Gamma(np.zeros(8)), _gamma_closed_form(True))


# --- phase index: one past the last phase is rejected with the documented error
def test_phase_one_past_the_last_is_rejected():
    with pytest.raises(ValueError, match="phase must be"):
        phase_problem(true_params(), 3, bars=(0.40, 0.42, 0.46))


# --- target_offset (Algorithm 2's artificial targets) moves the target *position*
def test_target_offset_moves_the_target_position():
    """y* = (d + dx, dy, 0, 0); at rest with the gripper on the real bar (the SPEC §6 posture)
    φ = Q_x dx² + Q_y dy² = 1e5 (0.01² + 0.02²) = 50 (hand value; posture exact to 1e-12 m)."""
    params = true_params()
    pr = phase_problem(params, 1, target_offset=(0.01, -0.02))
    np.testing.assert_allclose(pr.terminal_cost.y_target, [0.43, -0.02, 0.0, 0.0], atol=1e-15)
    x = np.zeros(8)
    x[:2] = target_posture(0.42, pr.phases[0].dynamics.params.robot)
    assert pr.terminal_cost.phi(x) == pytest.approx(50.0, rel=1e-9)


# --- via and terminal weights: ψ_j uses CostWeights.via, φ uses CostWeights.terminal
def test_via_and_terminal_weights_go_to_their_costs():
    """With via ≠ terminal (SPEC §7): every ψ_j of the movement has diag(Q_j) = via, φ and
    a lone phase's target cost diag(Q_T) = terminal. At x = 0 (gripper 0.92 m below the
    pivot, at rest) ψ = Q_x d² + Q_y (2 l)² by hand."""
    w = CostWeights(via=(1.0, 2.0, 3.0, 4.0))
    s = TaskSettings(
        weights=w, swing_up_steps=10, brachiation_steps=10, single_brachiation_steps=10
    )
    params = true_params()
    multi = multi_phase_problem(params, settings=s)
    assert [sw.via_cost.q_diag for sw in multi.switches] == [(1.0, 2.0, 3.0, 4.0)] * 2
    assert multi.terminal_cost.q_diag == w.terminal
    for phase in range(3):
        assert phase_problem(params, phase, settings=s).terminal_cost.q_diag == w.terminal
    assert multi.switches[0].via_cost.phi(np.zeros(8)) == pytest.approx(
        1.0 * 0.40**2 + 2.0 * 0.92**2, rel=1e-12
    )


# --- initial_controls are clipped to the problem's box
def test_initial_controls_are_clipped_to_a_narrower_box():
    """A problem with a narrower box (e.g. a learned model's) gets guesses inside it:
    swing-up u1 = ±1 over 1.2 s (the 0.6-Hz ±π/2 square wave clipped), u2 = 0.5 (π/4 clipped); brachiation
    (π/2, 0) → (1, 0.1)."""
    import dataclasses

    pr = phase_problem(true_params(), 0, settings=TaskSettings(swing_up_steps=120))
    pr = dataclasses.replace(pr, u_min=np.array([-1.0, 0.1]), u_max=np.array([1.0, 0.5]))
    u = initial_controls(pr, ["swing-up"])[0]
    assert set(np.unique(u[:, 0])) == {-1.0, 1.0}
    np.testing.assert_array_equal(u[:, 1], 0.5)
    b = initial_controls(pr, ["brachiation"])[0]
    np.testing.assert_array_equal(b, np.tile([1.0, 0.1], (120, 1)))


# --- the re-seating posture of each grasp is solved in the pre-grasp subsystem's kinematics
def test_reseat_posture_puts_the_gripper_on_the_bar_with_unequal_links():
    """Links 0.46 / 0.40 m (the shipped robot has equal links, where both subsystems give the
    same posture): at every grasp of the movement, the posture of Δ put into the forward
    kinematics of the phase's own subsystem (links swapped in subsystem 2) puts the gripper
    on the bar being grasped, (d_j, 0) to 1e-12 m."""
    from dataclasses import replace

    from brachiation_env.hybrid import DEFAULT_BARS

    base = true_params()
    params = replace(base, robot=replace(base.robot, link2=replace(base.robot.link2, length=0.40)))
    s = TaskSettings(swing_up_steps=10, brachiation_steps=10)
    pr = multi_phase_problem(params, settings=s)
    for j, sw in enumerate(pr.switches):
        robot = pr.phases[j].dynamics.params.robot
        r = dyn.gripper_position(sw.transition.posture, robot)
        np.testing.assert_allclose(r, [DEFAULT_BARS[j], 0.0], rtol=0, atol=1e-12)
