"""The command history as state (agents.control.history) and the residual stack (agents.learning.stack).

References: the delayed env's own step (brachiation_env.env with ``delay_steps``), central
differences, the Python reference paths of the composite model (predict_J + einsum) against
the fused kernels.
"""

from __future__ import annotations

import dataclasses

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
from brachiation_env import _kernels, dynamics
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


@pytest.mark.parametrize(("n_hist", "delay"), [(3, 0), (1, 1), (3, 2), (4, 4)])
def test_compiled_history_rate_and_jacobians_match_finite_differences(n_hist, delay):
    """``_kernels.eval_state_hist`` (the planner's compiled history model): the rate is
    f(state, applied command) with zero history rows; its f_x and f_u equal central differences
    of that rate (h = 1e-6, atol 1e-6·max(1, |FD|)); with a delay d the servo rows depend on the
    kept command u_{k−d} by α² = diag(400, 625) (paper §3: α = (20, 25) rad/s) and not on u."""
    params = nominal_params()
    p = np.append(params.packed, float(delay))
    n = 8 + 2 * n_hist
    rng = np.random.default_rng(10 * n_hist + delay)
    x, u = rng.normal(size=n) * 0.4, rng.normal(size=2) * 0.5

    def rate(z, v):
        out = np.empty(n)
        _kernels.eval_state_hist(z, v, p, out, np.zeros((n, n)), np.zeros((n, 2)), False)
        return out

    fout, fx, fu = np.empty(n), np.zeros((n, n)), np.zeros((n, 2))
    _kernels.eval_state_hist(x, u, p, fout, fx, fu, True)
    applied = u if delay == 0 else x[n - 2 * delay : n - 2 * delay + 2]
    np.testing.assert_allclose(fout[:8], dynamics.f(x[:8], applied, params), rtol=1e-14)
    assert not fout[8:].any()
    num_x = central_diff(lambda z: rate(z, u), x)
    num_u = central_diff(lambda v: rate(x, v), u)
    scale = max(1.0, np.abs(num_x).max())
    np.testing.assert_allclose(fx, num_x, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(fu, num_u, rtol=0, atol=1e-6 * scale)
    if delay:
        j = n - 2 * delay
        np.testing.assert_allclose(fx[6:8, j : j + 2], np.diag([400.0, 625.0]), rtol=1e-14)
        assert not fu.any()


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


# --- residual stack: validation, block order, training, norm_out, num_rfs, kernel states


class _PlainModel:
    """A duck-typed stack model: ``y = Z @ W`` (no kernel_state), its norm_out a plain attribute."""

    def __init__(self, W, rfs):
        self.W = np.asarray(W, dtype=float)
        self.n_in, self.n_out = self.W.shape
        self.norm_out = np.ones(self.n_out)
        self.num_rfs = np.asarray(rfs)

    def predict(self, Z, cutoff=0.001):
        return np.asarray(Z) @ self.W

    def predict_J(self, Z, cutoff=0.001):
        return self.predict(Z), np.broadcast_to(self.W.T, (len(Z), *self.W.T.shape)).copy()


def test_stack_rejects_mismatched_models_and_inputs():
    with pytest.raises(ValueError, match="need one input set per model, got 0 and 0"):
        ResidualStack([], [])
    with pytest.raises(ValueError, match="need one input set per model, got 1 and 2"):
        ResidualStack([LWPR(2, 1)], [[0, 1], [2]])
    with pytest.raises(ValueError, match=r"a model has n_in 3, its inputs \[0, 1\]"):
        ResidualStack([LWPR(3, 1)], [[0, 1]])


def test_stack_trains_each_model_on_its_inputs_and_its_block_like_a_lone_model():
    """Reference: each model trained alone on ``(Z[:, inputs_i], Y[:, block_i])`` (the same
    LWPR settings and data) predicts exactly what the stack's block predicts; the blocks
    have different targets, so a model trained on the other block's rows differs."""
    rng = np.random.default_rng(7)
    Z = rng.uniform(-1, 1, (300, 5))
    Y = np.column_stack([np.sin(2 * Z[:, 0]), Z[:, 3] ** 2, -Z[:, 4] + 0.5 * Z[:, 1]])
    ins, blocks = [[0, 2], [1, 3, 4]], [slice(0, 1), slice(1, 3)]

    def fresh():
        return [LWPR(2, 1, init_D=4.0), LWPR(3, 2, init_D=4.0)]

    stack = ResidualStack(fresh(), ins)
    assert stack.n_out == 3 and stack.n_z == 5 and stack.outputs == blocks
    lone = fresh()
    for m, ix, sl in zip(lone, ins, blocks, strict=True):
        m.update(np.ascontiguousarray(Z[:, ix]), np.ascontiguousarray(Y[:, sl]))
    stack.update(Z, Y)
    Zt = rng.uniform(-1, 1, (20, 5))
    for cutoff in (0.0, 0.001):  # LWPR's default cutoff is 0, the stack's 0.001
        ref = np.hstack(
            [
                m.predict(np.ascontiguousarray(Zt[:, ix]), cutoff)
                for m, ix in zip(lone, ins, strict=True)
            ]
        )
        np.testing.assert_array_equal(stack.predict(Zt, cutoff), ref)
        np.testing.assert_array_equal(stack.predict(Zt[3], cutoff), ref[3])
    np.testing.assert_array_equal(stack.num_rfs, np.concatenate([m.num_rfs for m in lone]))
    assert stack.num_rfs.tolist() != stack.num_rfs[::-1].tolist()  # the order is checked


def test_stack_norm_out_blocks_are_copies_in_model_order():
    a, b = _PlainModel(np.ones((2, 1)), [3]), _PlainModel(np.ones((3, 2)), [5, 6])
    stack = ResidualStack([a, b], [[0, 1], [0, 2, 3]])
    value = np.array([2.0, 3.0, 4.0])
    stack.norm_out = value
    value[:] = -1.0  # the caller's array changes later: the models keep what they were given
    np.testing.assert_array_equal(a.norm_out, [2.0])
    np.testing.assert_array_equal(b.norm_out, [3.0, 4.0])
    np.testing.assert_array_equal(stack.norm_out, [2.0, 3.0, 4.0])
    stack.norm_out = 0.5  # a scalar reaches every block
    np.testing.assert_array_equal(stack.norm_out, [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(stack.num_rfs, [3, 5, 6])


def test_stack_uses_the_python_path_if_one_model_has_no_kernel_state():
    """The fused kernels need every model's state: one plain model makes it ``None``; and
    ``predict_J`` passes the cutoff on (an LWPR's activations below it are dropped)."""
    lw = LWPR(2, 1, init_D=1.0)
    rng = np.random.default_rng(3)
    Z = rng.uniform(-1, 1, (200, 3))
    lw.update(np.ascontiguousarray(Z[:, :2]), np.sin(Z[:, :1]))
    stack = ResidualStack([lw, _PlainModel(np.ones((1, 1)), [1])], [[0, 1], [2]])
    assert stack.kernel_states() is None
    assert len(ResidualStack([lw], [[0, 1]]).kernel_states()) == 1
    Zt = np.array([[3.0, 3.0, 0.0], [0.1, -0.2, 1.0]])  # the first point far from the data
    for cutoff in (0.0, 0.5):
        Y, J = stack.predict_J(Zt, cutoff)
        y_ref, j_ref = lw.predict_J(np.ascontiguousarray(Zt[:, :2]), cutoff)
        np.testing.assert_array_equal(Y[:, :1], y_ref)
        np.testing.assert_array_equal(J[:, :1, :2], j_ref)
        np.testing.assert_array_equal(J[:, :1, 2], 0.0)
    assert not np.array_equal(lw.predict_J(Zt[:, :2], 0.0)[0], lw.predict_J(Zt[:, :2], 0.5)[0])


# --- the recipe's residual layout (agents.brachiation.recipe.make_composite)


def test_recipe_stack_reads_the_documented_quantities_with_their_scales():
    """Each model's input columns of z hold the quantities LearningSettings documents, against
    x, u and the nominal f̃ itself: the joint model (q, q̇, ã), the servo model (q2, qm, q̇m, the
    4 kept commands, u); each column's LWPR scale is that quantity's (NORM_IN, a kept command
    the command's); rows (2, 3 | 6, 7) with their angle rows (0, 1 | 4, 5)."""
    from agents.brachiation.recipe import NORM_FEATURES, NORM_IN

    comp = make_composite(1)
    rng = np.random.default_rng(11)
    x = rng.normal(size=(5, comp.n_x)) * 0.4
    u = rng.uniform(-1.0, 1.0, size=(5, 2))
    Z = comp.z(x, u)
    joint_ix, servo_ix = comp.residual.inputs
    a = comp.nominal.f(x, u)[:, 2:4]
    np.testing.assert_array_equal(Z[:, joint_ix], np.hstack([x[:, :4], a]))
    np.testing.assert_array_equal(Z[:, servo_ix], np.hstack([x[:, [1, 4, 5, 6, 7]], x[:, 8:], u]))
    joint, servo = comp.residual.models
    scales = np.array(NORM_IN + NORM_FEATURES)
    np.testing.assert_array_equal(joint.norm_in, scales[[0, 1, 2, 3, 10, 11]])
    np.testing.assert_array_equal(
        servo.norm_in, np.concatenate([scales[[1, 4, 5, 6, 7]], np.tile(scales[8:10], 5)])
    )
    assert scales[8] != scales[10]  # a kept command scaled as ã would be seen
    assert comp.rows == (2, 3, 6, 7) and comp.coupled_rows == (0, 1, 4, 5)
    assert [m.n_out for m in comp.residual.models] == [2, 2]


def test_recipe_maps_each_row_to_its_own_coupled_row_in_any_order():
    """Rows listed servo first: the composite keeps the joint model's rows first, each row
    with the angle row the settings pair it with (6→4, 2→0, ...)."""
    s = LearningSettings(rows=(6, 7, 2, 3), coupled_rows=(4, 5, 0, 1))
    comp = make_composite(1, settings=s)
    assert comp.rows == (2, 3, 6, 7) and comp.coupled_rows == (0, 1, 4, 5)


def test_recipe_models_get_the_documented_lwpr_settings():
    """The LWPR settings LearningSettings documents (SPEC §10 and docs/learning.md: w_gen 0.2,
    λ 0.99 → 0.99, add_threshold 1.5, a fixed metric) reach both models, and the servo model's
    initial metric is SERVO_INIT_D with HISTORY_D along each kept command."""
    from agents.brachiation.recipe import HISTORY_D, SERVO_INIT_D

    comp = make_composite(1)
    for m in comp.residual.models:
        assert (m.w_gen, m.init_lambda, m.final_lambda, m.add_threshold) == (0.2, 0.99, 0.99, 1.5)
        assert m.update_D is False and m.penalty == 1e-6 and m.diag_only is True
    joint, servo = comp.residual.models
    np.testing.assert_array_equal(np.diag(joint.init_D), [1000.0, 5000.0, 50.0, 10.0, 3.0, 1.5])
    want = SERVO_INIT_D[:5] + (HISTORY_D,) * 8 + SERVO_INIT_D[5:]
    np.testing.assert_array_equal(np.diag(servo.init_D), want)
    odd = dataclasses.replace(
        LearningSettings(), final_lambda=0.999, update_D=True, w_gen=0.3, add_threshold=0.7
    )
    for m in make_composite(1, settings=odd).residual.models:
        assert (m.w_gen, m.init_lambda, m.final_lambda, m.add_threshold) == (0.3, 0.99, 0.999, 0.7)
        assert m.update_D is True


def test_recipe_layout_is_checked_when_the_settings_are_made():
    """Mistakes the compiled kernels would not bounds-check are refused by LearningSettings."""
    cases = [
        ({"coupled_rows": (0, 1)}, r"coupled_rows must pair with rows \(2, 3, 6, 7\)"),
        ({"servo_rows": (9,)}, r"servo_rows must be distinct ints in \[0, 7\]"),
        ({"command_history": 9}, r"command_history must be an int in \[0, 8\]"),
        ({"command_history": -1}, r"command_history must be an int in \[0, 8\]"),
    ]
    for kw, match in cases:
        with pytest.raises(ValueError, match=match):
            LearningSettings(**kw)
    assert LearningSettings(command_history=8).command_history == 8  # the bound itself is valid


def test_quick_settings_are_the_documented_reduced_budget():
    """quick_settings' docstring: 1 artificial target × 2 noisy runs, 3 pre-training passes, at
    most 2 iLQG-LD episodes of 2 passes, no minimum number of episodes per kind."""
    from agents.brachiation.recipe import quick_settings

    q = quick_settings()
    assert (q.loop.n_pretrain, q.loop.n_noisy, q.loop.max_episodes) == (1, 2, 2)
    assert (q.pretrain_passes, q.episode_passes, q.min_episodes_by_kind) == (3, 2, ())
    assert LearningSettings().min_episodes_by_kind != ()  # the default has minima to drop


def test_recipe_metric_per_input_follows_each_input_not_its_position():
    """A non-default servo metric: each of the 7 servo inputs keeps its own init_D with the 8
    kept commands' HISTORY_D between the state inputs and u (the order of the model's
    inputs); a scalar joint metric is the isotropic one."""
    from agents.brachiation.recipe import HISTORY_D

    s = LearningSettings(servo_init_D=(20.0, 21.0, 22.0, 2.0, 3.0, 5.0, 6.0), init_D=7.0)
    joint, servo = make_composite(1, settings=s).residual.models
    np.testing.assert_array_equal(joint.init_D, 7.0 * np.eye(6))
    want = (20.0, 21.0, 22.0, 2.0, 3.0) + (HISTORY_D,) * 8 + (5.0, 6.0)
    np.testing.assert_array_equal(np.diag(servo.init_D), want)
