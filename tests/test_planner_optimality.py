"""The planner finds the best optimum (docs/crosscheck.md): gradient, stopping rule, multi-start, durations.

References: the adjoint gradient against central differences of the rollout cost; the stopping
rule against the old "small accepted step" rule on the lone first brachiation (where the old
rule fired with a projected gradient 10⁴× the tolerance, measured); multi-start determinism
across worker counts; the duration search against a dense scan of a damped oscillator whose
duration cost J(T) has one minimum per half period.
"""

from __future__ import annotations

import math
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest

import agents.control.durations as durations_mod
import agents.control.multistart as multistart_mod
from agents.brachiation.problem import (
    TaskSettings,
    initial_controls,
    multi_phase_problem,
    phase_problem,
)
from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.durations import resample_controls, search_durations, with_durations
from agents.control.ilqr import (
    ILQRSettings,
    cost_gradient,
    linearize,
    projected_gradient_norm,
    rollout,
    solve,
)
from agents.control.models import LinearDynamics
from agents.control.multistart import (
    BackgroundPool,
    MultiStartSettings,
    _solve_one,
    finish_multistart,
    kept_starts,
    mid_box_controls,
    random_controls,
    resolve_workers,
    screen_multistart,
    solve_multistart,
)
from agents.control.ocp import HybridProblem, Phase
from brachiation_env.params import true_params


def test_adjoint_gradient_matches_central_differences():
    """∂J/∂u of a 3-phase brachiation problem (switches with Γ, via and terminal costs) vs
    central differences of the open-loop rollout cost, step 1e-6: relative error ≤ 1e-4, plus an
    absolute round-off allowance of 1e3·ε·J/h (J ≈ 1e4 at these random commands)."""
    pr = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=60, brachiation_steps=20)
    )
    gen = np.random.default_rng(7)
    # interior commands, so that no central difference straddles a bound
    u = np.concatenate(
        [np.column_stack([gen.uniform(-1.2, 1.2, n), gen.uniform(0.2, 1.3, n)]) for n in pr.n_steps]
    )
    traj = rollout(pr, u).trajectory(0)
    g = cost_gradient(linearize(pr, traj))
    round_off = 1e3 * np.finfo(float).eps * traj.cost / 1e-6
    for k in (0, 5, 59, 60, 70, 79, 80, 99):
        for i in range(2):
            up, um = u.copy(), u.copy()
            up[k, i] += 1e-6
            um[k, i] -= 1e-6
            fd = (rollout(pr, up).cost[0] - rollout(pr, um).cost[0]) / 2e-6
            assert g[k, i] == pytest.approx(fd, rel=1e-4, abs=round_off)


def test_projected_gradient_ignores_components_pushing_into_active_bounds():
    g = np.array([[1.0, -1.0], [-2.0, 3.0]])
    u = np.array([[0.0, 1.0], [0.5, 0.5]])  # knot 0: both at a bound, pushing outward
    n = projected_gradient_norm(
        g, u, np.array([0.0, 0.0]), np.array([1.0, 1.0]), np.array([0.01, 0.01])
    )
    assert n == pytest.approx(math.sqrt((4 + 9) / 0.01))


def test_stopping_rule_does_not_stop_where_the_gradient_is_large():
    """Lone first brachiation (220 knots) from the SPEC §9 push: the old rule "an accepted step
    improves J by less than 1e-7 + 1e-6·|J|" fires at an iteration whose projected gradient is
    still far above the tolerance (measured: 23.7 vs 2.6e-3 at J = 24.5168); the new rule keeps
    going to J = 24.51428 (the local optimum; crocoddyl's BoxFDDP from the same start: 24.51)."""
    pr = phase_problem(true_params(), 1)
    s = ILQRSettings(max_iter=3000, lambda_init=1e-3, lambda_factor=1.2, warn=False)
    res = solve(pr, initial_controls(pr, ["brachiation"]), s)
    assert res.success and res.status == 0, res.message
    old = [h for h in res.history if h.accepted and h.improvement < 1e-7 + 1e-6 * abs(h.cost)]
    assert old, "the old rule would never have fired"
    first = old[0]
    tol = s.tol_grad * (1 + abs(first.cost))
    assert first.grad_norm > 100 * tol  # the old rule quits here, far from stationarity
    assert res.history[-1].grad_norm <= s.tol_grad * (1 + res.cost)
    assert res.cost < first.cost - 1e-3
    assert res.cost == pytest.approx(24.51428, abs=1e-4)


def _oscillator(n_steps: int, dt: float = 0.02) -> HybridProblem:
    """Damped oscillator ẍ = −ω²x − 2ζωẋ + u (ω = 2π·0.5 rad/s, ζ = 0.05) from x = 1 at rest,
    to reach x = −1 at rest at the end; effort weight 1, terminal weight 1e3."""
    w, z = math.pi, 0.05
    dyn = LinearDynamics([[0.0, 1.0], [-w * w, -2 * z * w]], [[0.0], [1.0]])
    ph = Phase(
        dyn,
        QuadraticRunningCost(np.zeros((2, 2)), [1.0], name="effort"),
        n_steps,
        dt,
        integrator="rk4",
    )
    term = QuadraticPointCost(np.diag([1e3, 1e3]), [-1.0, 0.0], name="target")
    return HybridProblem([ph], [], term, [1.0, 0.0], u_min=[-20.0], u_max=[20.0])


def test_duration_search_finds_the_global_optimum_of_a_non_convex_duration_cost():
    """J(T) of the oscillator has a minimum near each half period (T ≈ 1, 3, 5 s; the free swing
    reaches the far side then); with damping the lowest is the first. A dense scan (every 0.02 s
    from 0.4 to 4 s, each point solved exactly: the problem is LQ) is the reference. Started at
    T = 2.9 s (next to the second minimum), the coarse search lands within one grid step of the
    global minimiser and within 5 % of its J, which the local basin cannot reach."""
    s = ILQRSettings(max_iter=50, warn=False)
    scan_T = np.arange(20, 201) * 0.02
    scan_J = np.array([solve(_oscillator(int(round(T / 0.02))), settings=s).cost for T in scan_T])
    T_star, J_star = scan_T[np.argmin(scan_J)], scan_J.min()
    local = [
        i
        for i in range(1, len(scan_J) - 1)
        if scan_J[i] < scan_J[i - 1] and scan_J[i] < scan_J[i + 1]
    ]
    assert len(local) >= 2  # non-convex: at least two local minima
    start = solve(_oscillator(145), settings=s)  # 2.9 s
    grid = tuple(np.round(np.arange(0.5, 4.01, 0.25), 2))
    out = search_durations(start, {0: grid}, 0.02, s, workers=1)
    assert abs(out.result.problem.durations[0] - T_star) <= 0.25
    assert out.result.cost <= 1.05 * J_star
    second_basin = scan_J[np.abs(scan_T - 2.9) < 0.5].min()
    assert second_basin > 1.5 * J_star


def test_with_durations_and_resampling():
    pr = _oscillator(100)
    assert with_durations(pr, [1.3], 0.01).n_steps == (130,)
    u = np.arange(4.0)[:, None]
    np.testing.assert_array_equal(resample_controls(u, 8)[:, 0], [0, 0, 1, 1, 2, 2, 3, 3])
    with pytest.raises(ValueError, match="durations"):
        with_durations(pr, [1.0, 2.0], 0.01)


def test_multistart_returns_the_best_start_and_is_deterministic_across_workers():
    """Lone first brachiation from six starts (SPEC §9 push, mid-box, four seeded random): the
    best equals the lowest final cost of the continued starts, and one and two workers give
    bit-identical plans. The better optimum (J = 20.79, crocoddyl: 20.79) is found."""
    pr = phase_problem(true_params(), 1)
    starts = [initial_controls(pr, ["brachiation"]), mid_box_controls(pr)]
    starts += [
        random_controls(pr, np.random.default_rng(s)) for s in np.random.SeedSequence(0).spawn(4)
    ]
    s = ILQRSettings(max_iter=3000, lambda_init=1e-3, lambda_factor=1.2, warn=False)
    runs = [
        solve_multistart(pr, starts, s, MultiStartSettings(screen_iter=300, keep=2, workers=w))
        for w in (1, 2)
    ]
    a, b = runs
    assert a.index == b.index
    np.testing.assert_array_equal(a.best.u[0], b.best.u[0])
    np.testing.assert_array_equal(a.screened_costs, b.screened_costs)
    assert a.best.cost == np.nanmin(a.final_costs)
    assert a.best.cost == pytest.approx(20.7928, abs=2e-3)


def test_multistart_keep_within_prunes_far_starts():
    """Short lone brachiation (60 knots) from six starts screened for 10 iterations (screened J
    684.8 … 979.7, measured): ``keep = 3`` continues the three lowest; with ``keep_within =
    1.05`` only those within 5 % of the best screened J (≤ 719.1) go on, i.e. the best alone,
    and it still wins (634.115, as without the limit)."""
    pr = phase_problem(true_params(), 1, n_steps=60)
    starts = [initial_controls(pr, ["brachiation"]), mid_box_controls(pr)]
    starts += [random_controls(pr, np.random.default_rng(s)) for s in range(4)]
    s = ILQRSettings(max_iter=200, lambda_init=1e-3, lambda_factor=1.2, warn=False)
    runs = {
        kw: solve_multistart(
            pr, starts, s, MultiStartSettings(screen_iter=10, keep=3, keep_within=kw, workers=1)
        )
        for kw in (None, 1.05)
    }
    free, pruned = runs[None], runs[1.05]
    assert np.count_nonzero(np.isfinite(free.final_costs)) == 3
    assert np.count_nonzero(np.isfinite(pruned.final_costs)) == 1
    best_screened = int(np.argmin(pruned.screened_costs))
    assert pruned.index == free.index == best_screened
    assert [r is None for r in pruned.results].count(False) == 1
    assert pruned.best.cost == free.best.cost == pytest.approx(634.115, abs=1e-3)


def test_background_pool_equals_serial_and_runs_in_process_without_workers():
    """Jobs in a background worker return what they return in this process, in submission
    order; with 0 workers they run when asked; a job's exception reaches the caller."""
    pr = _oscillator(50)
    jobs = [(pr, np.full((50, 1), v), ILQRSettings(max_iter=3, warn=False)) for v in (0, 1, 2)]
    want = [_solve_one(j).cost for j in jobs]
    for workers in (0, 1):
        with BackgroundPool(workers) as pool:
            pending = [pool.submit(_solve_one, j) for j in jobs]
            assert [p.result().cost for p in pending] == want
    with BackgroundPool(1) as pool:
        bad = pool.submit(_solve_one, (pr, np.full((7, 1), 0.0), jobs[0][2]))
        with pytest.raises(ValueError):
            bad.result()
    with pytest.raises(ValueError, match="workers"):
        BackgroundPool(-1)


def _pid_after(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def test_background_pool_runs_a_job_here_when_no_worker_has_taken_it():
    """One worker busy for 2 s and its call queue full: a job asked for meanwhile runs in this
    process instead of waiting; the first ran in the worker.

    ``ProcessPoolExecutor`` hands a worker up to ``max_workers + 1`` jobs ahead; two fillers
    keep that queue full whether or not the worker has taken the busy job yet (with one
    filler the late job could be queued once the worker took the busy one: a race)."""
    with BackgroundPool(1) as pool:
        busy = pool.submit(_pid_after, 2.0)
        pool.submit(_pid_after, 0.0)
        pool.submit(_pid_after, 0.0)
        time.sleep(0.2)
        late = pool.submit(_pid_after, 0.0)
        assert late.result() == os.getpid()
        assert busy.result() != os.getpid()


def test_duration_search_screening_continues_only_the_best_points():
    """Successive halving in the duration search: on the oscillator (LQ, so one iteration
    already ranks the points) a 1-iteration screening with ``keep = 1`` finds the same best
    duration as solving every point in full, and only one point is solved beyond the
    screening (on_solve counts 15 screenings + 1 continuation)."""
    s = ILQRSettings(max_iter=50, warn=False)
    start = solve(_oscillator(145), settings=s)
    grid = tuple(np.round(np.arange(0.5, 4.01, 0.25), 2))
    full = search_durations(start, {0: grid}, 0.02, s, workers=1)
    calls = []
    halved = search_durations(
        start, {0: grid}, 0.02, s, workers=1, on_solve=lambda: calls.append(1), screen_iter=1
    )
    assert halved.result.problem.durations[0] == full.result.problem.durations[0]
    assert halved.result.cost == pytest.approx(full.result.cost, rel=1e-9)
    assert len(calls) == len(halved.costs) - 1 + 1
    with pytest.raises(ValueError, match="screen_iter"):
        search_durations(start, {0: grid}, 0.02, s, screen_iter=0)


def test_duration_search_refuses_a_start_off_its_grid_step():
    """Points are told apart by their knots and keep the unsearched phases' commands, so every
    phase of the start must be on the grid's step: a start at Δt = 0.02 s searched on a
    0.025-s grid (its 145 knots would read as the 3.625-s point) is a ValueError naming the
    phase and both steps; so is a dt that is not a positive number. A step equal to the
    grid's up to rounding (1e-14 relative) is accepted."""
    s = ILQRSettings(max_iter=5, warn=False)
    start = solve(_oscillator(145), settings=s)
    with pytest.raises(
        ValueError, match=r"phases \[0\] have steps \[0.02\] s, not the grid's dt = 0.025"
    ):
        search_durations(start, {0: (1.0,)}, 0.025, s, workers=1)
    for bad in (0.0, -0.02, math.nan, True, "0.02"):
        with pytest.raises(ValueError, match="dt must be a positive number"):
            search_durations(start, {0: (1.0,)}, bad, s, workers=1)
    assert search_durations(start, {0: (1.0,)}, 0.02 * (1 + 1e-14), s, workers=1).best in (0, 1)


def test_planner_settings_reject_bad_search_budgets():
    from agents.brachiation.planning import PlannerSettings

    for kw, name in (
        ({"search_screen_iter": 0}, "search_screen_iter"),
        ({"search_keep": 0}, "search_keep"),
        ({"search_iter": True}, "search_iter"),
        ({"n_starts": 0}, "n_starts"),
    ):
        with pytest.raises((ValueError, TypeError), match=name):
            PlannerSettings(**kw)


def test_multistart_rejects_bad_settings():
    with pytest.raises(ValueError, match="keep_within"):
        MultiStartSettings(keep_within=0.5)
    with pytest.raises(ValueError, match="keep"):
        MultiStartSettings(keep=0)
    with pytest.raises(ValueError, match="workers"):
        MultiStartSettings(workers=0)
    with pytest.raises(ValueError, match="at least one"):
        solve_multistart(_oscillator(10), [])


# --------------------------------------------------------------------------- duration search


def _oscillator(n_steps: int, dt: float = 0.02) -> HybridProblem:
    """The damped oscillator of test_planner_optimality (LQ: ẍ = −π²x − 0.1πẋ + u, from x = 1
    to x = −1 at rest; effort weight 1, terminal weight 1e3, |u| ≤ 20)."""
    w, z = math.pi, 0.05
    dyn = LinearDynamics([[0.0, 1.0], [-w * w, -2 * z * w]], [[0.0], [1.0]])
    ph = Phase(dyn, QuadraticRunningCost(np.zeros((2, 2)), [1.0]), n_steps, dt, integrator="rk4")
    term = QuadraticPointCost(np.diag([1e3, 1e3]), [-1.0, 0.0])
    return HybridProblem([ph], [], term, [1.0, 0.0], u_min=[-20.0], u_max=[20.0])


def test_with_durations_rounds_to_the_nearest_knot_and_keeps_one():
    """0.29 / 0.01 is 28.999999999999996 in floating point: the knot count is 29 (nearest),
    not 28 (truncated); a duration shorter than half a step still gets one knot."""
    assert 0.29 / 0.01 < 29  # the hand-checked rounding case
    pr = _oscillator(10)
    assert with_durations(pr, [0.29], 0.01).n_steps == (29,)
    assert with_durations(pr, [0.004], 0.01).n_steps == (1,)


def test_resample_controls_holds_the_knot_containing_each_new_centre():
    """Knot k of the new grid takes the old knot containing its centre (k + ½) N / N_new:
    8 → 4 knots: centres 1, 3, 5, 7; 3 → 2 knots: centres 0.75, 2.25 → knots 0, 2."""
    np.testing.assert_array_equal(resample_controls(np.arange(8.0)[:, None], 4)[:, 0], [1, 3, 5, 7])
    np.testing.assert_array_equal(resample_controls(np.arange(3.0)[:, None], 2)[:, 0], [0, 2])


def _capture_jobs(monkeypatch):
    """Record the jobs handed to the duration search's point solver."""
    seen: list = []
    real = durations_mod._solve_points

    def spy(jobs, *args):
        seen.extend(jobs)
        return real(jobs, *args)

    monkeypatch.setattr(durations_mod, "_solve_points", spy)
    return seen


def test_duration_search_warm_starts_from_the_lower_cost_candidate(monkeypatch):
    """A point's warm start is the lower open-loop J of the resampled best commands and the
    alternative sequence (both rolled out here): a good alternative (the optimum at 1.0 s) is
    taken at 1.0 s, a bad one (a full-box push) is not."""
    s = ILQRSettings(max_iter=3, warn=False)
    start = solve(_oscillator(145), settings=s)  # 2.9 s
    good = solve(_oscillator(50), settings=ILQRSettings(max_iter=50, warn=False)).u[0]
    for alt, want_alt in ((good, True), (np.full((50, 1), 20.0), False)):
        seen = _capture_jobs(monkeypatch)
        search_durations(start, {0: (1.0,)}, 0.02, s, alternatives={0: alt}, workers=1)
        ((pr, u0, _),) = seen
        resampled = resample_controls(start.u[0], 50)
        j_res = float(rollout(pr, [resampled]).cost[0])
        j_alt = float(rollout(pr, [resample_controls(alt, 50)]).cost[0])
        assert (j_alt < j_res) == want_alt
        np.testing.assert_array_equal(u0[0], resample_controls(alt, 50) if want_alt else resampled)


def test_duration_search_solves_each_knot_count_once():
    """Grid (2.9, 1.0, 1.0, 2.0) s at Δt = 0.02 s: 145 knots is the start (not solved again),
    50 appears twice (solved once), 100 once: two solves, three rows."""
    s = ILQRSettings(max_iter=5, warn=False)
    start = solve(_oscillator(145), settings=s)
    calls: list[int] = []
    out = search_durations(
        start, {0: (2.9, 1.0, 1.0, 2.0)}, 0.02, s, workers=1, on_solve=lambda: calls.append(1)
    )
    assert len(calls) == 2
    np.testing.assert_allclose(out.durations[:, 0], [2.9, 1.0, 2.0], rtol=1e-12)


def test_duration_search_screening_budget():
    """Successive halving on the oscillator (λ starts at 1 and shrinks by 1.6 per accepted
    step, so the solves hit a small cap): a point continued after ``screen_iter = 2`` gets the
    remaining ``max_iter − 2 = 4`` iterations, not ``max_iter`` more; ``screen_iter ≥ max_iter``
    solves every point once in full; points that converge while screened are not continued."""
    s = ILQRSettings(max_iter=6, warn=False)
    start = solve(_oscillator(145), settings=s)
    grid = (1.0, 2.0)
    calls: list[int] = []
    out = search_durations(
        start, {0: grid}, 0.02, s, workers=1, on_solve=lambda: calls.append(1), screen_iter=2
    )
    assert out.result.status == 2 and out.result.nit == 4
    assert len(calls) == 2 + 1
    calls.clear()
    same = search_durations(
        start, {0: grid}, 0.02, s, workers=1, on_solve=lambda: calls.append(1), screen_iter=6
    )
    full = search_durations(start, {0: grid}, 0.02, s, workers=1)
    assert len(calls) == 2
    np.testing.assert_array_equal(same.costs, full.costs)
    calls.clear()
    loose = search_durations(
        start, {0: grid}, 0.02, ILQRSettings(max_iter=200, warn=False), workers=1,
        on_solve=lambda: calls.append(1), screen_iter=100,
    )  # fmt: skip
    assert loose.result.status in (0, 1) and loose.result.nit <= 100  # converged when screened
    assert len(calls) == 2


# --------------------------------------------------------------------------- multi-start


def _r(cost, status=2):
    return SimpleNamespace(cost=cost, status=status)


def test_kept_starts_order_ties_failures_and_the_keep_within_limit():
    """Hand-computed: lowest J first, ties by index, a NaN J ranks as a failure (last); the
    keep_within limit is ``keep_within · max(J_best, 0)`` (a negative best keeps J ≤ 0)."""
    assert kept_starts([_r(2.0), _r(1.0), _r(1.0)], 1) == [1]
    assert kept_starts([_r(3.0), _r(1.0), _r(1.0), _r(math.nan), _r(2.0)], 3) == [1, 2, 4]
    assert kept_starts([_r(math.nan), _r(2.0), _r(1.0)], 2) == [2, 1]
    assert kept_starts([_r(-1.0), _r(-0.5), _r(5.0)], 3, keep_within=2.0) == [0, 1]
    assert kept_starts([_r(1.0), _r(2.0), _r(2.5)], 3, keep_within=2.0) == [0, 1]


def test_finish_multistart_continues_only_capped_starts_and_picks_the_best_final(monkeypatch):
    """Stub solver (continuation J by hand): screened J 1.0, 1.1 (both at the cap) and 1.2
    (converged); only the two capped starts are continued, to 0.9 and 0.5; the winner is
    start 1, the best *final* J, not start 0, the best screened J."""
    firsts = [_r(1.0), _r(1.1), _r(1.2, status=0)]
    after = {id(firsts[0]): 0.9, id(firsts[1]): 0.5}
    continued: list = []

    def stub(jobs, workers=None, on_done=None):
        continued.extend(u0 for _, u0, _ in jobs)
        return [_r(after[id(u0)], status=0) for _, u0, _ in jobs]

    monkeypatch.setattr(multistart_mod, "solve_many", stub)
    ms = MultiStartSettings(screen_iter=5, keep=3, keep_within=None, workers=1)
    (out,) = finish_multistart([(None, firsts)], [firsts], ILQRSettings(warn=False), ms)
    assert continued == firsts[:2]
    assert out.index == 1 and out.best.cost == 0.5
    np.testing.assert_array_equal(out.final_costs, [0.9, 0.5, 1.2])
    assert out.results[2] is firsts[2]


def test_screening_never_exceeds_the_solvers_own_budget(monkeypatch):
    """The screening budget is ``min(screen_iter, max_iter)`` (300 against 3 here)."""
    seen: list = []

    def stub(jobs, workers=None, on_done=None):
        seen.extend(jobs)
        return [_r(1.0) for _ in jobs]

    monkeypatch.setattr(multistart_mod, "solve_many", stub)
    screen_multistart(
        [(None, [0, 1])], ILQRSettings(max_iter=3), MultiStartSettings(screen_iter=300, workers=1)
    )
    assert [(job[2].max_iter, job[2].warn) for job in seen] == [(3, False), (3, False)]


def test_resolve_workers_rejects_a_bool():
    assert resolve_workers(2) == 2
    for bad in (True, False, 0, 1.5):
        with pytest.raises(ValueError, match="workers"):
            resolve_workers(bad)
