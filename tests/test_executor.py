"""Running a feedback plan on the env through reset/step: resampling, grasps, errors."""

from __future__ import annotations

import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import brachiation_env  # noqa: F401
from agents.brachiation.executor import execute_plan
from agents.brachiation.problem import (
    COMMAND_AT_GRASP,
    TaskSettings,
    initial_controls,
    phase_problem,
)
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


# --------------------------------------------------------------------------- feedback law

LO, HI = np.array([-1.0, 0.0]), np.array([1.0, 1.0])


def _law(n=60, dt=0.01, n_x=3):
    """One phase whose knot k commands (k/100, k/100) (distinct per knot), x̄ = 0, L = 0."""
    u = np.column_stack([np.arange(n) / 100.0, np.arange(n) / 100.0])
    return FeedbackPlan(
        x=[np.zeros((n + 1, n_x))], u=[u], L=[np.zeros((n, 2, n_x))], dt=[dt], u_min=LO, u_max=HI
    )


def test_feedback_law_uses_knot_k_at_time_k_dt_despite_rounding():
    """29 · 0.01 / 0.01 = 28.999999999999996 (hand-checked): at τ = 29 Δt the law is at knot
    29, with and without feedback."""
    assert (29 * 0.01) / 0.01 < 29
    law = _law()
    for k in (29, 58, 3):
        for fb in (True, False):
            np.testing.assert_array_equal(law.command(0, k * 0.01, np.zeros(3), fb), [k / 100] * 2)


def test_feedback_law_before_the_phase_holds_the_first_knot():
    law = _law()
    x = np.array([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(law.command(0, -0.005, x), law.command(0, 0.0, x))
    np.testing.assert_array_equal(law.command(0, -0.005, x), [0.0, 0.0])


def test_feedback_law_clips_the_nominal_command_too():
    """Without feedback the nominal command is clipped to the box: (−2, 3) → (−1, 1)."""
    law = FeedbackPlan(
        x=[np.zeros((2, 3))], u=[np.array([[-2.0, 3.0]])], L=[np.zeros((1, 2, 3))], dt=[0.1],
        u_min=LO, u_max=HI,
    )  # fmt: skip
    np.testing.assert_array_equal(law.command(0, 0.0, np.zeros(3), feedback=False), [-1.0, 1.0])
    np.testing.assert_array_equal(law.command(0, 0.0, np.zeros(3), feedback=True), [-1.0, 1.0])


def test_feedback_plan_validation():
    base = _law(n=2)
    kw = dict(x=base.x, u=base.u, L=base.L, dt=base.dt, u_min=LO, u_max=HI)
    with pytest.raises(ValueError, match="u_min must be <= u_max"):
        FeedbackPlan(**{**kw, "u_min": HI, "u_max": LO})
    for bad in (0.0, -0.01, math.inf):
        with pytest.raises(ValueError, match="dt must be finite and positive"):
            FeedbackPlan(**{**kw, "dt": [bad]})
    for phase in (1, -1):
        with pytest.raises(ValueError, match="phase must be in"):
            base.command(phase, 0.0, np.zeros(3))


# --------------------------------------------------------------------------- executor


class _ScriptedEnv:
    """A stand-in env following the executor's contract (module doc of the executor).

    State ``(q, 0, 0, 0, qm1, qm2, 0, 0)``; each step adds 1 to ``q``; reward −1 and cost term
    ``effort = 0.5`` per step. A commanded grasp succeeds while ``n_success`` remain (the state
    maps to ``(−q, …, −qm1, qm2, …)``, ``pre_grasp_state`` given), else misses. Actions are
    float32 ``(u1, u2, grasp)``, so ``action_to_command`` is the float32-rounded command.
    """

    def __init__(self, n_success: int, dt: float = 0.01) -> None:
        self.unwrapped = self
        self.params = SimpleNamespace(box=SimpleNamespace(low=np.array(LO), high=np.array(HI)))
        self.dt, self.n_success = dt, n_success

    def reset(self, seed=None, options=None):
        self.state = np.array([0.0, 0, 0, 0, 0.3, 1.7, 0, 0])  # qm2 beyond the box: clipped
        return self.state.copy(), {}

    @staticmethod
    def command_to_action(u, grasp=False):
        return np.append(np.asarray(u, dtype=np.float64), float(grasp)).astype(np.float32)

    @staticmethod
    def action_to_command(a):
        return np.asarray(a[:2], dtype=np.float64)

    def step(self, a):
        self.state = self.state.copy()
        self.state[0] += 1.0
        info = {"cost_terms": {"effort": 0.5}}
        if a[2] > 0.5:
            if self.n_success > 0:
                self.n_success -= 1
                info.update(grasp="success", grasp_distance=0.001, pre_grasp_state=self.state)
                self.state = self.state * np.array([-1, 1, 1, 1, -1, 1, 1, 1])
            else:
                info.update(grasp="miss", grasp_distance=0.2)
        return self.state.copy(), -1.0, False, False, info


def _history_law(n=(29, 3), n_hist=2):
    """Two phases at Δt = 0.01 s, commands not float32-exact, x̄ = 0 and L = 0 (the commands do
    not depend on the history: the test reads the history the executor keeps)."""
    rng = np.random.default_rng(7)
    n_x = 8 + 2 * n_hist
    u = [np.column_stack([rng.uniform(-0.9, 0.9, k), rng.uniform(0.1, 0.9, k)]) for k in n]
    return FeedbackPlan(
        x=[np.zeros((k + 1, n_x)) for k in n], u=u, L=[np.zeros((k, 2, n_x)) for k in n],
        dt=[0.01, 0.01], u_min=LO, u_max=HI,
    )  # fmt: skip


def test_executor_keeps_the_applied_commands_and_maps_them_at_a_grasp():
    """Every sample by hand: 29 steps (0.29 s, though 0.29 / 0.01 < 29) then a grasp, the
    post-grasp sample, 3 steps and the final grasp. The kept commands are the float32-rounded
    applied ones, oldest first, starting from the hold command clip((0.3, 1.7)) = (0.3, 1);
    across the grasp they are mapped by COMMAND_AT_GRASP, as the env maps its pending ones."""
    law = _history_law()
    env = _ScriptedEnv(n_success=2)
    ex = execute_plan(env, law)
    assert ex.completed and [g.success for g in ex.grasps] == [True, True]
    applied = [env.action_to_command(env.command_to_action(u)) for u in law.u[0]]
    applied1 = [env.action_to_command(env.command_to_action(u)) for u in law.u[1]]
    assert not np.array_equal(applied[0], law.u[0][0])  # float32 rounding is visible
    hold = np.array([0.3, 1.0])
    # samples: 0..29 phase 0 (29 = pre-grasp), 30 post-grasp, 31..32 phase 1, 33 final grasp
    assert len(ex.t) == 34
    np.testing.assert_array_equal(ex.phase, [0] * 30 + [1] * 4)
    np.testing.assert_allclose(ex.t, np.r_[np.arange(30), np.arange(29, 33)] * 0.01, atol=1e-12)
    hist = [hold, hold, *applied]  # p_1, p_2 before step k are hist[k], hist[k + 1]
    for k in range(30):
        np.testing.assert_array_equal(ex.x[k, 8:], np.r_[hist[k], hist[k + 1]])
        assert ex.x[k, 0] == k
    mapped = [a @ COMMAND_AT_GRASP.T for a in applied[-2:]]
    hist1 = [*mapped, *applied1]
    for s in range(4):  # post-grasp sample (30) and the phase-1 samples
        np.testing.assert_array_equal(ex.x[30 + s, 8:], np.r_[hist1[s], hist1[s + 1]])
    assert ex.x[30, 0] == -29 and ex.x[29, 0] == 29
    for g in ex.grasps:
        assert ex.t[g.sample] == g.time and ex.phase[g.sample] == g.phase
        assert np.all(np.isnan(ex.u[g.sample]))
    assert [g.sample for g in ex.grasps] == [29, 33]
    assert ex.cost_terms == {"effort": 0.5 * 32} and ex.cost == 32.0


def test_executor_stops_at_a_missed_grasp():
    ex = execute_plan(_ScriptedEnv(n_success=0), _history_law())
    assert not ex.completed and len(ex.grasps) == 1 and not ex.grasps[0].success
    assert ex.grasps[0].sample == 29 == len(ex.t) - 1 and ex.grasps[0].distance == 0.2
    np.testing.assert_array_equal(ex.phase, 0)
