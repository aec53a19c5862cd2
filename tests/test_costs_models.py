"""Contract tests of agents.control.costs and agents.control.models (derivatives vs finite differences)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import central_diff

from agents.control.costs import (
    QuadraticPointCost,
    QuadraticRunningCost,
    SumPointCost,
    SumRunningCost,
)
from agents.control.models import FiniteDiffDynamics, LinearDynamics
from agents.control.ocp import IdentityTransition, LinearTransition
from agents.control.types import Dynamics, PointCost, RunningCost, Transition


def pendulum_f(x, u):
    return np.stack(
        [x[:, 1], -9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + u[:, 0] * np.cos(x[:, 0])], axis=1
    )


def pendulum_jac(x, u):
    n = x.shape[0]
    fx = np.zeros((n, 2, 2))
    fx[:, 0, 1] = 1.0
    fx[:, 1, 0] = -9.81 * np.cos(x[:, 0]) - u[:, 0] * np.sin(x[:, 0])
    fx[:, 1, 1] = -0.1
    fu = np.zeros((n, 2, 1))
    fu[:, 1, 0] = np.cos(x[:, 0])
    return fx, fu


def make_dynamics(rng):
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    return {
        "linear": (
            LinearDynamics(A, B, c=[0.1, 0.0, -0.2]),
            lambda x, u: (
                np.broadcast_to(A, (x.shape[0], 3, 3)),
                np.broadcast_to(B, (x.shape[0], 3, 2)),
            ),
        ),
        "fd-linear": (
            FiniteDiffDynamics(lambda x, u: x @ A.T + u @ B.T, 3, 2),
            lambda x, u: (
                np.broadcast_to(A, (x.shape[0], 3, 3)),
                np.broadcast_to(B, (x.shape[0], 3, 2)),
            ),
        ),
        "fd-pendulum": (FiniteDiffDynamics(pendulum_f, 2, 1, eps=1e-6), pendulum_jac),
    }


@pytest.mark.parametrize("name", ["linear", "fd-linear", "fd-pendulum"])
def test_dynamics_contract(rng, name):
    dyn, jac = make_dynamics(rng)[name]
    assert isinstance(dyn, Dynamics)
    N = 7
    x = rng.normal(size=(N, dyn.n_x))
    u = rng.normal(size=(N, dyn.n_u))
    f, fx, fu = dyn.linearize(x, u)
    assert f.shape == (N, dyn.n_x) and fx.shape == (N, dyn.n_x, dyn.n_x)
    assert fu.shape == (N, dyn.n_x, dyn.n_u)
    np.testing.assert_allclose(f, dyn.f(x, u), atol=1e-12)
    fx_ref, fu_ref = jac(x, u)
    # central differences: truncation O(eps²) ≈ 1e-12, round-off ≈ 1e-16/eps ≈ 1e-10
    np.testing.assert_allclose(fx, fx_ref, atol=1e-7)
    np.testing.assert_allclose(fu, fu_ref, atol=1e-7)
    np.testing.assert_allclose(dyn.f_x(x, u), fx, atol=1e-12)
    np.testing.assert_allclose(dyn.f_u(x, u), fu, atol=1e-12)


def test_finite_diff_dynamics_calls_f_once_per_linearize(rng):
    calls = []

    def f(x, u):
        calls.append(x.shape[0])
        return pendulum_f(x, u)

    dyn = FiniteDiffDynamics(f, 2, 1)
    dyn.linearize(rng.normal(size=(5, 2)), rng.normal(size=(5, 1)))
    assert calls == [5 * (1 + 2 * 2 + 2 * 1)]


def test_quadratic_running_cost_derivatives(rng):
    Q = rng.normal(size=(3, 3))
    R = rng.normal(size=(2, 2))
    c = QuadraticRunningCost(Q @ Q.T, R @ R.T + np.eye(2), rng.normal(size=3), rng.normal(size=2))
    assert isinstance(c, RunningCost)
    x, u = rng.normal(size=(4, 3)), rng.normal(size=(4, 2))
    d = c.h_derivatives(x, u)
    for n in range(4):
        xn, un = x[n : n + 1], u[n : n + 1]
        gx = central_diff(lambda z, un=un: c.h(z[None], un)[0], x[n])
        gu = central_diff(lambda z, xn=xn: c.h(xn, z[None])[0], u[n])
        np.testing.assert_allclose(d.h_x[n], gx, atol=1e-6)
        np.testing.assert_allclose(d.h_u[n], gu, atol=1e-6)
        hxx = central_diff(lambda z, un=un: c.h_derivatives(z[None], un).h_x[0], x[n])
        np.testing.assert_allclose(d.h_xx[n], hxx, atol=1e-6)
    assert np.all(d.h_ux == 0)
    terms = c.h_terms(x, u)
    np.testing.assert_allclose(sum(terms.values()), c.h(x, u))


def test_quadratic_point_cost_single_and_batched(rng):
    c = QuadraticPointCost(np.diag([1.0, 2.0, 3.0]), [1.0, 0.0, -1.0], name="target")
    assert isinstance(c, PointCost)
    X = rng.normal(size=(5, 3))
    batch = c.phi(X)
    assert batch.shape == (5,)
    for n in range(5):
        assert c.phi(X[n]) == pytest.approx(batch[n])
        np.testing.assert_allclose(c.phi_x(X[n]), central_diff(c.phi, X[n]), atol=1e-6)
        np.testing.assert_allclose(c.phi_xx(X)[n], c.phi_xx(X[n]))
    assert isinstance(c.phi(X[0]), float)
    assert c.phi_terms(X[0]) == {"target": c.phi(X[0])}


def test_sum_costs_report_weighted_terms(rng):
    a = QuadraticRunningCost(np.eye(2), np.eye(1), name="a")
    b = QuadraticRunningCost(2 * np.eye(2), np.zeros((1, 1)), name="b")
    s = SumRunningCost({"track": (a, 0.5), "extra": (b, 3.0)})
    x, u = rng.normal(size=(6, 2)), rng.normal(size=(6, 1))
    np.testing.assert_allclose(s.h(x, u), 0.5 * a.h(x, u) + 3.0 * b.h(x, u))
    t = s.h_terms(x, u)
    assert set(t) == {"track.a_x", "track.a_u", "extra.b_x", "extra.b_u"}
    np.testing.assert_allclose(sum(t.values()), s.h(x, u))
    d = s.h_derivatives(x, u)
    np.testing.assert_allclose(d.h_xx, 0.5 * 2 * np.eye(2) + 3.0 * 4 * np.eye(2) + 0 * d.h_xx)

    p1 = QuadraticPointCost(np.eye(2), [1.0, 0.0], name="pos")
    p2 = QuadraticPointCost(np.eye(2), name="vel")
    ps = SumPointCost({"pos": (p1, 10.0), "vel": (p2, 1.0)})
    X = rng.normal(size=(3, 2))
    np.testing.assert_allclose(ps.phi(X), 10 * p1.phi(X) + p2.phi(X))
    np.testing.assert_allclose(ps.phi_x(X[0]), 10 * p1.phi_x(X[0]) + p2.phi_x(X[0]))
    assert set(ps.phi_terms(X[0])) == {"pos", "vel"}


def test_transitions(rng):
    G = rng.normal(size=(3, 3))
    tr = LinearTransition(G, [1.0, 2.0, 3.0])
    assert isinstance(tr, Transition)
    X = rng.normal(size=(4, 3))
    np.testing.assert_allclose(tr.Delta(X[0]), G @ X[0] + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(tr.Delta(X)[2], tr.Delta(X[2]))
    assert tr.Gamma(X).shape == (4, 3, 3)
    np.testing.assert_allclose(IdentityTransition(3).Delta(X), X)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: LinearDynamics(np.zeros((2, 3)), np.zeros((2, 1))), "square"),
        (lambda: LinearDynamics(np.zeros((2, 2)), np.zeros((3, 1))), "B must"),
        (lambda: FiniteDiffDynamics(pendulum_f, 2, 1, eps=0.0), "eps"),
        (lambda: FiniteDiffDynamics(None, 2, 1), "callable"),
        (lambda: QuadraticRunningCost(np.eye(2), np.eye(1), x_ref=[1.0]), "x_ref"),
        (lambda: QuadraticPointCost(np.zeros((2, 3))), "Q must"),
        (lambda: SumRunningCost({}), "non-empty"),
        (lambda: SumRunningCost({"a": QuadraticRunningCost(np.eye(1), np.eye(1))}), "pair"),
        (lambda: SumPointCost({"a": (object(), 1.0)}), "phi"),
        (lambda: LinearTransition(np.zeros((2, 3))), "square"),
        (lambda: FiniteDiffDynamics(pendulum_f, 2, 0), "n_u"),
        (
            lambda: SumRunningCost({"a": (QuadraticRunningCost(np.eye(1), np.eye(1)), np.nan)}),
            "finite",
        ),
    ],
)
def test_bad_inputs_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_asymmetric_weights_weigh_as_their_symmetric_part(rng):
    """A non-symmetric weight M weighs as its symmetric part (zᵀ M z = zᵀ ½(M + Mᵀ) z): the
    stored Q, R equal ½(M + Mᵀ) computed here, and the gradients and Hessians of the running
    and point costs match central differences of the costs (1e-6)."""
    Q, R = rng.normal(size=(3, 3)), rng.normal(size=(2, 2))
    c = QuadraticRunningCost(Q, R, rng.normal(size=3), rng.normal(size=2))
    p = QuadraticPointCost(Q, rng.normal(size=3))
    np.testing.assert_allclose(c.Q, 0.5 * (Q + Q.T), rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.R, 0.5 * (R + R.T), rtol=0, atol=1e-15)
    x, u = rng.normal(size=(1, 3)), rng.normal(size=(1, 2))
    d = c.h_derivatives(x, u)
    np.testing.assert_allclose(
        d.h_x[0], central_diff(lambda z: c.h(z[None], u)[0], x[0]), atol=1e-6
    )
    np.testing.assert_allclose(
        d.h_u[0], central_diff(lambda v: c.h(x, v[None])[0], u[0]), atol=1e-6
    )
    hxx = central_diff(lambda z: c.h_derivatives(z[None], u).h_x[0], x[0])
    np.testing.assert_allclose(d.h_xx[0], hxx, atol=1e-6)
    np.testing.assert_allclose(p.phi_x(x[0]), central_diff(p.phi, x[0]), atol=1e-6)
    np.testing.assert_allclose(p.phi_xx(x[0]), central_diff(p.phi_x, x[0]), atol=1e-6)
