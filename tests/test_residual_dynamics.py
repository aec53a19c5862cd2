"""Nominal + learned residual (eq. 8) with LWPR: Jacobians (eqs. 14-15), learning, planning."""

from __future__ import annotations

import numpy as np
import pytest
from test_dynamics import central_diff

from agents.brachiation.problem import BrachiationRunningCost, BrachiatorDynamics, GripperTargetCost
from agents.control.ilqr import ILQRSettings, solve
from agents.control.ocp import HybridProblem, Phase
from agents.learning.composite import ResidualDynamics
from agents.learning.lwpr import LWPR
from brachiation_env.costs import CostWeights
from brachiation_env.params import nominal_params, true_params

#: Input scales of z = (x; u) (SPEC §10's per-input ranges).
NORM_IN = np.array([1.0, 5.0, 8.0, 12.0, np.pi, np.pi / 2, 30.0, 30.0, np.pi, np.pi / 2])


def _samples(rng, n):
    """States and commands around a swing (the region a brachiation plan visits)."""
    x = np.column_stack(
        [
            rng.uniform(-0.6, 0.6, n),
            rng.uniform(-2.3, 2.3, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-15, 15, n),
            rng.uniform(-1.5, 1.5, n),
            rng.uniform(0, 1.5, n),
            rng.uniform(-10, 10, n),
            rng.uniform(-10, 10, n),
        ]
    )
    u = np.column_stack([rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(0, np.pi / 2, n)])
    return x, u


def _residual(x, u):
    """True minus nominal joint accelerations (the mass error of SPEC §10)."""
    nom, true = BrachiatorDynamics(nominal_params()), BrachiatorDynamics(true_params())
    return (true.f(x, u) - nom.f(x, u))[:, 2:4]


def _rollouts(rng, n_rollouts, n_steps=150):
    """States and commands along brachiation swings of the true plant (subsystem 2, from the
    rear-bar posture) under randomly switched noisy commands: the kind of data iLQG-LD sees."""
    from agents.brachiation.problem import BrachiatorDynamics as Dyn
    from brachiation_env.hybrid import grasp_posture_state

    plant = Dyn(true_params().subsystem(2))
    lo, hi = np.array([-np.pi / 2, 0.0]), np.array([np.pi / 2, np.pi / 2])
    xs, us = [], []
    for _ in range(n_rollouts):
        x = grasp_posture_state(0.40, true_params().robot)[None]
        base = np.clip(np.array([np.pi / 2, 0.0]) + rng.normal(0, [0.3, 0.3]), lo, hi)
        for k in range(n_steps):
            u = np.clip(base + rng.normal(0, [0.3, 0.2]), lo, hi)[None]
            if k % 40 == 39:
                base = np.clip(base + rng.normal(0, [1.0, 0.4]), lo, hi)
            xs.append(x[0].copy())
            us.append(u[0])
            x = plant.step(x, u, 0.01, "rk4")
    return np.array(xs), np.array(us)


@pytest.fixture(scope="module")
def trained():
    """LWPR trained on 40 swings (6000 samples) of the residual, SPEC §10 settings."""
    x, u = _rollouts(np.random.default_rng(7), 40)
    y = _residual(x, u)
    model = LWPR(10, 2, norm_in=NORM_IN, init_D=10.0, init_alpha=50.0, w_gen=0.2)
    model.norm_out = y.std(axis=0)
    model.update(np.column_stack([x, u]), y)
    return model


def test_untrained_residual_is_the_nominal_model(rng):
    nom = BrachiatorDynamics(nominal_params())
    comp = ResidualDynamics(nom, LWPR(10, 2))
    x, u = _samples(rng, 5)
    for a, b in zip(comp.linearize(x, u), nom.linearize(x, u), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(comp.f(x[0], u[0]), nom.f(x[:1], u[:1])[0])


def test_jacobians_match_finite_differences(trained, rng):
    """f_x, f_u of the composite model vs central differences of f (cutoff 0, so no
    activation crosses the cutoff): relative error ≤ 1e-6."""
    comp = ResidualDynamics(BrachiatorDynamics(nominal_params()), trained, cutoff=0.0)
    x, u = _samples(rng, 4)
    _, fx, fu = comp.linearize(x, u)
    for i in range(4):
        nx = central_diff(lambda z, i=i: comp.f(z, u[i]), x[i])
        nu = central_diff(lambda v, i=i: comp.f(x[i], v), u[i])
        np.testing.assert_allclose(fx[i], nx, rtol=1e-6, atol=1e-6 * np.abs(nx).max())
        np.testing.assert_allclose(fu[i], nu, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(nu).max()))


def test_learned_residual_reduces_the_model_error(trained):
    """On 3 held-out swings the learned residual's nMSE is 0.067 / 0.119 (measured; the
    nominal model, i.e. a zero residual, has nMSE >= 1): bound 0.2."""
    x, u = _rollouts(np.random.default_rng(99), 3)
    y = _residual(x, u)
    pred = trained.predict(np.column_stack([x, u]), cutoff=0.001)
    nmse = np.mean((y - pred) ** 2, axis=0) / np.var(y, axis=0)
    assert np.all(nmse < 0.2), nmse
    assert np.all(np.mean(y**2, axis=0) / np.var(y, axis=0) >= 1.0)


def test_planner_runs_on_the_composite_model(trained):
    """A short brachiation problem solved on nominal + LWPR: finite, and not worse than its
    initial guess (the solver only needs f, f_x, f_u)."""
    params = nominal_params().subsystem(2)
    dyn = ResidualDynamics(BrachiatorDynamics(params), trained)
    phase = Phase(
        dyn,
        BrachiationRunningCost(CostWeights(), params.maccepa),
        n_steps=30,
        dt=0.01,
        integrator="rk4",
    )
    x0 = np.array([-0.47, -2.19, 0, 0, 0, 0, 0, 0])
    problem = HybridProblem(
        (phase,),
        (),
        GripperTargetCost(0.42, CostWeights().terminal, params.robot),
        x0,
        params.box.low,
        params.box.high,
    )
    u0 = np.tile([np.pi / 2, 0.0], (30, 1))
    first = solve(problem, u0, ILQRSettings(max_iter=1, warn=False))
    res = solve(problem, u0, ILQRSettings(max_iter=15, warn=False))
    assert np.isfinite(res.cost) and res.cost <= first.cost


def test_bad_rows():
    with pytest.raises(ValueError, match="rows"):
        ResidualDynamics(BrachiatorDynamics(nominal_params()), LWPR(10, 2), rows=(9,))
    with pytest.raises(ValueError, match="n_out"):
        ResidualDynamics(BrachiatorDynamics(nominal_params()), LWPR(10, 3))
