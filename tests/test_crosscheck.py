"""The planner against an independent solver (experiments.crosscheck: Crocoddyl's BoxFDDP).

The bridge is checked against our own functions (each checked against finite differences in
test_dynamics / test_costs_models): a Crocoddyl action model's calc and calcDiff must be our
step, cost and Jacobians. Then both solvers, from the same start on the same problem, must
stop at the same J. Crocoddyl is optional (``pip install -e ".[crosscheck]"``); without it
these tests skip, except the CLI's argument checks, which run before it is imported.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents.brachiation.problem import initial_controls, phase_problem
from agents.control.discretisation import discrete_jacobians
from agents.control.ilqr import ILQRSettings, solve
from brachiation_env.params import true_params
from experiments import crosscheck


def _problem(n_steps: int = 40):
    return phase_problem(true_params(), 1, n_steps=n_steps)


def test_action_models_are_our_step_cost_and_jacobians():
    croc = pytest.importorskip("crocoddyl")
    pr = _problem()
    running, terminal = crosscheck.action_models(pr)
    assert len(running) == 40 and isinstance(terminal, croc.ActionModelAbstract)
    ph, rng = pr.phases[0], np.random.default_rng(0)
    x = pr.x0 + 0.1 * rng.standard_normal(pr.n_x)
    u = np.array([0.3, 0.2])
    m = running[7]
    np.testing.assert_array_equal(m.u_lb, pr.u_min)
    np.testing.assert_array_equal(m.u_ub, pr.u_max)
    d = m.createData()
    m.calc(d, x, u)
    m.calcDiff(d, x, u)
    xb, ub = x[None], u[None]
    np.testing.assert_array_equal(d.xnext, ph.dynamics.step(xb, ub, ph.dt, ph.integrator)[0])
    assert d.cost == pytest.approx(ph.dt * ph.running_cost.h(xb, ub)[0], rel=1e-15)
    _, A, B = discrete_jacobians(ph.dynamics, xb, ub, ph.dt, ph.integrator)
    np.testing.assert_array_equal(d.Fx, A[0])
    np.testing.assert_array_equal(d.Fu, B[0])
    hd = ph.running_cost.h_derivatives(xb, ub)
    np.testing.assert_allclose(d.Lx, ph.dt * hd.h_x[0], rtol=1e-15)
    np.testing.assert_allclose(d.Luu, ph.dt * hd.h_uu[0], rtol=1e-15)
    np.testing.assert_allclose(d.Lxu, ph.dt * hd.h_ux[0].T, rtol=1e-15)
    dt_ = terminal.createData()
    terminal.calc(dt_, x)
    terminal.calcDiff(dt_, x)
    assert dt_.cost == pytest.approx(pr.terminal_cost.phi(xb)[0], rel=1e-15)
    np.testing.assert_allclose(dt_.Lx, pr.terminal_cost.phi_x(xb)[0], rtol=1e-15)
    np.testing.assert_allclose(dt_.Lxx, pr.terminal_cost.phi_xx(xb)[0], rtol=1e-15)


@pytest.mark.slow
def test_boxfddp_stops_where_our_ilqr_stops_from_the_same_start():
    """A 1.0-s brachiation (100 knots; short of the bar, so the box binds) from the SPEC push:
    both solvers stop at J = 15051.43961034 (measured: ours converged in 1118 iterations,
    BoxFDDP in 1614; equal to 1e-15 relative), BoxFDDP's commands inside the box. 9-35 s, most
    of it Crocoddyl calling the Python action models."""
    pytest.importorskip("crocoddyl")
    pr = _problem(100)
    u0 = initial_controls(pr, ["brachiation"])[0]
    ours = solve(pr, [u0], ILQRSettings(max_iter=3000, lambda_init=1e-3, warn=False))
    theirs = crosscheck.crocoddyl_solve(pr, [u0], max_iter=3000)
    j_ours, _ = crosscheck._score(pr, ours.u)
    j_croc, _ = crosscheck._score(pr, theirs["u"])
    assert ours.success and theirs["converged"]
    assert j_ours == pytest.approx(15051.43961034, rel=1e-10)
    assert j_croc == pytest.approx(j_ours, rel=1e-9)
    assert np.all(theirs["u"][0] >= pr.u_min) and np.all(theirs["u"][0] <= pr.u_max)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--starts", "0"], "--starts must be in [1, 64], got 0"),
        (["--max-iter", "0"], "--max-iter must be in [1, 100000], got 0"),
        (["--seed", "-1"], "must be an integer in [0, 2**32)"),
        (["--task", "movement"], "invalid choice: 'movement'"),
    ],
)
def test_cli_refuses_bad_arguments_before_any_work(argv, message, tmp_path, capsys):
    out = tmp_path / "x"
    with pytest.raises(SystemExit) as exc:
        crosscheck.main([*argv, "--out", str(out)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_crocoddyl_scores_a_multi_phase_start_as_our_rollout_does():
    """The movement at 60 + 20 + 20 knots: Crocoddyl's rollout and cost of our start (its
    switch models Δ, Γ, ψ between the phases) equal our rollout's states and J (reference:
    :func:`agents.control.ilqr.rollout`), and a switch model's derivatives are Γ and ψ's."""
    croc = pytest.importorskip("crocoddyl")
    from agents.brachiation.problem import TaskSettings, multi_phase_problem, phase_kinds
    from agents.control.ilqr import _point_derivatives, rollout

    pr = multi_phase_problem(
        true_params(), settings=TaskSettings(swing_up_steps=60, brachiation_steps=20)
    )
    u0 = initial_controls(pr, phase_kinds("multi"))
    models, terminal = crosscheck.action_models(pr)
    assert [m.nu for m in models].count(0) == 2 and len(models) == 60 + 20 + 20 + 2
    shooting = croc.ShootingProblem(pr.x0, models, terminal)
    us = [*u0[0], np.zeros(0), *u0[1], np.zeros(0), *u0[2]]
    xs = shooting.rollout(us)
    ours = rollout(pr, u0)
    np.testing.assert_allclose(xs[61], ours.x[1][0][0], rtol=0, atol=1e-12)  # after grasp 1
    np.testing.assert_allclose(xs[-1], ours.x[2][0][-1], rtol=0, atol=1e-12)
    assert shooting.calc(xs, us) == pytest.approx(ours.cost[0], rel=1e-12)
    sw, x = models[60], ours.x[0][0][-1]
    d = sw.createData()
    sw.calcDiff(d, x)
    np.testing.assert_array_equal(d.Fx, pr.switches[0].transition.Gamma(x))
    gx, gxx = _point_derivatives(pr.switches[0].via_cost, x)
    np.testing.assert_array_equal(d.Lx, gx)
    np.testing.assert_array_equal(d.Lxx, gxx)
    assert crosscheck._per_phase(pr, us)[1].shape == (20, 2)
