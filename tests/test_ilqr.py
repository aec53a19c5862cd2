"""Tests of the hybrid iLQR (agents.control.ilqr) and the problem description (agents.control.ocp).

References used:

* single-phase LQ: the discrete Riccati recursion (gains and optimal cost x0ᵀP0x0/2);
* two-phase LQ with a non-trivial linear transition and via-point cost: the exact optimum of
  the stacked least-squares problem (unconstrained: ``numpy.linalg.lstsq``; box-limited:
  ``scipy.optimize.lsq_linear``), computed by an independent simulation in this file;
* box QP: enumeration of all active sets (exact for small n);
* mutation-pass tests (end of file): hand-solved box QPs with H = I, the closed form of one
  regularised LQ knot, Tassa's λ schedule by hand, the stopping rule's documented bounds.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from helpers import Pendulum, central_diff
from scipy.optimize import lsq_linear

import agents.control.ilqr as ilqr_mod
from agents.control.boxqp import BoxQPSettings, box_qp
from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import (
    ILQRConvergenceWarning,
    ILQRResult,
    ILQRSettings,
    Linearization,
    _stages,
    backward_pass,
    converged,
    line_search,
    linearize,
    rollout,
    solve,
)
from agents.control.models import LinearDynamics
from agents.control.ocp import HybridProblem, IdentityTransition, LinearTransition, Phase, Switch


# --------------------------------------------------------------------------------------
# problems
# --------------------------------------------------------------------------------------
def pendulum_problem(u_max=3.0, n_steps=200, dt=0.02) -> HybridProblem:
    ph = Phase(
        Pendulum(), QuadraticRunningCost(np.zeros((2, 2)), [0.01], name="effort"), n_steps, dt
    )
    term = QuadraticPointCost(np.diag([100.0, 10.0]), [np.pi, 0.0], name="upright")
    return HybridProblem([ph], [], term, [0.0, 0.0], u_min=[-u_max], u_max=[u_max])


def random_lq(rng, n_x=4, n_u=2):
    Ac = 0.5 * rng.normal(size=(n_x, n_x))
    Bc = rng.normal(size=(n_x, n_u))
    return Ac, Bc


def spd(rng, n, scale=1.0):
    M = rng.normal(size=(n, n))
    return scale * (M @ M.T / n + 0.5 * np.eye(n))


def two_phase_lq(rng, u_min=None, u_max=None):
    """Two linear phases, a random transition Δ(x) = Gx + c and quadratic costs with references."""
    n_x, n_u = 4, 2
    A1, B1 = random_lq(rng, n_x, n_u)
    A2, B2 = random_lq(rng, n_x, n_u)
    G = np.eye(n_x) + 0.5 * rng.normal(size=(n_x, n_x))
    c = rng.normal(size=n_x)
    ph1 = Phase(
        LinearDynamics(A1, B1),
        QuadraticRunningCost(
            spd(rng, n_x, 0.5), spd(rng, n_u, 0.2), rng.normal(size=n_x), rng.normal(size=n_u)
        ),
        30,
        0.03,
    )
    ph2 = Phase(
        LinearDynamics(A2, B2, c=0.3 * rng.normal(size=n_x)),
        QuadraticRunningCost(spd(rng, n_x, 0.5), spd(rng, n_u, 0.2), rng.normal(size=n_x)),
        20,
        0.05,
    )
    sw = Switch(
        LinearTransition(G, c), QuadraticPointCost(spd(rng, n_x, 5.0), rng.normal(size=n_x))
    )
    term = QuadraticPointCost(spd(rng, n_x, 10.0), rng.normal(size=n_x))
    return HybridProblem([ph1, ph2], [sw], term, rng.normal(size=n_x), u_min=u_min, u_max=u_max)


def lq_residuals(problem: HybridProblem, U: np.ndarray) -> np.ndarray:
    """Residual vector r(U) with J = ‖r‖², by an independent Euler simulation (eq. 12, 16)."""
    r = []
    x = problem.x0.copy()
    k0 = 0
    for j, ph in enumerate(problem.phases):
        dyn, cost, dt = ph.dynamics, ph.running_cost, ph.dt
        Cq = np.linalg.cholesky(cost.Q).T
        Cr = np.linalg.cholesky(cost.R).T
        for k in range(ph.n_steps):
            u = U[k0 + k]
            r.append(np.sqrt(dt) * Cq @ (x - cost.x_ref))
            r.append(np.sqrt(dt) * Cr @ (u - cost.u_ref))
            x = x + dt * (dyn.A @ x + dyn.B @ u + dyn.c)
        k0 += ph.n_steps
        pc = problem.switches[j].via_cost if j < problem.n_phases - 1 else problem.terminal_cost
        r.append(np.linalg.cholesky(pc.Q).T @ (x - pc.x_ref))
        if j < problem.n_phases - 1:
            tr = problem.switches[j].transition
            x = tr.G @ x + tr.c
    return np.concatenate(r)


def lq_reference(problem: HybridProblem, bounded: bool):
    M, n_u = sum(problem.n_steps), problem.n_u
    U0 = np.zeros((M, n_u))
    r0 = lq_residuals(problem, U0)
    J = np.empty((r0.size, M * n_u))
    for i in range(M * n_u):
        e = np.zeros(M * n_u)
        e[i] = 1.0
        J[:, i] = lq_residuals(problem, e.reshape(M, n_u)) - r0
    if bounded:
        lo = np.tile(problem.u_min, M)
        hi = np.tile(problem.u_max, M)
        sol = lsq_linear(J, -r0, bounds=(lo, hi), tol=1e-14, method="bvls")
        u = sol.x
    else:
        u = np.linalg.lstsq(J, -r0, rcond=None)[0]
    return u.reshape(M, n_u), float(np.sum((r0 + J @ u) ** 2))


# --------------------------------------------------------------------------------------
# LQ references
# --------------------------------------------------------------------------------------
#: λ0 = 0: the first backward pass is the unregularised Newton step, which solves an LQ
#: problem exactly, so the solution is exact up to round-off for any random instance (with the
#: default λ0 = 1 the solver stops at its tolerances, and the controls' agreement with the
#: reference then depends on the instance's conditioning: 1e-5 held for some seeds only).
EXACT_LQ = ILQRSettings(lambda_init=0.0)


def test_lq_single_phase_matches_riccati(rng):
    n_x, n_u, N, dt = 4, 2, 50, 0.02
    Ac, Bc = random_lq(rng, n_x, n_u)
    Q, R, Qf = spd(rng, n_x), spd(rng, n_u, 0.1), spd(rng, n_x, 10.0)
    ph = Phase(LinearDynamics(Ac, Bc), QuadraticRunningCost(Q, R), N, dt)
    problem = HybridProblem([ph], [], QuadraticPointCost(Qf), rng.normal(size=n_x))
    res = solve(problem, settings=EXACT_LQ)
    assert res.success
    # discrete Riccati with the cost Hessians (h = xᵀQx + uᵀRu ⇒ ∇² = 2Q, 2R) times Δt
    A, B = np.eye(n_x) + dt * Ac, dt * Bc
    P = 2 * Qf
    gains = []
    for _ in range(N):
        K = np.linalg.solve(2 * dt * R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = 2 * dt * Q + A.T @ P @ (A - B @ K)
    gains = gains[::-1]
    # tolerance: round-off only (the LQ problem is solved exactly by one unregularised pass)
    assert res.cost == pytest.approx(0.5 * problem.x0 @ P @ problem.x0, rel=1e-10)
    np.testing.assert_allclose(res.L[0], -np.array(gains), atol=1e-9)
    # the nominal is the Riccati closed loop (round-off: the first step is the exact LQ step)
    x = problem.x0.copy()
    for k in range(N):
        np.testing.assert_allclose(res.u[0][k], -gains[k] @ x, atol=1e-9)
        x = A @ x + B @ res.u[0][k]


def test_lq_predicted_decrease_equals_the_actual_decrease(rng):
    """The quadratic model's predicted decrease is the stopping rule's first condition and the
    line search's yardstick. On an LQ problem the model is exact: from any start, the full
    step's prediction −(dV₁ + dV₂) equals the actual J(ū) − J(ū + l) (the exact optimum, so
    also J(ū) − J*), the first step is accepted at α = 1 with actual / predicted = 1, and at the
    optimum nothing is predicted. Tolerances: round-off of sums over 50 knots."""
    n_x, n_u, N, dt = 4, 2, 50, 0.02
    Ac, Bc = random_lq(rng, n_x, n_u)
    Q, R, Qf = spd(rng, n_x), spd(rng, n_u, 0.1), spd(rng, n_x, 10.0)
    ph = Phase(LinearDynamics(Ac, Bc), QuadraticRunningCost(Q, R), N, dt)
    problem = HybridProblem([ph], [], QuadraticPointCost(Qf), rng.normal(size=n_x))
    u0 = rng.normal(size=(N, n_u))
    start = rollout(problem, u0).trajectory(0)
    bp = backward_pass(linearize(problem, start), u0, problem.u_min, problem.u_max, 0.0)
    predicted = -(bp.dV[0] + bp.dV[1])
    stepped = rollout(problem, u0, start.x, bp.l, bp.L, [1.0]).trajectory(0)
    actual = start.cost - stepped.cost
    assert predicted > 0
    assert predicted == pytest.approx(actual, rel=1e-9)
    # at the exact LQ step l = −Q_uu⁻¹Q_u, dV₁ = −Σ Q_uᵀQ_uu⁻¹Q_u and dV₂ = −dV₁/2: a model
    # without the ½ on dV₂ would predict 0 above; a flipped sign, a negative decrease.
    # Half the step: the model's α dV₁ + α² dV₂ at α = ½ is exact too.
    half = rollout(problem, u0, start.x, bp.l, bp.L, [0.5]).trajectory(0)
    assert -(0.5 * bp.dV[0] + 0.25 * bp.dV[1]) == pytest.approx(start.cost - half.cost, rel=1e-9)
    res = solve(problem, u0, settings=EXACT_LQ)
    first = res.history[0]
    assert first.accepted and first.alpha == 1.0
    assert first.improvement / first.expected == pytest.approx(1.0, rel=1e-9)
    assert first.expected_full == pytest.approx(start.cost - res.cost, rel=1e-9)
    assert abs(res.history[-1].expected_full) <= 1e-9 * (1 + abs(res.cost))


def test_two_phase_lq_matches_least_squares(rng):
    """The switch update S⁻ = ΓᵀS⁺Γ + ψ_xx, s⁻ = Γᵀs⁺ + ψ_x gives the exact LQ optimum."""
    problem = two_phase_lq(rng)
    res = solve(problem, settings=EXACT_LQ)
    assert res.success
    u_ref, J_ref = lq_reference(problem, bounded=False)
    assert res.cost == pytest.approx(J_ref, rel=1e-9)
    np.testing.assert_allclose(res.u_stacked, u_ref, atol=1e-7)
    # the Γ-propagated value gradient at x0 is ∂J*/∂x0 (envelope): check by finite differences
    lin = linearize(problem, rollout(problem, res.u_stacked).trajectory(0))
    bp = backward_pass(lin, res.u_stacked, problem.u_min, problem.u_max, 0.0)
    fd = central_diff(
        lambda x0: lq_reference(_with_x0(problem, x0), bounded=False)[1], problem.x0, eps=1e-5
    )
    np.testing.assert_allclose(bp.Vx0, fd, rtol=1e-5, atol=1e-6)


def _with_x0(problem, x0):
    import dataclasses

    return dataclasses.replace(problem, x0=x0)


def test_two_phase_lq_box_matches_bounded_least_squares(rng):
    """With binding limits iLQR + box QP reaches the optimum of the convex box-constrained QP."""
    problem = two_phase_lq(rng, u_min=[-0.8, -0.5], u_max=[0.8, 0.4])
    res = solve(problem, settings=ILQRSettings(tol_grad=1e-9, tol_expected=1e-13))
    u_ref, J_ref = lq_reference(problem, bounded=True)
    assert np.any(np.isclose(u_ref, problem.u_min) | np.isclose(u_ref, problem.u_max))
    assert res.cost == pytest.approx(J_ref, rel=1e-7)
    np.testing.assert_allclose(res.u_stacked, u_ref, atol=1e-4)


# --------------------------------------------------------------------------------------
# nonlinear behaviour
# --------------------------------------------------------------------------------------
def test_pendulum_swing_up_converges_with_binding_limits():
    problem = pendulum_problem(u_max=3.0)
    res = solve(problem)
    assert res.success, res.message
    assert abs(res.x[0][-1, 0] - np.pi) < 0.01 and abs(res.x[0][-1, 1]) < 0.05
    u = res.u[0]
    assert np.all(u >= -3.0) and np.all(u <= 3.0)
    assert np.mean(np.isclose(np.abs(u), 3.0)) > 0.2  # the limits bind
    # feedback only on free dimensions: zero gains exactly where the box QP clamps, which
    # here is every saturated knot, and nowhere else
    sat = np.isclose(np.abs(u[:, 0]), 3.0)
    zero_gain = np.abs(res.L[0]).max(axis=(1, 2)) == 0.0
    np.testing.assert_array_equal(zero_gain, sat)
    # the feedback law stays in the box for perturbed states
    law = FeedbackPlan.from_result(res)
    for k in range(0, 200, 7):
        uk = law.command(0, k * res.dt[0], res.x[0][k] + np.array([0.5, -2.0]))
        assert -3.0 <= uk[0] <= 3.0


def test_cost_never_increases_across_iterations():
    res = solve(pendulum_problem(u_max=3.0))
    costs = [r.cost for r in res.history]
    assert np.all(np.diff(costs) <= 0.0)
    accepted = [r for r in res.history if r.accepted]
    assert all(r.improvement >= 0 for r in accepted)


def test_warm_start_needs_fewer_iterations():
    problem = pendulum_problem(u_max=3.0)
    first = solve(problem)
    changed = problem.scaled([1.05])
    cold = solve(changed)
    warm = solve(changed, first)
    assert warm.success and cold.success
    assert warm.nit < cold.nit
    assert warm.cost <= cold.cost * (1 + 1e-3)


def test_non_convergence_warns_and_sets_success_false():
    with pytest.warns(ILQRConvergenceWarning, match="did not converge"):
        res = solve(pendulum_problem(), settings=ILQRSettings(max_iter=3))
    assert not res.success and res.status == 2
    assert res.message == ILQRResult.MESSAGES[2] and res.nit == 3


def test_callback_receives_records_and_can_stop():
    seen = []

    def cb(rec):
        seen.append(rec)
        return len(seen) >= 2

    with pytest.warns(ILQRConvergenceWarning):
        res = solve(pendulum_problem(), callback=cb)
    assert res.status == 5 and len(seen) == 2 and res.nit == 2
    assert seen[0].t_linearize >= 0 and seen[0].t_backward > 0 and seen[0].t_line_search > 0


def test_batched_rollout_equals_single_rollouts(rng):
    problem = two_phase_lq(rng, u_min=[-0.5, -0.5], u_max=[0.5, 0.5])
    M = sum(problem.n_steps)
    u = rng.uniform(-0.4, 0.4, size=(M, 2))
    nominal = rollout(problem, u).trajectory(0)
    l = rng.normal(size=(M, 2)) * 0.3  # noqa: E741
    L = rng.normal(size=(M, 2, 4)) * 0.1
    alphas = [1.0, 0.3, 0.01]
    batch = rollout(problem, u, x_nom=nominal.x, l=l, L=L, alphas=alphas)
    for i, a in enumerate(alphas):
        single = rollout(problem, u, x_nom=nominal.x, l=l, L=L, alphas=[a]).trajectory(0)
        assert batch.cost[i] == pytest.approx(single.cost, rel=1e-12)
        np.testing.assert_allclose(batch.x[1][i], single.x[1], atol=1e-12)
    # with L = 0 the closed loop is the open loop of clip(ū + α l)
    ol = rollout(problem, np.clip(u + 0.3 * l, -0.5, 0.5)).trajectory(0)
    cl = rollout(problem, u, x_nom=nominal.x, l=l, L=np.zeros_like(L), alphas=[0.3]).trajectory(0)
    assert cl.cost == pytest.approx(ol.cost, rel=1e-12)
    # the switch applies Δ to the pre-switch state
    tr = problem.switches[0].transition
    np.testing.assert_allclose(nominal.x[1][0], tr.G @ nominal.x[0][-1] + tr.c, atol=1e-12)


def test_result_fields_and_cost_terms(rng):
    problem = two_phase_lq(rng)
    res = solve(problem)
    assert [x.shape for x in res.x] == [(31, 4), (21, 4)]
    assert [L.shape for L in res.L] == [(30, 2, 4), (20, 2, 4)]
    np.testing.assert_allclose(res.switching_times, [30 * 0.03])
    assert res.final_time == pytest.approx(30 * 0.03 + 20 * 0.05)
    np.testing.assert_allclose(res.t[1][[0, -1]], [0.9, 1.9])
    assert sum(res.cost_terms.values()) == pytest.approx(res.cost, rel=1e-12)
    assert sum(res.phase_costs) == pytest.approx(res.cost, rel=1e-12)
    assert {
        "phase0.quadratic_x",
        "phase1.quadratic_u",
        "switch1.quadratic",
        "terminal.quadratic",
    } <= set(res.cost_terms)


# --------------------------------------------------------------------------------------
# box QP
# --------------------------------------------------------------------------------------
def brute_force_box_qp(H, g, lo, hi):
    n = g.size
    best, best_x = np.inf, None
    for assign in itertools.product((0, 1, 2), repeat=n):  # 0 free, 1 lower, 2 upper
        x = np.zeros(n)
        fixed = np.array([a != 0 for a in assign])
        if any(
            (a == 1 and not np.isfinite(lo[i])) or (a == 2 and not np.isfinite(hi[i]))
            for i, a in enumerate(assign)
        ):
            continue
        for i, a in enumerate(assign):
            if a == 1:
                x[i] = lo[i]
            elif a == 2:
                x[i] = hi[i]
        fr = ~fixed
        if fr.any():
            x[fr] = np.linalg.solve(H[np.ix_(fr, fr)], -(g[fr] + H[np.ix_(fr, fixed)] @ x[fixed]))
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            v = 0.5 * x @ H @ x + g @ x
            if v < best:
                best, best_x = v, x
    return best_x, best


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_box_qp_matches_brute_force(rng, n):
    for _ in range(40):
        H = spd(rng, n)
        g = 2.0 * rng.normal(size=n)
        lo = -rng.uniform(0.1, 1.0, size=n)
        hi = rng.uniform(0.1, 1.0, size=n)
        lo[rng.random(n) < 0.2] = -np.inf
        hi[rng.random(n) < 0.2] = np.inf
        x0 = rng.normal(size=n)
        res = box_qp(H, g, lo, hi, x0)
        assert res.status >= 1, res.message
        x_ref, v_ref = brute_force_box_qp(H, g, lo, hi)
        v = 0.5 * res.x @ H @ res.x + g @ res.x
        assert v == pytest.approx(v_ref, rel=1e-8, abs=1e-10)
        np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
        assert np.all(res.x >= lo) and np.all(res.x <= hi)
        at_bound = np.isclose(res.x, lo) | np.isclose(res.x, hi)
        assert np.all(res.free | at_bound)


def test_box_qp_unbounded_and_indefinite():
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    g = np.array([1.0, -1.0])
    res = box_qp(H, g, [-np.inf] * 2, [np.inf] * 2)
    assert res.status == 3
    np.testing.assert_allclose(res.x, -np.linalg.solve(H, g))
    bad = box_qp(np.array([[1.0, 0.0], [0.0, -1.0]]), g, [-1.0, -1.0], [1.0, 1.0])
    assert bad.status == -1


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------
def _phase(n_x=2, n_u=1, n_steps=10, dt=0.1):
    return Phase(
        LinearDynamics(np.eye(n_x), np.ones((n_x, n_u))),
        QuadraticRunningCost(np.eye(n_x), np.eye(n_u)),
        n_steps,
        dt,
    )


BAD_PROBLEMS = [
    (lambda: Phase(_phase().dynamics, _phase().running_cost, 0, 0.1), "n_steps"),
    (lambda: Phase(_phase().dynamics, _phase().running_cost, 2.5, 0.1), "n_steps"),
    (lambda: Phase(_phase().dynamics, _phase().running_cost, 10, -0.1), "dt"),
    (lambda: Phase(_phase().dynamics, _phase().running_cost, 10, 0.0), "Phase.dt"),
    (lambda: Switch(IdentityTransition(2), object()), "via_cost"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0], u_min=[np.inf]), r"\+inf"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0], u_max=[-np.inf]), r"-inf"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0], u_max=[np.nan]), "NaN"),
    (lambda: Phase(_phase().dynamics, _phase().running_cost, 10, float("nan")), "dt"),
    (lambda: Phase(object(), _phase().running_cost, 10, 0.1), "n_x"),
    (lambda: Phase(_phase().dynamics, object(), 10, 0.1), "running_cost"),
    (lambda: Switch(object()), "transition"),
    (lambda: HybridProblem([], [], None, [0.0, 0.0]), "phases"),
    (lambda: HybridProblem([_phase(), _phase()], [], None, [0.0, 0.0]), "len\\(switches\\)"),
    (lambda: HybridProblem([_phase()], [Switch(IdentityTransition(2))], None, [0, 0]), "switches"),
    (
        lambda: HybridProblem(
            [_phase(), _phase(n_x=3)], [Switch(IdentityTransition(2))], None, [0.0, 0.0]
        ),
        "share",
    ),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0, 0.0]), "x0"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, np.nan]), "x0"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0], u_min=[1.0], u_max=[0.0]), "u_min"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0], u_min=[0.0, 0.0]), "u_min"),
    (lambda: HybridProblem([_phase()], [], object(), [0.0, 0.0]), "terminal_cost"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0]).scaled([0.0]), "beta"),
    (lambda: HybridProblem([_phase()], [], None, [0.0, 0.0]).scaled([1.0, 1.0]), "beta"),
    (lambda: solve(HybridProblem([_phase()], [], None, [0.0, 0.0]), np.zeros((9, 1))), "shape"),
    (lambda: ILQRSettings(reg_type=3), "reg_type"),
    (lambda: ILQRSettings(alphas=(1.0, 2.0)), "alphas"),
    (lambda: ILQRSettings(lambda_factor=1.0), "lambda_factor"),
    (lambda: ILQRSettings(max_iter=-1), "max_iter"),
]


@pytest.mark.parametrize("make, match", BAD_PROBLEMS, ids=[m for _, m in BAD_PROBLEMS])
def test_bad_definitions_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_problem_scaling_and_splitting():
    problem = HybridProblem(
        [_phase(n_steps=10, dt=0.1), _phase(n_steps=5, dt=0.2)],
        [Switch(IdentityTransition(2))],
        None,
        [1.0, 0.0],
    )
    sc = problem.scaled([2.0, 0.5])
    np.testing.assert_allclose(sc.dts, [0.05, 0.4])
    np.testing.assert_allclose(sc.switching_times, [0.5])
    assert sc.final_time == pytest.approx(2.5)
    parts = problem.split_controls(np.arange(15.0).reshape(15, 1))
    assert [p.shape for p in parts] == [(10, 1), (5, 1)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = solve(problem, parts)
    assert res.success


def test_equal_bounds_are_a_box_of_one_command():
    """u_min == u_max is a valid (degenerate) box: the problem builds, has bounds, and clip maps
    every command to that value (by hand: 0.5)."""
    problem = HybridProblem([_phase()], [], None, [0.0, 0.0], u_min=[0.5], u_max=[0.5])
    assert problem.has_bounds
    np.testing.assert_array_equal(problem.clip(np.array([[-3.0], [0.5], [7.0]])), [[0.5]] * 3)


# --------------------------------------------------------------------------------------
# mutation pass: the box QP's stopping rules, statuses and knobs
# --------------------------------------------------------------------------------------
def test_box_qp_settings_defaults_are_tassas_and_bad_input_is_refused():
    """The defaults are those of Tassa's ``boxQP.m`` (``options = [100 1e-8 1e-8 0.6 1e-22 0.1
    0]``: maxIter, minGrad, minRelImprove, stepDec, minStep, Armijo); a step_dec of 1 would
    never shorten the Armijo step and an inverted box has no feasible point, so both raise."""
    s = BoxQPSettings()
    assert s.kernel_args == (100, 1e-8, 1e-8, 0.6, 1e-22, 0.1)
    with pytest.raises(ValueError, match="step_dec"):
        BoxQPSettings(step_dec=1.0)
    with pytest.raises(ValueError, match="lower must be <= upper"):
        box_qp(np.eye(2), np.zeros(2), [0.0, 1.0], [1.0, 0.5])


def test_box_qp_statuses_by_hand():
    """Hand-solved 2-d QPs with H = I (minimiser clip(−g)), exact in binary:

    * interior optimum x* = (0.5, −0.25): one full Newton step lands on it, the second
      iteration sees a zero free gradient (status 5, n_iter 2); a start 1e-6 off x* (as the
      iLQR warm start l gives) still takes that step, so x* comes back to round-off, not 1e-6;
    * g = (2, −2) in [−1, 1]²: the first step is cut to (−1, 1), where both gradients point
      out of the box (status 6, both dimensions clamped);
    * x* = (−1, 0.3) with the first coordinate on its lower bound with zero gradient: that
      coordinate stays free (Tassa's rule clamps only where the gradient points outwards,
      ``grad > 0`` at the lower bound), so feedback is kept on it;
    * max_iter = 1: one step, then status 1 (a success code, ``>= 1``), x already optimal.
    """
    H, lo, hi = np.eye(2), [-1.0, -1.0], [1.0, 1.0]
    g = np.array([-0.5, 0.25])
    res = box_qp(H, g, lo, hi)
    assert (res.status, res.n_iter) == (5, 2)
    np.testing.assert_array_equal(res.x, [0.5, -0.25])
    near = box_qp(H, g, lo, hi, x0=[0.5 + 1e-6, -0.25 - 1e-6])
    np.testing.assert_allclose(near.x, [0.5, -0.25], atol=1e-14)
    allc = box_qp(H, np.array([2.0, -2.0]), lo, hi)
    assert allc.status == 6 and allc.message == "all dimensions are clamped"
    np.testing.assert_array_equal(allc.x, [-1.0, 1.0])
    np.testing.assert_array_equal(allc.free, [False, False])
    edge = box_qp(H, np.array([1.0, -0.3]), lo, hi, x0=[-1.0, 0.0])
    np.testing.assert_allclose(edge.x, [-1.0, 0.3], atol=1e-15)
    np.testing.assert_array_equal(edge.free, [True, True])
    one = box_qp(H, g, lo, hi, settings=BoxQPSettings(max_iter=1))
    assert one.status == 1 and one.n_iter == 1
    np.testing.assert_array_equal(one.x, [0.5, -0.25])


# --------------------------------------------------------------------------------------
# mutation pass: the backward pass against the closed form of one LQ knot
# --------------------------------------------------------------------------------------
def _knot_model(rng, M=1, n_x=3, n_u=2):
    """A hand-made :class:`Linearization` of ``M`` knots (random A, B, cost derivatives; one phase)."""
    A = np.eye(n_x) + 0.1 * rng.normal(size=(M, n_x, n_x))
    B = 0.3 * rng.normal(size=(M, n_x, n_u))
    hxx = np.stack([spd(rng, n_x, 0.1) for _ in range(M)])
    huu = np.stack([spd(rng, n_u, 0.1) for _ in range(M)])
    return Linearization(
        A=A,
        B=B,
        f=np.zeros((M, n_x)),
        hx=0.1 * rng.normal(size=(M, n_x)),
        hu=rng.normal(size=(M, n_u)),
        hxx=hxx,
        hux=0.05 * rng.normal(size=(M, n_u, n_x)),
        huu=huu,
        starts=np.array([0, M], dtype=np.int64),
        G=np.zeros((0, n_x, n_x)),
        psix=np.zeros((0, n_x)),
        psixx=np.zeros((0, n_x, n_x)),
        phix=rng.normal(size=n_x),
        phixx=spd(rng, n_x, 2.0),
        dt_knot=np.full(M, 0.1),
    )


@pytest.mark.parametrize("reg_type", [1, 2])
def test_backward_pass_one_knot_matches_the_regularised_closed_form(rng, reg_type):
    """One knot, no active bound, λ = 0.7: Q_u = h_u + Bᵀφ_x, Q_uu = h_uu + Bᵀφ_xxB,
    Q_ux = h_ux + Bᵀφ_xxA by hand (numpy), then Tassa's regularised step
    ``l = −Q̃_uu⁻¹Q_u``, ``L = −Q̃_uu⁻¹Q̃_ux`` with Q̃_uu = Q_uu + λI, Q̃_ux = Q_ux (reg_type 1)
    or Q̃_uu = Q_uu + λBᵀB, Q̃_ux = Q_ux + λBᵀA (reg_type 2), and the expected-improvement
    terms dV = (lᵀQ_u, ½ lᵀQ_uu l) with the *unregularised* Q_uu (iLQG.m). Round-off tolerances."""
    lin = _knot_model(rng)
    lam = 0.7
    A, B = lin.A[0], lin.B[0]
    Qu = lin.hu[0] + B.T @ lin.phix
    Quu = lin.huu[0] + B.T @ lin.phixx @ B
    Qux = lin.hux[0] + B.T @ lin.phixx @ A
    if reg_type == 1:
        QuuF, QuxF = Quu + lam * np.eye(2), Qux
    else:
        QuuF, QuxF = Quu + lam * B.T @ B, Qux + lam * B.T @ A
    l_ref = -np.linalg.solve(QuuF, Qu)
    L_ref = -np.linalg.solve(QuuF, QuxF)
    s = ILQRSettings(reg_type=reg_type)
    for bound in (np.inf, 50.0):  # plain Newton path and projected-Newton path
        bp = backward_pass(lin, np.zeros((1, 2)), [-bound] * 2, [bound] * 2, lam, s)
        assert not bp.diverged
        np.testing.assert_allclose(bp.l[0], l_ref, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(bp.L[0], L_ref, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(
            bp.dV, [l_ref @ Qu, 0.5 * l_ref @ Quu @ l_ref], rtol=1e-10, atol=1e-13
        )


def test_backward_pass_box_qp_limits_and_divergence_at_the_first_knot(rng):
    """A box QP that stops at its iteration cap (status 1) has a valid step: the backward pass
    goes on, and with bounds far away the one Newton step is the unconstrained one
    ``−Q_uu⁻¹Q_u`` (λ = 0, by hand). An indefinite h_uu at the *first* knot (knot 0, the last
    one the recursion reaches) is reported as divergence there."""
    lin = _knot_model(rng, M=2)
    B = lin.B[1]
    Qu = lin.hu[1] + B.T @ lin.phix
    Quu = lin.huu[1] + B.T @ lin.phixx @ B
    capped = ILQRSettings(boxqp=BoxQPSettings(max_iter=1))
    bp = backward_pass(lin, np.zeros((2, 2)), [-50.0] * 2, [50.0] * 2, 0.0, capped)
    assert not bp.diverged and bp.diverged_at == -1
    np.testing.assert_allclose(bp.l[1], -np.linalg.solve(Quu, Qu), rtol=1e-10)
    lin.huu[0] = -100.0 * np.eye(2)
    bad = backward_pass(lin, np.zeros((2, 2)), [-1.0] * 2, [1.0] * 2, 0.0)
    assert bad.diverged and bad.diverged_at == 0


# --------------------------------------------------------------------------------------
# mutation pass: solve's schedule, statuses, polish and final gains
# --------------------------------------------------------------------------------------
def _single_lq(rng, N=50, dt=0.02):
    n_x, n_u = 4, 2
    Ac, Bc = random_lq(rng, n_x, n_u)
    Q, R, Qf = spd(rng, n_x), spd(rng, n_u, 0.1), spd(rng, n_x, 10.0)
    ph = Phase(LinearDynamics(Ac, Bc), QuadraticRunningCost(Q, R), N, dt)
    problem = HybridProblem([ph], [], QuadraticPointCost(Qf), rng.normal(size=n_x))
    A, B = np.eye(n_x) + dt * Ac, dt * Bc
    P, gains = 2 * Qf, []
    for _ in range(N):  # discrete Riccati, as in test_lq_single_phase_matches_riccati
        K = np.linalg.solve(2 * dt * R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = 2 * dt * Q + A.T @ P @ (A - B @ K)
    return problem, -np.array(gains[::-1]), 0.5 * problem.x0 @ P @ problem.x0


def test_default_settings_lq_ends_on_the_exact_optimum_with_its_own_gains(rng):
    """With the default λ0 = 1 the loop stops at its tolerances, short of the optimum; the
    polish (the full Newton step at the regulariser floor) then lands on the exact LQ optimum
    (Riccati cost to 1e-12), and the final gains are recomputed at that nominal with λ = 0:
    the Riccati gains to round-off, and a feed-forward l ≈ 0 (nothing left to gain). Without
    the polish the cost is off by ~1e-9 relative; gains with λ = 1e-6, off by ~1e-7."""
    problem, gains, J_ref = _single_lq(rng)
    res = solve(problem)
    assert res.success and res.status == 0
    assert res.cost == pytest.approx(J_ref, rel=1e-12)
    np.testing.assert_allclose(res.L[0], gains, atol=1e-10)
    np.testing.assert_allclose(res.l[0], 0.0, atol=1e-10)


def _pinned_problem():
    """Cost (u − 10)² per knot on u ∈ [−1, 1], no state cost: the optimum is u = 1 everywhere,
    every knot clamped at the upper bound (so l = 0 and L = 0 there)."""
    ph = Phase(
        LinearDynamics(np.zeros((1, 1)), np.ones((1, 1))),
        QuadraticRunningCost(np.zeros((1, 1)), [1.0], u_ref=[10.0]),
        5,
        0.1,
    )
    return HybridProblem([ph], [], None, [0.0], u_min=[-1.0], u_max=[1.0])


def test_pinned_optimum_ends_with_status_1_by_tassas_lambda_schedule():
    """From u = 0 the first step (α = 1) reaches the bound; after that the step is l = 0, which
    predicts and yields no change (z = sign(0) = 0, not > z_min = 0): every later step is
    rejected and λ grows by Tassa's schedule, Δ ← max(Δ·1.6, 1.6), λ ← max(λΔ, λ_min) (after
    the accepted step Δ = 1/1.6, λ = 0.625), values by hand: 0.625, 1, 2.56 = 1.6², 1.6⁵. When it
    exceeds λ_max with a zero projected gradient the solver reports status 1 (converged, no
    descent left), not status 3."""
    problem = _pinned_problem()
    res = solve(problem)
    assert res.status == 1 and res.success
    np.testing.assert_array_equal(res.u[0], 1.0)
    assert res.history[0].accepted and res.history[0].alpha == 1.0
    assert not any(r.accepted for r in res.history[1:])
    lams = [r.lam for r in res.history[:5]]
    np.testing.assert_allclose(lams, [1.0, 0.625, 1.0, 1.6**2, 1.6**5], rtol=1e-12)


def test_stopping_rule_boundaries():
    """:func:`converged` by its documented rule: λ ≤ lambda_converged (the floor itself counts),
    expected ≤ tol_expected·(1 + |J|) and grad ≤ tol_grad·(1 + |J|) (the 1 + keeps the test
    meaningful at J = 0)."""
    s = ILQRSettings()
    ok = {"cost": 0.0, "expected": 0.5e-9, "grad_norm": 0.5e-4, "lam": s.lambda_converged}
    assert converged(s, **ok)
    assert not converged(s, **{**ok, "lam": 2 * s.lambda_converged})
    assert not converged(s, **{**ok, "expected": 2e-9})
    assert not converged(s, **{**ok, "grad_norm": 2e-4})
    assert converged(s, **{**ok, "cost": 3.0, "expected": 3.9e-9, "grad_norm": 3.9e-4})


def test_line_search_stages_cover_every_step_once_in_the_documented_order():
    """:func:`_stages` (docstring): the last accepted α and the next larger one, then the next
    three smaller, then all smaller, then all larger; together every index exactly once."""
    assert _stages(11, 0) == [slice(0, 1), slice(1, 4), slice(4, 11)]
    assert _stages(11, 2) == [slice(1, 3), slice(3, 6), slice(6, 11), slice(0, 1)]
    assert _stages(11, 10) == [slice(9, 11), slice(0, 9)]
    for n in (1, 2, 5, 11):
        for c in range(n):
            idx = [i for st in _stages(n, c) for i in range(n)[st]]
            assert sorted(idx) == list(range(n)), (n, c)


def test_line_search_expected_improvement_of_a_partial_step(rng):
    """Tassa's expected decrease of step α is −(α dV₁ + α² dV₂); on an LQ problem the model is
    exact, so for α = ½ alone it equals the actual decrease J(ū) − J(ū + ½ l) (round-off);
    ascending alphas are sorted largest first."""
    problem, _, _ = _single_lq(rng)
    u0 = rng.normal(size=(50, 2))
    start = rollout(problem, u0).trajectory(0)
    bp = backward_pass(linearize(problem, start), u0, problem.u_min, problem.u_max, 0.0)
    ls = line_search(problem, start, bp, ILQRSettings(alphas=(0.5,)))
    assert ls.accepted and ls.alpha == 0.5
    assert ls.expected == pytest.approx(-(0.5 * bp.dV[0] + 0.25 * bp.dV[1]), rel=1e-12)
    assert ls.expected == pytest.approx(ls.improvement, rel=1e-9)
    assert ILQRSettings(alphas=(0.1, 1.0, 0.5)).alphas == (1.0, 0.5, 0.1)


def test_solve_passes_the_last_l_and_accepted_index_to_the_next_iteration(monkeypatch):
    """Warm starts inside the loop: each backward pass gets the previous pass's l as the box-QP
    start, and each line search starts at the index of the α accepted last (recorded by
    wrapping the module's functions; the pendulum accepts a range of α); a solve warm-started
    from a result gives its first backward pass that result's l."""
    calls = {"warm": [], "l": [], "centre": [], "index": []}
    orig_bp, orig_ls = ilqr_mod.backward_pass, ilqr_mod.line_search

    def bp_spy(lin, u, umin, umax, lam, s, l_warm):
        out = orig_bp(lin, u, umin, umax, lam, s, l_warm)
        calls["warm"].append(None if l_warm is None else l_warm.copy())
        calls["l"].append(out.l.copy())
        return out

    def ls_spy(problem, traj, bp, s, centre):
        out = orig_ls(problem, traj, bp, s, centre=centre)
        calls["centre"].append(centre)
        calls["index"].append(out.index if out.accepted else None)
        return out

    monkeypatch.setattr(ilqr_mod, "backward_pass", bp_spy)
    monkeypatch.setattr(ilqr_mod, "line_search", ls_spy)
    first = solve(pendulum_problem(), settings=ILQRSettings(max_iter=30, warn=False))
    assert calls["warm"][0] is None
    for i in range(1, len(calls["warm"])):
        np.testing.assert_array_equal(calls["warm"][i], calls["l"][i - 1])
    last = 0
    for c, idx in zip(calls["centre"], calls["index"], strict=True):
        assert c == last
        last = idx if idx is not None else last
    assert len(set(calls["centre"])) > 1  # not all from the same index
    # a warm start from a result starts the first box QPs from that result's l
    calls["warm"].clear()
    solve(pendulum_problem(), first, ILQRSettings(max_iter=2, warn=False))
    np.testing.assert_array_equal(calls["warm"][0], np.concatenate(first.l))


def test_rollout_clips_cost_attribution_and_a_non_finite_start(rng):
    """The open-loop rollout applies clip(u) (docstring), so commands outside the box cost what
    their clipped values cost; phase_costs puts each via cost on the phase that ends at it
    (hand sums of cost_terms); an initial rollout that is not finite stops at once (status 4)."""
    problem = two_phase_lq(rng, u_min=[-0.5, -0.5], u_max=[0.5, 0.5])
    u = 2.0 * rng.normal(size=(50, 2))
    out = rollout(problem, u)
    assert out.cost[0] == rollout(problem, np.clip(u, -0.5, 0.5)).cost[0]
    assert np.all(np.abs(out.u[0]) <= 0.5)
    res = solve(problem, settings=ILQRSettings(max_iter=5, warn=False))
    t = res.cost_terms
    sums = [
        t["phase0.quadratic_x"] + t["phase0.quadratic_u"] + t["switch1.quadratic"],
        t["phase1.quadratic_x"] + t["phase1.quadratic_u"] + t["terminal.quadratic"],
    ]
    np.testing.assert_allclose(res.phase_costs, sums, rtol=1e-12)
    bad = _with_x0(problem, np.array([1e200, 0.0, 0.0, 0.0]))
    with pytest.warns(ILQRConvergenceWarning, match="not finite"):
        r4 = solve(bad)
    assert r4.status == 4 and not r4.success and r4.nit == 0
