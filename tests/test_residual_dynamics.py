"""Nominal + learned residual (eq. 8) with LWPR: learning, the planner's gradient on the
composite model, and planning on it for the true plant.

The generic Dynamics contract of :class:`agents.learning.composite.ResidualDynamics` (shapes,
batching, Jacobians vs central differences) is in ``test_contracts.py``.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from helpers import (
    NORM_IN,
    mass_error_residual,
    swing_residual_lwpr,
    swing_samples,
    true_swing_rollouts,
)

import brachiation_env  # noqa: F401 (registers the ids)
from agents.brachiation.executor import execute_plan
from agents.brachiation.planning import PlannerSettings, plan_phase
from agents.brachiation.problem import BrachiatorDynamics, phase_problem
from agents.control.feedback import FeedbackPlan
from agents.control.ilqr import cost_gradient, linearize, rollout, solve
from agents.learning.composite import ResidualDynamics
from agents.learning.lwpr import LWPR
from brachiation_env.constants import ENV_ID
from brachiation_env.hybrid import gripper_to_bar
from brachiation_env.params import nominal_params


def test_untrained_residual_is_the_nominal_model(rng):
    nom = BrachiatorDynamics(nominal_params())
    comp = ResidualDynamics(nom, LWPR(10, 2))
    x, u = swing_samples(rng, 5)
    for a, b in zip(comp.linearize(x, u), nom.linearize(x, u), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(comp.f(x[0], u[0]), nom.f(x[:1], u[:1])[0])


def test_learned_residual_reduces_the_model_error():
    """On 3 held-out swings the learned residual's nMSE is 0.067 / 0.119 (measured; the
    nominal model, i.e. a zero residual, has nMSE >= 1): bound 0.2."""
    x, u = true_swing_rollouts(np.random.default_rng(99), 3)
    y = mass_error_residual(x, u)
    pred = swing_residual_lwpr().predict(np.column_stack([x, u]), cutoff=0.001)
    nmse = np.mean((y - pred) ** 2, axis=0) / np.var(y, axis=0)
    assert np.all(nmse < 0.2), nmse
    assert np.all(np.mean(y**2, axis=0) / np.var(y, axis=0) >= 1.0)


def _composite_problem(residual, n_steps=None, cutoff=0.001):
    """The lone first brachiation (subsystem 2, SPEC §6 start) planned on nominal + residual."""
    pr = phase_problem(nominal_params(), 1, n_steps=n_steps)
    ph = pr.phases[0]
    comp = ResidualDynamics(ph.dynamics, residual, cutoff=cutoff)
    return dataclasses.replace(pr, phases=(dataclasses.replace(ph, dynamics=comp),))


def test_planner_gradient_on_the_learned_model_matches_central_differences():
    """The gradient the planner descends on the composite model is the composite model's.

    ∂J/∂u of a 60-knot first brachiation on nominal + trained LWPR (the adjoint recursion
    through the RK4 chain rule of ``ResidualDynamics.linearize``) vs central differences of the
    rollout cost (step 1e-6), at interior commands and LWPR cutoff 0 (no activation crosses
    the cutoff under the perturbation): relative error ≤ 1e-4 plus an absolute round-off
    allowance 1e3·ε·J/h (measured: ≤ 9e-6 relative, J ≈ 3.5e4). Without the residual's
    Jacobian terms (eqs. 14-15) in ``linearize`` the errors are 5e-3 to 8 relative (measured),
    so this fails."""
    pr = _composite_problem(swing_residual_lwpr(), n_steps=60, cutoff=0.0)
    gen = np.random.default_rng(3)
    u = np.column_stack([gen.uniform(-1.2, 1.2, 60), gen.uniform(0.2, 1.3, 60)])
    traj = rollout(pr, u).trajectory(0)
    g = cost_gradient(linearize(pr, traj))
    round_off = 1e3 * np.finfo(float).eps * traj.cost / 1e-6
    for k in (0, 10, 30, 50, 59):
        for i in range(2):
            up, um = u.copy(), u.copy()
            up[k, i] += 1e-6
            um[k, i] -= 1e-6
            fd = (rollout(pr, up).cost[0] - rollout(pr, um).cost[0]) / 2e-6
            assert g[k, i] == pytest.approx(fd, rel=1e-4, abs=round_off), (k, i)


class _OnInputs:
    """A residual model of ``z[:, inputs]`` as a residual of the full ``z = (x; u)``.

    The mass error enters the joint accelerations only through (q, dq, qm) (SPEC §10), so the
    LWPR learns on those 6 inputs; its Jacobian is scattered back into the 10 columns
    ``ResidualDynamics`` splits (eqs. 14-15). (The shipped recipe's joint model takes
    (q, dq, ã) instead: :mod:`agents.brachiation.recipe`.)
    """

    def __init__(self, model: LWPR, inputs=(0, 1, 2, 3, 4, 5), n_z: int = 10) -> None:
        self.model, self.inputs, self.n_z, self.n_out = model, list(inputs), n_z, model.n_out

    def predict(self, z, cutoff=0.0):
        return self.model.predict(np.ascontiguousarray(z[:, self.inputs]), cutoff)

    def predict_J(self, z, cutoff=0.0):
        y, jac = self.model.predict_J(np.ascontiguousarray(z[:, self.inputs]), cutoff)
        out = np.zeros((z.shape[0], jac.shape[1], self.n_z))
        out[:, :, self.inputs] = jac
        return y, out


def _execute_on_true_env(result) -> float:
    """Gripper-to-bar distance [m] at the commanded grasp, plan run closed loop on ENV_ID."""
    law = FeedbackPlan.from_result(result, result.problem.u_min, result.problem.u_max)
    ex = execute_plan(gym.make(ENV_ID), law, seed=0, options={"phase": 1})
    return ex.final_distances()[0]


@pytest.mark.slow
def test_plan_on_learned_model_misses_less_than_nominal_plan_on_true_env():
    """iLQG-LD's point (paper §4, Fig. 5): planning on nominal + learned residual closes the gap
    that the nominal model leaves on the true plant.

    The lone first brachiation (220 knots, fixed 2.2 s) planned on the nominal model misses the
    bar on the true env by 57.1 mm (measured; README: 43-64 mm for this task). An LWPR on
    (q, dq, qm) learns the true-minus-nominal joint accelerations from 50 000 states sampled
    around that nominal plan (knots + Gaussian perturbations); the planner, warm-started from
    the nominal plan, runs 100 iterations on the composite model (measured: J 20.91, 0.43 mm
    short on the model). Executed on the true env (closed loop with the plan's gains) that plan
    misses by 0.63 mm (measured). Asserted: the nominal plan misses by more than 40 mm, the
    composite plan by less than 10 mm and less than a quarter of the nominal miss — 15× the
    measured 0.63 mm, 4× below the measured nominal miss.

    Deleting the residual's Jacobian terms from ``ResidualDynamics.linearize`` does *not* make
    this fail (measured: 0.61 mm executed, J 21.29): the LWPR Jacobian's error (~50 % of the
    true residual Jacobian on held-out states, which is itself ~10 % of the nominal rows) is as
    large as the terms, and iLQR with the nominal Jacobians still converges on the composite
    model's rollouts. The gradient test above is the one that catches that deletion.
    37 s on an idle 2-core machine (~3 min when the cores are shared), most of it the
    composite solve.
    """
    fixed = PlannerSettings(optimise_time=False)
    nominal_plan = plan_phase(nominal_params(), 1, settings=fixed)
    d_nominal = _execute_on_true_env(nominal_plan.result)
    # training data: the nominal plan's knots, perturbed (σ on q, dq, qm)
    gen = np.random.default_rng(0)
    xt, ut = nominal_plan.result.x[0][:-1], nominal_plan.result.u[0]
    n = 50_000
    idx = gen.integers(0, len(xt), n)
    sigma = np.array([0.05, 0.1, 0.3, 0.5, 0.1, 0.1, 2.0, 2.0])
    x = xt[idx] + gen.standard_normal((n, 8)) * sigma
    u = ut[idx]
    y = mass_error_residual(x, u)
    model = LWPR(6, 2, norm_in=NORM_IN[:6], init_D=100.0, init_alpha=50.0, w_gen=0.2)
    model.norm_out = y.std(axis=0)
    model.update(x[:, :6], y)
    pr = _composite_problem(_OnInputs(model))
    planned = solve(pr, nominal_plan.result.u, dataclasses.replace(fixed.ilqr, max_iter=100))
    robot = pr.phases[0].dynamics.nominal.params.robot
    assert gripper_to_bar(planned.x[0][-1], 0.42, robot) < 0.005  # on the model it reaches
    d_composite = _execute_on_true_env(planned)
    assert d_nominal > 0.040, d_nominal
    assert d_composite < min(0.010, 0.25 * d_nominal), (d_composite, d_nominal)


def test_bad_rows():
    with pytest.raises(ValueError, match="rows"):
        ResidualDynamics(BrachiatorDynamics(nominal_params()), LWPR(10, 2), rows=(9,))
    with pytest.raises(ValueError, match="n_out"):
        ResidualDynamics(BrachiatorDynamics(nominal_params()), LWPR(10, 3))
