"""Tests of the temporal optimisation (agents.control.temporal): adjoint gradients vs finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Pendulum, central_diff

from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.ilqr import ILQRSettings, rollout, solve
from agents.control.ocp import HybridProblem, Phase, Switch
from agents.control.temporal import (
    TemporalSettings,
    beta_gradient,
    duration_gradient,
    optimise_durations,
)


class KickTransition:
    """A nonlinear transition: Δ(θ, ω) = (θ + 0.3 sin ω, −0.8 ω + 0.1 θ²)."""

    def Delta(self, x):  # noqa: N802
        x = np.asarray(x, dtype=float)
        th, om = x[..., 0], x[..., 1]
        return np.stack([th + 0.3 * np.sin(om), -0.8 * om + 0.1 * th**2], axis=-1)

    def Gamma(self, x):  # noqa: N802
        x = np.asarray(x, dtype=float)
        th, om = x[..., 0], x[..., 1]
        G = np.zeros(x.shape[:-1] + (2, 2))
        G[..., 0, 0] = 1.0
        G[..., 0, 1] = 0.3 * np.cos(om)
        G[..., 1, 0] = 0.2 * th
        G[..., 1, 1] = -0.8
        return G


def hybrid_pendulum(n_steps=(60, 40), dt=(0.02, 0.025), u_max=4.0, q=(0.1, 0.01)) -> HybridProblem:
    """Swing to a via point, a kick transition, then to a terminal target."""
    run = QuadraticRunningCost(np.diag(q), [0.05], name="effort")
    ph = [Phase(Pendulum(), run, n, d) for n, d in zip(n_steps, dt, strict=True)]
    via = QuadraticPointCost(np.diag([50.0, 2.0]), [1.5, 0.0], name="via")
    term = QuadraticPointCost(np.diag([50.0, 2.0]), [-0.5, 0.0], name="target")
    return HybridProblem(
        ph, [Switch(KickTransition(), via)], term, [0.2, 0.0], u_min=[-u_max], u_max=[u_max]
    )


def cost_at_beta(problem, beta, u):
    return rollout(problem.scaled(beta), u).cost[0]


def test_gamma_propagated_costate_matches_finite_differences(rng):
    """λ_0 = ∂J/∂x0 through a nonlinear switch (λ⁻ = ψ_x + Γᵀλ⁺), controls fixed."""
    problem = hybrid_pendulum()
    u = rng.uniform(-2, 2, size=(100, 1))
    grad = duration_gradient(problem, u)
    import dataclasses

    fd = central_diff(
        lambda x0: rollout(dataclasses.replace(problem, x0=x0), u).cost[0], problem.x0
    )
    for i in range(2):
        assert grad.costates[0][0, i] == pytest.approx(fd[i], rel=1e-6, abs=1e-8)
    # and at the post-switch state: λ_{1,0} = ∂J/∂x_{1,0}
    assert grad.costates[1].shape == (41, 2)


@pytest.mark.parametrize("beta", [[1.0, 1.0], [0.8, 1.3]])
def test_beta_gradient_matches_finite_differences(rng, beta):
    problem = hybrid_pendulum()
    u = np.clip(rng.normal(size=(100, 1)) * 2, -4, 4)
    beta = np.array(beta)
    g = beta_gradient(problem, beta, u)
    assert g.cost == pytest.approx(cost_at_beta(problem, beta, u), rel=1e-12)
    # O(h²) central differences; the Euler-discretised J is smooth in β
    fd = central_diff(lambda b: cost_at_beta(problem, b, u), beta, eps=1e-6)
    for j in range(2):
        assert g.dJ_dbeta[j] == pytest.approx(fd[j], rel=1e-5, abs=1e-7)
    # consistency of the two parametrisations: ∂J/∂β = −(Δt⁰/β²) ∂J/∂Δt
    dt0 = problem.dts
    np.testing.assert_allclose(g.dJ_dbeta, -(dt0 / beta**2) * g.dJ_ddt, rtol=1e-12)


def test_gradient_at_optimum_is_derivative_of_reoptimised_cost():
    """Envelope theorem: ∂J*/∂β ≈ ∂J/∂β at the converged controls (loose: re-optimised FD)."""
    problem = hybrid_pendulum()
    s = ILQRSettings(tol_expected=1e-12, tol_grad=1e-8, max_iter=400)
    res = solve(problem, settings=s)
    g = beta_gradient(problem, np.ones(2), res.u).dJ_dbeta
    fd = central_diff(lambda b: solve(problem.scaled(b), res, s).cost, np.ones(2), eps=1e-3)
    for j in range(2):
        assert g[j] == pytest.approx(fd[j], rel=0.05, abs=1e-3)


def test_optimise_durations_lowers_cost_and_respects_bounds():
    # a state cost that makes long phases expensive and limits that make short ones so:
    # the optimum is inside the β box
    problem = hybrid_pendulum(n_steps=(50, 40), dt=(0.03, 0.03), u_max=8.0, q=(1.0, 0.1))
    ts = TemporalSettings(max_outer=30)
    records = []
    out = optimise_durations(problem, None, ILQRSettings(max_iter=300), ts, callback=records.append)
    assert out.success, out.message
    assert out.cost < 0.9 * out.initial_result.cost
    assert np.all(np.diff(out.cost_history) < 0)
    assert np.all(out.beta > 0.3) and np.all(out.beta < 3.0)
    np.testing.assert_allclose(out.durations_final, out.durations_initial / out.beta)
    np.testing.assert_allclose(out.durations_initial, [1.5, 1.2])
    assert out.switching_times_final[0] == pytest.approx(out.durations_final[0])
    assert out.final_time_final == pytest.approx(out.durations_final.sum())
    assert out.result.problem.dts == pytest.approx(problem.dts / out.beta)
    assert len(records) == out.n_outer and len(out.beta_history) == len(out.cost_history)
    assert out.n_inner_solves >= len(out.cost_history)
    # starting from other durations reaches the same optimum (loose: stopping at 1e-4 in J)
    other = hybrid_pendulum(n_steps=(50, 40), dt=(0.05, 0.05), u_max=8.0, q=(1.0, 0.1))
    out2 = optimise_durations(other, None, ILQRSettings(max_iter=300), ts)
    np.testing.assert_allclose(out2.durations_final, out.durations_final, rtol=0.05)
    assert out2.cost == pytest.approx(out.cost, rel=1e-2)


def test_optimise_durations_clips_beta_at_bound():
    problem = hybrid_pendulum(n_steps=(50, 40), dt=(0.02, 0.02))
    ts = TemporalSettings(max_outer=4, beta_min=0.95, beta_max=1.05, initial_step=0.5)
    out = optimise_durations(problem, None, ILQRSettings(max_iter=300), ts)
    assert np.all(out.beta >= 0.95 - 1e-15) and np.all(out.beta <= 1.05 + 1e-15)
    assert np.any(np.isclose(out.beta, 0.95) | np.isclose(out.beta, 1.05))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"beta_min": 0.0}, "beta_min"),
        ({"beta_min": 1.2}, "beta_min"),
        ({"beta_max": 0.9}, "beta_max"),
        ({"step_shrink": 1.0}, "step_shrink"),
        ({"initial_step": 0.0}, "initial_step"),
        ({"max_outer": -1}, "max_outer"),
    ],
)
def test_bad_temporal_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TemporalSettings(**kwargs)


def test_duration_gradient_bad_beta():
    problem = hybrid_pendulum()
    with pytest.raises(ValueError, match="beta"):
        duration_gradient(problem, np.zeros((100, 1)), beta=[1.0, -1.0])


# --- the outer loop's bookkeeping: projection, first step, growth, backtracking, counters
def _temporal_problem():
    return hybrid_pendulum(n_steps=(50, 40), dt=(0.03, 0.03), u_max=8.0, q=(1.0, 0.1))


def test_projection_zeroes_the_gradient_pinned_by_a_degenerate_box():
    """β box [1, 1]: every component of ∂J/∂β pushes out of it, so the projected gradient is
    zero and the loop stops at once (status 1) without a trial, whatever the signs of g (this
    problem has one component of each sign, checked against the unprojected gradient)."""
    problem = _temporal_problem()
    s = ILQRSettings(max_iter=300, warn=False)
    g = beta_gradient(problem, np.ones(2), solve(problem, None, s).u).dJ_dbeta
    assert np.any(g > 0) and np.all(g != 0)
    ts = TemporalSettings(beta_min=1.0, beta_max=1.0, warn=False)
    out = optimise_durations(problem, None, s, ts)
    assert out.status == 1 and out.success
    np.testing.assert_array_equal(out.gradient_history[0], [0.0, 0.0])
    assert out.n_inner_solves == 1 and out.records[0].n_trials == 0
    np.testing.assert_array_equal(out.beta, [1.0, 1.0])


def test_first_step_moves_the_largest_beta_by_initial_step_and_the_next_grows():
    """TemporalSettings: ``initial_step`` is the largest |Δβ_j| of the first trial
    (η = step / max|∇J|) and η grows by ``step_grow`` after an accepted step; the record's
    ``step`` is the η of the accepted trial: |Δβ| = η |∇J| (no clipping in the box)."""
    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=2, initial_step=0.02, step_grow=3.0, tol_rel=0.0, warn=False)
    out = optimise_durations(problem, None, ILQRSettings(max_iter=300, warn=False), ts)
    r0, r1 = out.records[:2]
    assert r0.accepted and r0.n_trials == 1 and r1.accepted and r1.n_trials == 1
    db0 = out.beta_history[1] - out.beta_history[0]
    db1 = out.beta_history[2] - out.beta_history[1]
    assert np.max(np.abs(db0)) == pytest.approx(0.02, rel=1e-12)
    np.testing.assert_allclose(db0, -r0.step * r0.gradient, rtol=1e-12)
    np.testing.assert_allclose(db1, -r1.step * r1.gradient, rtol=1e-12)
    assert r1.step == pytest.approx(3.0 * r0.step, rel=1e-12)


def test_each_trial_is_warm_started_from_the_accepted_result_with_its_feed_forward():
    """A trial at β' is ``solve(problem.scaled(β'), res)`` with ``res`` the accepted
    :class:`ILQRResult` itself: its ū and its feed-forward l as the box QPs' warm start (the
    doc of :func:`solve`). Reference: that call made here, bit for bit (commands, J,
    iterations), with the box active (|u| reaches u_max = 1.5). Not distinguished: a trial
    started from ``res.u`` alone. A converged result's l is ~0, and that start gave the same
    numbers bit for bit here, at 9 other box and weight settings of this problem and on the
    brachiator's swing-up and first brachiation (β = 1.02)."""
    problem = hybrid_pendulum(n_steps=(50, 40), dt=(0.03, 0.03), u_max=1.5, q=(1.0, 0.1))
    s = ILQRSettings(max_iter=300, warn=False)
    ts = TemporalSettings(max_outer=1, initial_step=0.02, warn=False)
    out = optimise_durations(problem, None, s, ts)
    assert out.records[0].accepted and out.records[0].n_trials == 1
    first = out.initial_result
    assert np.max(np.abs(np.concatenate(first.u))) == pytest.approx(1.5, abs=1e-12)
    want = solve(problem.scaled(out.beta), first, s)
    assert out.result.cost == want.cost and out.result.nit == want.nit
    for a, b in zip(out.result.u, want.u, strict=True):
        np.testing.assert_array_equal(a, b)


def test_max_backtrack_zero_still_tries_one_step():
    """``max_backtrack`` counts the *rejected* trials before giving up: 0 still tries the
    gradient step once (here accepted: the first step of the test above)."""
    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=1, max_backtrack=0, initial_step=0.02, warn=False)
    out = optimise_durations(problem, None, ILQRSettings(max_iter=300, warn=False), ts)
    assert out.records[0].n_trials == 1 and out.n_inner_solves == 2
    assert out.records[0].accepted and out.cost < out.initial_result.cost


def test_failed_inner_solves_are_counted():
    """Inner solves capped at one iteration never converge: every one of them is failed."""
    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=3, initial_step=0.02, warn=False)
    out = optimise_durations(problem, None, ILQRSettings(max_iter=1, warn=False), ts)
    assert out.n_inner_solves > 1
    assert out.n_inner_failed == out.n_inner_solves


def test_callback_returning_true_stops_the_outer_loop():
    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=5, initial_step=0.02, tol_rel=0.0, warn=False)
    out = optimise_durations(
        problem, None, ILQRSettings(max_iter=300, warn=False), ts, callback=lambda r: True
    )
    assert out.status == 5 and not out.success and out.n_outer == 1


def test_bad_step_grow_and_zero_beta_raise():
    with pytest.raises(ValueError, match="step_grow"):
        TemporalSettings(step_grow=0.5)
    with pytest.raises(ValueError, match="beta"):
        duration_gradient(hybrid_pendulum(), np.zeros((100, 1)), beta=[1.0, 0.0])


def test_inner_solves_do_not_warn_only_the_outer_loop_does():
    """With warning settings, the inner (capped, never converging) solves stay silent: one
    ILQRConvergenceWarning in all, the outer loop's."""
    import warnings

    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=2, initial_step=0.02)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        optimise_durations(problem, None, ILQRSettings(max_iter=1, warn=True), ts)
    msgs = [str(w.message) for w in caught]
    assert len(msgs) == 1 and msgs[0].startswith("temporal optimisation"), msgs


def test_temporal_settings_warn_false_silences_the_outer_warning():
    """``TemporalSettings.warn`` (documented "warn when not converged") is read: False
    silences the outer loop's warning, which the case above shows is raised otherwise."""
    import warnings

    problem = _temporal_problem()
    ts = TemporalSettings(max_outer=2, initial_step=0.02, warn=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = optimise_durations(problem, None, ILQRSettings(max_iter=1, warn=True), ts)
    assert not res.success and [str(w.message) for w in caught] == []
