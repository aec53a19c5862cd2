"""The planning recipe: regridding, multi-start, and the paper's multi-phase results (slow)."""

from __future__ import annotations

import math
from types import SimpleNamespace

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
from agents.control.ilqr import ILQRSettings, rollout, solve
from brachiation_env.constants import ENV_ID
from brachiation_env.dynamics import gripper_position
from brachiation_env.hybrid import DEFAULT_BARS, task_phases
from brachiation_env.params import true_params


def test_regrid_rounds_durations_and_resamples():
    problem = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=30, brachiation_steps=20)
    )
    scaled = problem.with_dts([0.0113, 0.0097, 0.01])  # 0.339 s, 0.194 s, 0.2 s
    u = [np.arange(n, dtype=float)[:, None].repeat(2, axis=1) for n in scaled.n_steps]

    class R:  # a result without feedback (L = 0): the closed-loop start equals the hold
        pass

    r = R()
    r.u = u
    r.x = [np.zeros((n + 1, 8)) for n in scaled.n_steps]
    r.L = [np.zeros((n, 2, 8)) for n in scaled.n_steps]
    grid, ug = regrid(scaled, r, 0.01)
    assert grid.n_steps == (34, 19, 20)
    np.testing.assert_allclose(grid.dts, 0.01)
    # knot k of the new grid takes the old knot containing its midpoint (k + 0.5) * 0.01
    np.testing.assert_array_equal(
        ug[0][:, 0], np.minimum(((np.arange(34) + 0.5) * 0.01 / 0.0113).astype(int), 29)
    )
    np.testing.assert_array_equal(ug[2], u[2])


def _scaled_regrid():
    """A movement on steps of 0.0113 / 0.0097 / 0.01 s (30 iterations), regridded onto 0.01 s:
    ``(problem, scaled, res, grid, ug, hold)``: the problem on 0.01 s, its scaled copy, the
    solve there, the regridded problem and warm start, and the zero-order hold of ``res.u``."""
    problem = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=30, brachiation_steps=20)
    )
    scaled = problem.with_dts([0.0113, 0.0097, 0.01])
    res = solve(
        scaled,
        initial_controls(scaled, phase_kinds("multi")),
        ILQRSettings(max_iter=30, warn=False),
    )
    grid, ug = regrid(scaled, res, 0.01)
    hold = [
        res.u[j][np.minimum(((np.arange(n) + 0.5) * 0.01 / dt).astype(int), len(res.u[j]) - 1)]
        for j, (n, dt) in enumerate(zip(grid.n_steps, scaled.dts, strict=True))
    ]
    return problem, scaled, res, grid, ug, hold


def test_regrid_keeps_the_better_warm_start():
    """With feedback gains, the regridded warm start is the lower-J of the zero-order hold and
    the optimum's feedback law run on the new grid; on an unchanged grid both are the plan
    itself (x̄ interpolated at the old knots is x̄, so the law adds nothing)."""
    problem, _, _, grid, ug, hold = _scaled_regrid()
    assert rollout(grid, ug).cost[0] <= rollout(grid, hold).cost[0] + 1e-12
    same = solve(
        problem,
        initial_controls(problem, phase_kinds("multi")),
        ILQRSettings(max_iter=30, warn=False),
    )
    grid2, ug2 = regrid(problem, same, 0.01)
    assert grid2.n_steps == problem.n_steps
    for a, b in zip(ug2, same.u, strict=True):
        np.testing.assert_array_equal(a, b)


def test_final_distances_match_gripper_positions():
    """final_distances = |gripper − bar| at the end of each phase, in that phase's frame.

    Open-loop rollout of the SPEC §9 initial commands on a short multi-phase problem (20 / 10 /
    10 knots). Reference 1: the distance computed here from the phase's subsystem kinematics
    (``params.subsystem(1, 2, 1)``) and the bar intervals of DEFAULT_BARS, 1e-15. Reference 2:
    the measured values 0.976948 / 0.765646 / 0.925667 m (physics regression, 1e-9: the rollout
    is deterministic RK4)."""
    params = true_params()
    problem = multi_phase_problem(
        params, settings=TaskSettings(swing_up_steps=20, brachiation_steps=10)
    )
    traj = rollout(problem, initial_controls(problem, phase_kinds("multi"))).trajectory(0)
    d = final_distances(problem, SimpleNamespace(x=traj.x))
    want = []
    for spec, x in zip(task_phases(DEFAULT_BARS), traj.x, strict=True):
        r = gripper_position(x[-1, :2], params.subsystem(spec.subsystem).robot)
        want.append(math.hypot(r[0] - spec.interval, r[1]))
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        d, [0.976948045270103, 0.7656460080554439, 0.9256668568186588], atol=1e-9
    )


@pytest.mark.slow
def test_multi_phase_exact_model_reaches_every_bar():
    """Plan on the true model, execute on the true env: every bar within 0.002 m (the paper's
    number); the fair comparison (measured with the shipped recipe, seed 0): the
    movement J = 25.84 is *above* the sum of the phases optimised alone with temporal
    optimisation and the same starts (15.87 + 3.08 + 3.24 = 22.19; lone brachiations stretch
    to ~2.45 s) and below the fixed-horizon singles (16.01 + 20.79 + 18.37 = 55.17); temporal
    optimisation not worse than the fixed durations. Minutes on 2 cores."""
    plan = plan_multi(true_params())
    env = gym.make(ENV_ID)
    ex = execute_plan(
        env, FeedbackPlan.from_result(plan.result, plan.problem.u_min, plan.problem.u_max)
    )
    assert ex.completed
    assert max(ex.final_distances()) <= 0.002
    assert plan.result.cost == pytest.approx(25.84, abs=0.05)
    assert sum(r.cost for r in plan.single_results) == pytest.approx(22.19, abs=0.05)
    assert sum(r.cost for r in plan.single_fixed_results) == pytest.approx(55.17, abs=0.05)
    assert plan.temporal.result.cost <= plan.temporal.initial_result.cost
    assert max(plan.distances) <= 0.002
    assert ex.cost == pytest.approx(plan.result.cost, rel=0.02)


def test_plan_multi_is_identical_across_worker_counts():
    """The movement, its duration search and the single phases of the comparison run in the
    foreground and in background workers; the plan must not depend on how many: a reduced
    problem (60 / 20 / 20 knots, 2 starts, capped solves) planned with 1 and 2 workers gives
    bit-identical commands and costs."""
    from dataclasses import replace

    from agents.brachiation.planning import PlannerSettings
    from agents.control.multistart import MultiStartSettings

    task = TaskSettings(swing_up_steps=60, brachiation_steps=20, single_brachiation_steps=40)
    base = PlannerSettings(
        ilqr=ILQRSettings(max_iter=60, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        inner=ILQRSettings(max_iter=20, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        n_starts=2,
        brachiation_durations=(0.15, 0.3),
        search_iter=30,
        search_screen_iter=10,
    )
    plans = [
        plan_multi(
            true_params(),
            task=task,
            settings=replace(base, multistart=MultiStartSettings(screen_iter=20, workers=w)),
        )
        for w in (1, 2)
    ]
    a, b = plans
    assert a.result.cost == b.result.cost
    for ua, ub in zip(a.result.u, b.result.u, strict=True):
        np.testing.assert_array_equal(ua, ub)
    assert [r.cost for r in a.single_results] == [r.cost for r in b.single_results]
    np.testing.assert_array_equal(a.search.costs, b.search.costs)


@pytest.mark.parametrize("search_wins", [True, False])
def test_plan_multi_keeps_the_cheaper_of_its_plan_and_the_duration_searchs(
    monkeypatch, search_wins
):
    """Where the duration search's best grid point is not the starting durations, the movement
    is also planned from that point and the plan with the lower J is returned, whichever it
    is. The reduced problem of the test above (1 worker, capped solves), whose search finds a
    grid point cheaper than the start (row 4 of 5: J 110,751 against 112,786), with the
    second plan's J set 1.0 below or above the first's: the selection is what is tested."""
    import dataclasses

    from agents.brachiation import planning
    from agents.brachiation.planning import PlannerSettings
    from agents.control.multistart import MultiStartSettings

    task = TaskSettings(swing_up_steps=60, brachiation_steps=20, single_brachiation_steps=40)
    settings = PlannerSettings(
        ilqr=ILQRSettings(max_iter=20, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        inner=ILQRSettings(max_iter=10, lambda_init=1e-3, lambda_factor=1.2, warn=False),
        n_starts=2, brachiation_durations=(0.15, 0.3), search_iter=10, search_screen_iter=5,
        multistart=MultiStartSettings(screen_iter=10, workers=1),
    )  # fmt: skip
    real_optimise = planning.optimise_plan
    plans = []

    def optimise(problem, start, s, callback=None):
        plan = real_optimise(problem, start, s, callback)
        if plans:  # the plan from the search's point: J moved against the first plan's
            shift = -1.0 if search_wins else 1.0
            plan.result = dataclasses.replace(plan.result, cost=plans[0].result.cost + shift)
        plans.append(plan)
        return plan

    monkeypatch.setattr(planning, "optimise_plan", optimise)
    out = plan_multi(true_params(), task=task, settings=settings, compare_singles=False)
    assert out.search.best == 4 and len(plans) == 2
    assert out is plans[1 if search_wins else 0]
    assert out.result.cost == min(p.result.cost for p in plans)


# --- multi-start starts: the family's guesses, mid-box, then random starts keyed on (seed, phase)
def _short_swing_up():
    from agents.brachiation.problem import phase_problem

    return phase_problem(true_params(), 0, settings=TaskSettings(swing_up_steps=40))


def test_phase_starts_order_budget_and_seed():
    """n_starts = 2: the first two SPEC §9 pumping guesses only (0.60 Hz and 0.65 Hz at
    u2 = π/4); n_starts = 6: those 4, the mid-box (0, π/4), then 1 random start; the random
    start depends on the seed (and the family's guesses do not)."""
    from dataclasses import replace

    from agents.brachiation.planning import PlannerSettings, phase_starts
    from agents.brachiation.problem import swing_up_controls

    pr = _short_swing_up()
    two = phase_starts(pr, "swing-up", PlannerSettings(n_starts=2))
    assert len(two) == 2
    np.testing.assert_array_equal(two[0][0], swing_up_controls(pr.phases[0], 0.60, math.pi / 4))
    np.testing.assert_array_equal(two[1][0], swing_up_controls(pr.phases[0], 0.65, math.pi / 4))
    six = phase_starts(pr, "swing-up", PlannerSettings(n_starts=6))
    np.testing.assert_array_equal(six[4][0], np.tile([0.0, math.pi / 4], (40, 1)))
    other = phase_starts(pr, "swing-up", replace(PlannerSettings(n_starts=6), seed=1))
    for a, b in zip(six[:5], other[:5], strict=True):
        np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(six[5][0], other[5][0])
    with pytest.raises(ValueError, match="n_starts"):
        PlannerSettings(n_starts=0)


def test_plan_phase_keys_its_random_starts_on_the_phase(monkeypatch):
    """Brachiations 1 and 2 (same horizon, same box) get different random starts: the seed
    sequence is keyed on the phase (a shared key would give both the same draws)."""
    import agents.brachiation.planning as planning
    from agents.brachiation.planning import PlannerSettings, plan_phase

    seen = {}

    class StopPlanningError(Exception):
        pass

    def capture(problem, starts, *args, **kwargs):
        seen[len(seen) + 1] = starts
        raise StopPlanningError

    monkeypatch.setattr(planning, "solve_multistart", capture)
    settings = PlannerSettings(n_starts=3)  # push, mid-box, one random start
    for phase in (1, 2):
        with pytest.raises(StopPlanningError):
            plan_phase(true_params(), phase, settings=settings)
    np.testing.assert_array_equal(seen[1][0][0], seen[2][0][0])  # the same push
    assert not np.array_equal(seen[1][2][0], seen[2][2][0])


# --- optimise_plan re-solves a start unless it converged on the same grid
def test_converged_on_needs_success_and_the_same_grid():
    from agents.brachiation.planning import _converged_on

    pr = _short_swing_up()
    u = initial_controls(pr, ["swing-up"])
    capped = solve(pr, u, ILQRSettings(max_iter=1, warn=False))
    assert not capped.success and not _converged_on(capped, pr)
    import dataclasses

    done = dataclasses.replace(capped, success=True)  # as a converged solve reports it
    assert _converged_on(done, pr)
    assert not _converged_on(done, phase_problem_steps(41))  # a start on another grid
    assert not _converged_on(capped.u, pr)  # plain commands are always solved


def phase_problem_steps(n):
    from agents.brachiation.problem import phase_problem

    return phase_problem(true_params(), 0, settings=TaskSettings(swing_up_steps=n))


# --- optimise_plan: the polish after regridding is a full solve (settings.ilqr)
def test_polish_after_regrid_uses_the_full_solver_budget():
    """Inner solves capped at 1 iteration, full solves at 25 (tolerances 0: no early
    convergence): the polish on the regridded problem runs more than the inner budget
    (measured: 10 iterations, then no step improves J)."""
    from agents.brachiation.planning import PlannerSettings, optimise_plan
    from agents.control.temporal import TemporalSettings

    pr = _short_swing_up()
    full = ILQRSettings(max_iter=25, tol_grad=0.0, tol_expected=0.0, warn=False)
    s = PlannerSettings(
        ilqr=full,
        inner=ILQRSettings(max_iter=1, warn=False),
        temporal=TemporalSettings(max_outer=0, warn=False),
        regrid_dt=0.01,
    )
    plan = optimise_plan(pr, initial_controls(pr, ["swing-up"]), s)
    assert plan.temporal is not None and plan.temporal.result.nit <= 1
    assert plan.result.nit > 1


# --- regrid: the feedback law's nominal state is interpolated linearly at the new knots
def test_regrid_interpolates_the_nominal_state_at_the_new_knots(monkeypatch):
    """Old grid 10 × 0.02 s with x̄_k = 0.01 k (every coordinate), new grid 20 × 0.01 s:
    x̄(t_k) = 0.01 · t_k / 0.02 = 0.005 k, the midpoints at odd k (hand values)."""
    import agents.brachiation.planning as planning
    from agents.brachiation.problem import phase_problem

    pr = phase_problem(true_params(), 0, settings=TaskSettings(swing_up_steps=10)).with_dts([0.02])
    r = SimpleNamespace(
        u=[np.zeros((10, 2))],
        x=[np.arange(11, dtype=float)[:, None].repeat(8, axis=1) * 0.01],
        L=[np.zeros((10, 2, 8))],
    )
    seen = []
    real = planning.rollout

    def spy(problem, u, **kwargs):
        if "x_nom" in kwargs:
            seen.append(kwargs["x_nom"])
        return real(problem, u, **kwargs)

    monkeypatch.setattr(planning, "rollout", spy)
    grid, _ = regrid(pr, r, 0.01)
    assert grid.n_steps == (20,)
    want = (np.arange(21) * 0.005)[:, None].repeat(8, axis=1)
    np.testing.assert_allclose(seen[0][0], want, rtol=0, atol=1e-15)


# --- regrid: the warm start is the law's when the law is the better one
def test_regrid_picks_the_feedback_law_when_it_beats_the_hold():
    """The scaled movement of test_regrid_keeps_the_better_warm_start (30 iterations): on the
    0.01-s grid the law's rollout has J = 178059.89 and the zero-order hold 178062.66
    (measured, deterministic RK4): the returned warm start is the law's, strictly below the
    hold."""
    *_, grid, ug, hold = _scaled_regrid()
    j_start, j_hold = rollout(grid, ug).cost[0], rollout(grid, hold).cost[0]
    assert j_hold == pytest.approx(178062.66, abs=0.01)
    assert j_start == pytest.approx(178059.89, abs=0.01)
    assert j_start < j_hold - 1.0
