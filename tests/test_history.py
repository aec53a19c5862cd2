"""The command history as state (agents.control.history) and the residual stack (agents.learning.stack).

References: the delayed env's own step (brachiation_env.env with ``delay_steps``), central
differences, the Python reference paths of the composite model (predict_J + einsum) against
the fused kernels.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import Pendulum, central_diff

from agents.brachiation.learning import LearningSettings, make_composite, oracle_plan
from agents.brachiation.problem import BrachiatorDynamics, hold_command
from agents.control.costs import QuadraticPointCost, QuadraticRunningCost
from agents.control.history import CommandHistory, HistoryTransition, with_command_history
from agents.control.ocp import HybridProblem, Phase
from agents.learning.lwpr import LWPR
from agents.learning.stack import ResidualStack
from brachiation_env import _kernels
from brachiation_env.env import BrachiationEnv
from brachiation_env.params import nominal_params


@pytest.mark.parametrize(("n_hist", "delay"), [(1, 0), (1, 1), (3, 0), (3, 2), (4, 4)])
def test_history_step_and_jacobians(n_hist, delay):
    """Step = inner step on the applied command + shift; Jacobians match central differences;
    the compiled brachiator history step equals the Python one exactly."""
    inner = BrachiatorDynamics(nominal_params())
    m = CommandHistory(inner, n_hist, delay)
    rng = np.random.default_rng(n_hist + delay)
    x = rng.normal(size=(6, m.n_x)) * 0.4
    u = rng.normal(size=(6, 2)) * 0.5
    nxt = m.step(x, u, 0.01, "rk4")
    applied = u if delay == 0 else x[:, 8 + 2 * (n_hist - delay) : 10 + 2 * (n_hist - delay)]
    np.testing.assert_array_equal(nxt[:, :8], inner.step(x[:, :8], applied, 0.01, "rk4"))
    np.testing.assert_array_equal(nxt[:, 8:], np.hstack([x[:, 10:], u]))
    _, A, B = m.discrete_jacobians(x, u, 0.01, "rk4")
    eps = 1e-6
    for i in range(m.n_x):
        e = np.zeros(m.n_x)
        e[i] = eps
        num = (m.step(x + e, u, 0.01, "rk4") - m.step(x - e, u, 0.01, "rk4")) / (2 * eps)
        np.testing.assert_allclose(A[:, :, i], num, atol=1e-7)
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        num = (m.step(x, u + e, 0.01, "rk4") - m.step(x, u - e, 0.01, "rk4")) / (2 * eps)
        np.testing.assert_allclose(B[:, :, i], num, atol=1e-7)
    p = np.append(nominal_params().packed, float(delay))
    out = np.empty(m.n_x)
    _kernels.step_hist_into(
        x[0], u[0], p, 0.01, 1, True, out, np.empty((5, m.n_x)), np.empty((0, 0))
    )
    np.testing.assert_array_equal(out, nxt[0])


@pytest.mark.parametrize("delay", [1, 2])
def test_delayed_model_equals_the_delayed_env_step(delay):
    """The planner's delayed model (history d, delay d, the env's RK4 substeps) reproduces the
    env with ``delay_steps = d`` step for step, bit for bit, from the hold command on."""
    env = BrachiationEnv(plant={"delay_steps": delay}, substeps=1)
    env.reset(seed=0, options={"phase": 1})
    model = CommandHistory(BrachiatorDynamics(env.subsystem_params), delay, delay)
    box = env.params.box
    xa = np.concatenate([env.state, np.tile(hold_command(env.state, box.low, box.high), delay)])
    rng = np.random.default_rng(1)
    for _ in range(60):
        a = env.command_to_action(rng.uniform(box.low, box.high))
        u = env.action_to_command(a)
        env.step(a)
        xa = model.step(xa[None], u[None], 0.01, "rk4")[0]
        np.testing.assert_array_equal(xa[:8], env.state)


def test_lifted_problem_keeps_the_costs_and_maps_the_history_at_a_switch():
    """Costs see only x (zero derivatives in the history); a switch maps each kept command."""
    ph = Phase(Pendulum(), QuadraticRunningCost(np.eye(2), [0.1]), 5, 0.1, integrator="rk4")
    term = QuadraticPointCost(np.eye(2), [1.0, 0.0])

    class Flip:
        def Delta(self, x):  # noqa: N802
            return -np.asarray(x)

        def Gamma(self, x):  # noqa: N802
            return -np.eye(2)

    from agents.control.ocp import Switch

    prob = HybridProblem([ph, ph], [Switch(Flip(), term)], term, [0.2, 0.0], [-2.0], [2.0])
    lifted = with_command_history(prob, [[0.5], [0.7]], command_map=np.array([[-1.0]]))
    x = np.array([0.3, -0.1, 0.5, 0.7])
    sw = lifted.switches[0]
    np.testing.assert_array_equal(sw.transition.Delta(x), [-0.3, 0.1, -0.5, -0.7])
    np.testing.assert_array_equal(np.diag(sw.transition.Gamma(x)), [-1, -1, -1, -1])
    assert lifted.terminal_cost.phi(x) == term.phi(x[:2])
    np.testing.assert_array_equal(lifted.terminal_cost.phi_x(x)[2:], 0.0)
    d = lifted.phases[0].running_cost.h_derivatives(x[None], np.array([[0.3]]))
    assert d.h_x.shape == (1, 4) and np.all(d.h_xx[:, 2:, :] == 0) and np.all(d.h_x[:, 2:] == 0)
    np.testing.assert_array_equal(lifted.x0, [0.2, 0.0, 0.5, 0.7])


def test_oracle_of_a_delayed_plant_grasps():
    """The plan on the delayed plant's own model (history d = delay d) grasps the first bar
    within 1 mm when executed on the delayed env (measured 0.31 / 0.32 mm for d = 2 / 4)."""
    from agents.brachiation.learning import BrachiationInterface, BrachiationPlanner
    from agents.learning.ilqgld import run_episode
    from brachiation_env.plant import Plant

    plant = Plant.from_spec({"delay_steps": 2})
    s = LearningSettings()
    res = oracle_plan(1, plant, settings=s)
    env = BrachiationEnv(plant=plant)
    planned = BrachiationPlanner(1, settings=s)._planned(res)
    data = run_episode(env, planned, BrachiationInterface(env, 1, 2))
    assert data.error < 1e-3, data.error


def _trained_stack_composite(seed=0):
    comp = make_composite(1)
    assert isinstance(comp.residual, ResidualStack)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(400, comp.n_x)) * 0.3
    u = rng.uniform(-1.0, 1.0, size=(400, 2))
    y = np.column_stack([np.sin(x[:, 0]), x[:, 2] * x[:, 1], 0.3 * x[:, 4] - u[:, 0], x[:, 6]])
    comp.residual.norm_out = y.std(axis=0)
    for _ in range(3):
        comp.residual.update(comp.z(x, u), y)
    return comp, x[:20], u[:20]


def test_stack_fused_kernels_equal_the_python_path():
    """A two-model stack (joint and servo LWPR): the fused rollout and Jacobians equal the
    reference path (per-knot step; predict_J with the chain rule) to rounding."""
    comp, x, u = _trained_stack_composite()
    assert all(int(k) > 0 for k in comp.residual.num_rfs)
    d_dt, A, B = comp.discrete_jacobians(x, u, 0.01, "rk4")
    state = comp.residual.kernel_states
    comp.residual.kernel_states = lambda: None  # the Python path
    try:
        d_ref, A_ref, B_ref = comp.discrete_jacobians(x, u, 0.01, "rk4")
        n, na = 15, 3
        uff = np.random.default_rng(2).uniform(-1, 1, (n, na, 2))
        xbar = np.zeros((n + 1, comp.n_x))
        gains = np.zeros((n, 2, comp.n_x))
        lo, hi = np.array([-1.5, 0.0]), np.array([1.5, 1.5])
        X_ref, U_ref = comp.rollout_feedback(x[:na], uff, xbar, gains, lo, hi, 0.01, "rk4")
    finally:
        comp.residual.kernel_states = state
    X, U = comp.rollout_feedback(x[:na], uff, xbar, gains, lo, hi, 0.01, "rk4")
    np.testing.assert_allclose(A, A_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(B, B_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d_dt, d_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(X, X_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(U, U_ref)


def test_stack_jacobian_matches_finite_differences():
    comp, x, u = _trained_stack_composite(1)
    Z = comp.z(x, u)
    Y, J = comp.residual.predict_J(Z, comp.cutoff)
    eps = 1e-6
    for i in range(Z.shape[1]):
        e = np.zeros(Z.shape[1])
        e[i] = eps
        num = (
            comp.residual.predict(Z + e, comp.cutoff) - comp.residual.predict(Z - e, comp.cutoff)
        ) / (2 * eps)
        np.testing.assert_allclose(J[:, :, i], num, rtol=1e-4, atol=1e-6)


def test_stack_save_load_round_trip(tmp_path):
    comp, x, u = _trained_stack_composite(2)
    paths = comp.residual.save(tmp_path / "lwpr_phase1.npz")
    assert [p.name for p in paths] == ["lwpr_phase1.npz", "lwpr_phase1.part1.npz"]
    again = make_composite(1, lwpr=[LWPR.load(p) for p in paths])
    np.testing.assert_array_equal(
        again.residual.predict(comp.z(x, u)), comp.residual.predict(comp.z(x, u))
    )


# --------------------------------------------------------------------------- command history


def _history_states(rng, model, n=4):
    return rng.normal(size=(n, model.n_x)) * 0.4, rng.normal(size=(n, model.n_u)) * 0.5


@pytest.mark.parametrize(("n_hist", "delay"), [(1, 0), (3, 2), (2, 2)])
def test_history_continuous_model_drives_the_inner_model_with_the_delayed_command(n_hist, delay):
    """``f`` and ``linearize`` of the history model: the inner ``f`` at the applied command
    ``u`` (d = 0) or the kept ``p_{h-d+1}`` (taken here by hand from x), zero rate of the
    history; ``f_x``, ``f_u`` against central differences of ``f``."""
    inner = BrachiatorDynamics(nominal_params())
    m = CommandHistory(inner, n_hist, delay)
    x, u = _history_states(np.random.default_rng(10 + n_hist + delay), m)
    i = 8 + 2 * (n_hist - delay)
    applied = u if delay == 0 else x[:, i : i + 2]
    f = m.f(x, u)
    np.testing.assert_array_equal(f[:, :8], inner.f(x[:, :8], applied))
    np.testing.assert_array_equal(f[:, 8:], 0.0)
    F, Fx, Fu = m.linearize(x, u)
    np.testing.assert_array_equal(F, f)
    for r in range(x.shape[0]):
        fd_x = central_diff(lambda xi, r=r: m.f(xi, u[r]), x[r])
        fd_u = central_diff(lambda ui, r=r: m.f(x[r], ui), u[r])
        # central differences of a smooth f at eps 1e-6: ~1e-9 absolute here (helpers doc)
        np.testing.assert_allclose(Fx[r], fd_x, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(Fu[r], fd_u, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(("n_hist", "delay"), [(1, 0), (2, 1)])
def test_history_time_derivative_matches_central_differences_in_dt(n_hist, delay):
    """``∂x_a'/∂Δt`` (the temporal gradient's input): the inner state's rows equal central
    differences of :meth:`step` in Δt, the history's rows are zero (the shift has no Δt)."""
    m = CommandHistory(BrachiatorDynamics(nominal_params()), n_hist, delay)
    x, u = _history_states(np.random.default_rng(20 + n_hist), m)
    d_dt, _, _ = m.discrete_jacobians(x, u, 0.01, "rk4")
    eps = 1e-6
    fd = (m.step(x, u, 0.01 + eps, "rk4") - m.step(x, u, 0.01 - eps, "rk4")) / (2 * eps)
    assert np.abs(fd[:, :8]).max() > 1.0  # the check is not vacuous
    np.testing.assert_allclose(d_dt, fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(d_dt[:, 8:], 0.0)


def test_history_rejects_a_delay_beyond_the_kept_commands():
    """``delay`` must lie in ``[0, n_hist]`` (a delay d needs the command of d steps ago)."""
    inner = BrachiatorDynamics(nominal_params())
    for n_hist, delay in ((2, 3), (1, 2), (2, -1), (2, True)):
        with pytest.raises(ValueError, match="delay must be an int"):
            CommandHistory(inner, n_hist, delay)
    with pytest.raises(ValueError, match="n_hist must be an int"):
        CommandHistory(inner, 0, 0)


def test_history_step_broadcasts_one_command_over_a_batch_of_two():
    """A single command with a batch of states is used for every state (two states is the
    smallest batch; each row must equal the step of that state alone)."""
    m = CommandHistory(BrachiatorDynamics(nominal_params()), 2, 1)
    x, u = _history_states(np.random.default_rng(30), m, n=2)
    out = m.step(x, u[0], 0.01, "rk4")
    for r in range(2):
        np.testing.assert_array_equal(out[r], m.step(x[r], u[0], 0.01, "rk4"))
    np.testing.assert_array_equal(out[:, -2:], np.tile(u[0], (2, 1)))


class _Mirror:
    """A switch of a two-dimensional state: ``Δ(x) = (x_1, −x_0)``."""

    def Delta(self, x):  # noqa: N802 (paper's symbol)
        x = np.asarray(x, dtype=float)
        return np.stack([x[..., 1], -x[..., 0]], axis=-1)

    def Gamma(self, x):  # noqa: N802 (paper's symbol)
        return np.array([[0.0, 1.0], [-1.0, 0.0]])


def test_history_transition_maps_each_kept_command_by_a_non_symmetric_map():
    """Two kept two-entry commands through ``M = [[1, 2], [0, −1]]`` (not symmetric, so M and
    Mᵀ differ): ``Δ`` by hand, ``Γ`` against central differences of ``Δ``."""
    M = np.array([[1.0, 2.0], [0.0, -1.0]])
    tr = HistoryTransition(_Mirror(), 2, 2, M)
    x = np.array([0.3, -0.2, 1.0, 0.5, -0.4, 0.25])
    # head (x_1, −x_0); p_1 = (1, 0.5) → (1 + 1, −0.5); p_2 = (−0.4, 0.25) → (0.1, −0.25)
    np.testing.assert_allclose(tr.Delta(x), [-0.2, -0.3, 2.0, -0.5, 0.1, -0.25], rtol=1e-15)
    np.testing.assert_allclose(tr.Gamma(x), central_diff(tr.Delta, x), rtol=1e-8, atol=1e-9)
