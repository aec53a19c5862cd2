"""The step-residual composite model (iLQG-LD's planning model, agents.learning.composite).

References: the nominal and true brachiator steps (compiled kernels of brachiation_env, the
plant the env runs: RK4 with 2 substeps per 0.01-s step) and the env itself.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from helpers import NORM_IN, NoKernels, central_diff
from helpers import swing_samples as _samples

import brachiation_env  # noqa: F401 (registers the ids)
from agents.brachiation.problem import BrachiatorDynamics
from agents.control.discretisation import discrete_jacobians
from agents.learning.composite import CompiledStep, StepResidualDynamics, nmse
from agents.learning.lwpr import LWPR
from brachiation_env import _kernels
from brachiation_env.constants import ENV_ID
from brachiation_env.params import nominal_params, true_params

DT = 0.01
SUB = 2  # the brachiator's subsystem of a first brachiation


def _true_step(x, u, substeps=2):
    out = np.empty_like(x)
    _kernels.step_batch(x, u, true_params().subsystem(SUB).packed, DT, substeps, True, out)
    return out


class Oracle:
    """The exact residual of the plant's step, (F_true − F̃)[rows]/Δt, as a residual model."""

    def __init__(self, comp_rows, inputs_all=True, integrator="rk4"):
        self.rows = np.array(comp_rows)
        self.nom = BrachiatorDynamics(nominal_params().subsystem(SUB))
        self.integrator = integrator

    def predict(self, z, cutoff=0.0):
        x, u = np.ascontiguousarray(z[:, :8]), np.ascontiguousarray(z[:, 8:])
        nominal = self.nom.step(x, u, DT, self.integrator)
        return (_true_step(x, u) - nominal)[:, self.rows] / DT


def _nominal():
    return BrachiatorDynamics(nominal_params().subsystem(SUB))


def test_untrained_residual_equals_nominal():
    """An LWPR without data predicts 0: step, Jacobians and f equal the nominal's exactly."""
    rng = np.random.default_rng(1)
    x, u = _samples(rng, 50)
    nom = _nominal()
    comp = StepResidualDynamics(nom, LWPR(10, 2, norm_in=NORM_IN))
    np.testing.assert_array_equal(comp.step(x, u, DT, "rk4"), nom.step(x, u, DT, "rk4"))
    for got, want in zip(
        comp.discrete_jacobians(x, u, DT, "rk4"),
        discrete_jacobians(nom, x, u, DT, "rk4"),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(comp.f(x, u), nom.f(x, u))


def test_exact_residual_gives_the_true_step():
    """With the exact residual of all rows the composite step is the plant's step (2 RK4
    substeps) to rounding; with the paper's 2 outputs on ddq (angle rows coupled by Δt²/2)
    the velocity rows are exact and the angle rows within 6e-5 rad (measured max 4.7e-5 of a
    residual of up to 8.4e-4 rad per step)."""
    rng = np.random.default_rng(2)
    x, u = _samples(rng, 500)
    true = _true_step(x, u)
    full = StepResidualDynamics(_nominal(), Oracle(range(8)), rows=range(8), coupled_rows=None)
    np.testing.assert_allclose(full.step(x, u, DT, "rk4"), true, rtol=0, atol=1e-12)
    paper = StepResidualDynamics(_nominal(), Oracle((2, 3)))
    got = paper.step(x, u, DT, "rk4")
    np.testing.assert_allclose(got[:, 2:4], true[:, 2:4], rtol=0, atol=1e-12)
    assert np.max(np.abs(got[:, :2] - true[:, :2])) < 6e-5
    assert np.max(np.abs(_nominal().step(x, u, DT, "rk4")[:, :2] - true[:, :2])) > 5e-4
    # the same through the env's reset/step (the plant of iLQG-LD)
    env = gym.make(ENV_ID)
    base = env.unwrapped
    for i in range(5):
        obs, _ = env.reset(options={"phase": 1, "state": x[i]})
        action = base.command_to_action(u[i])  # float32: the env applies a rounded command
        obs, *_ = env.step(action)
        ui = base.action_to_command(action)
        np.testing.assert_allclose(full.step(x[i], ui, DT, "rk4"), obs[:8], rtol=0, atol=1e-12)


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_targets_recover_the_exact_residual(integrator):
    """For every integrator the planner offers: the learning targets of the plant's steps are
    the exact residual against *that* integrator's nominal step, and the composite step with
    that residual (all rows) is the plant's step. The two nominal steps differ by far more
    than the tolerance (checked), so targets computed with the wrong integrator fail here."""
    rng = np.random.default_rng(3)
    x, u = _samples(rng, 100)
    true = _true_step(x, u)
    comp = StepResidualDynamics(_nominal(), Oracle((2, 3), integrator=integrator))
    np.testing.assert_allclose(
        comp.targets(x, u, true, DT, integrator),
        Oracle((2, 3), integrator=integrator).predict(comp.z(x, u)), rtol=0, atol=1e-12,
    )  # fmt: skip
    full = StepResidualDynamics(
        _nominal(), Oracle(range(8), integrator=integrator), rows=range(8), coupled_rows=None
    )
    y = full.targets(x, u, true, DT, integrator)
    np.testing.assert_allclose(y, full.residual.predict(full.z(x, u)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(full.step(x, u, DT, integrator), true, rtol=0, atol=1e-12)
    gap = np.abs(_nominal().step(x, u, DT, "rk4") - _nominal().step(x, u, DT, "euler")).max()
    assert gap > 1e-4, gap


def _trained(seed, norm_in, f_fn=None, **composite):
    """A composite model whose LWPR (init_D 3) saw one pass of 1500 swing samples' exact
    step residuals; returns (model, x, u)."""
    x, u = _samples(np.random.default_rng(seed), 1500)
    nom = _nominal()
    lw = LWPR(len(norm_in), 2, init_D=3.0, w_gen=0.2, norm_in=norm_in)
    step = CompiledStep(_kernels.step_into, nom._packed, f_fn=f_fn)
    comp = StepResidualDynamics(nom, lw, compiled_step=step, **composite)
    y = comp.targets(x, u, _true_step(x, u), DT, "rk4")
    lw.norm_out = y.std(axis=0)
    lw.update(comp.z(x, u), y)
    return comp, x, u


@pytest.fixture(scope="module")
def trained():
    return _trained(4, NORM_IN)


def _assert_step_jacobians(comp, xs, us, A, B):
    """A, B of each state against central differences of ``comp.step`` (relative < 1e-5)."""
    for i in range(xs.shape[0]):
        fd_a = central_diff(lambda x, i=i: comp.step(x, us[i], DT, "rk4"), xs[i])
        fd_b = central_diff(lambda u, i=i: comp.step(xs[i], u, DT, "rk4"), us[i])
        np.testing.assert_allclose(A[i], fd_a, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(B[i], fd_b, rtol=1e-5, atol=1e-7)


def test_discrete_jacobians_match_finite_differences(trained):
    """A, B of the composite step against central differences of :meth:`step` (cutoff 0 so the
    prediction is smooth); relative error < 1e-5."""
    comp, x, u = trained
    comp = StepResidualDynamics(comp.nominal, comp.residual, cutoff=0.0)
    xs, us = x[:5], u[:5]
    _, A, B = comp.discrete_jacobians(xs, us, DT, "rk4")
    _assert_step_jacobians(comp, xs, us, A, B)


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_fused_jacobians_equal_the_numpy_chain_rule(trained, integrator):
    """discrete_jacobians' compiled path (LWPR predict_J and the chain rule in one call) gives
    the numbers of the NumPy path (predict_J, then einsum / matmul) bit for bit."""
    comp, x, u = trained
    slow = StepResidualDynamics(comp.nominal, NoKernels(comp.residual))
    fast = comp.discrete_jacobians(x[:200], u[:200], DT, integrator)
    ref = slow.discrete_jacobians(x[:200], u[:200], DT, integrator)
    nominal = discrete_jacobians(comp.nominal, x[:200], u[:200], DT, integrator)
    for got, want, nom in zip(fast, ref, nominal, strict=True):
        np.testing.assert_array_equal(got, want)
        assert np.max(np.abs(got - nom)) > 1e-6  # the residual's part is in there


def _rollout_args(x, rng, n=40, na=3):
    """``rollout_feedback``'s arguments: ``na`` random feedback laws of ``n`` knots from x[0]."""
    return (
        np.repeat(x[:1], na, 0), rng.uniform(-1, 1, (n, na, 2)), rng.normal(0, 0.1, (n + 1, 8)),
        rng.normal(0, 0.2, (n, 2, 8)), np.array([-np.pi / 2, 0]), np.array([np.pi / 2, np.pi / 2]),
        DT, "rk4",
    )  # fmt: skip


def _assert_same_rollout(fast, slow, args):
    """``fast`` and ``slow`` roll out the same (1e-12), and the residual mattered: the
    nominal-only rollout differs by > 1e-3."""
    X, U = fast.rollout_feedback(*args)
    X2, U2 = slow.rollout_feedback(*args)
    np.testing.assert_allclose(X, X2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(U, U2, rtol=0, atol=1e-12)
    Xn, _ = fast.nominal.rollout_feedback(*args)
    assert np.max(np.abs(Xn - X)) > 1e-3


def test_fused_rollout_equals_the_python_loop(trained):
    """The compiled rollout (nominal step + LWPR prediction fused) equals the knot-by-knot loop."""
    comp, x, _ = trained
    slow = StepResidualDynamics(comp.nominal, comp.residual)
    _assert_same_rollout(comp, slow, _rollout_args(x, np.random.default_rng(5)))


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_features_from_the_steps_first_stage(trained_features, integrator):
    """``CompiledStep(f_in_scratch=True)``: the fused rollout reads the feature inputs from the
    step's first stage instead of evaluating f̃ again, and rolls out the same, bit for bit (the
    brachiator's step leaves f̃(x, u) there with one substep); with two substeps the flag is
    ignored (the first stage of the last substep is not f̃(x, u))."""
    comp, x, _ = trained_features
    args = list(_rollout_args(x, np.random.default_rng(9)))
    args[-1] = integrator
    X, U = comp.rollout_feedback(*args)
    for substeps in (1, 2):
        cs = CompiledStep(
            _kernels.step_into, comp.nominal._packed, substeps=substeps, f_fn=_kernels.eval_state,
            f_in_scratch=True,
        )  # fmt: skip
        other = StepResidualDynamics(
            comp.nominal, comp.residual, inputs=FEATURE_INPUTS, features=FEATURES,
            compiled_step=cs,
        )  # fmt: skip
        ref = comp if substeps == 1 else StepResidualDynamics(
            comp.nominal, comp.residual, inputs=FEATURE_INPUTS, features=FEATURES,
            compiled_step=CompiledStep(
                _kernels.step_into, comp.nominal._packed, substeps=2, f_fn=_kernels.eval_state
            ),
        )  # fmt: skip
        X1, U1 = other.rollout_feedback(*args)
        X2, U2 = ref.rollout_feedback(*args)
        np.testing.assert_array_equal(X1, X2)
        np.testing.assert_array_equal(U1, U2)
        if substeps == 1:
            np.testing.assert_array_equal(X1, X)


def test_function_address_is_the_dispatcher_looked_up_once(trained):
    """The kernels' step by address (``FunctionAddress``) rolls out what the dispatcher passed
    directly rolls out, bit for bit; a pickled copy carries the dispatcher, not the address
    (which means nothing in another process), and finds the same address again here."""
    import pickle

    from agents.learning import _composite_kernels as ck

    comp, x, _ = trained
    cs = comp.compiled_step
    assert isinstance(cs.fn_arg, ck.FunctionAddress)
    addr = cs.fn_arg.__wrapper_address__()
    assert addr > 0 and cs.fn_arg.__wrapper_address__() == addr
    copy = pickle.loads(pickle.dumps(cs.fn_arg))
    assert copy._addr is None and copy.fn is cs.fn_arg.fn
    assert copy.__wrapper_address__() == addr
    args = _rollout_args(x, np.random.default_rng(6))
    X, U = comp.rollout_feedback(*args)
    cs.fn_arg = cs.fn  # the dispatcher itself: numba looks it up per call
    try:
        X2, U2 = comp.rollout_feedback(*args)
    finally:
        cs.fn_arg = ck.FunctionAddress(cs.fn, ck.STEP_FN)
    np.testing.assert_array_equal(X, X2)
    np.testing.assert_array_equal(U, U2)


def test_nmse_and_validation():
    y = np.array([[0.0], [1.0], [2.0]])
    assert nmse(y, y) == 0.0
    assert nmse(y, np.full_like(y, 1.0)) == pytest.approx(1.0)  # predicting the mean
    with pytest.raises(ValueError, match="rows"):
        StepResidualDynamics(_nominal(), LWPR(10, 2), rows=(9,))
    with pytest.raises(ValueError, match="n_out"):
        StepResidualDynamics(_nominal(), LWPR(10, 3))
    with pytest.raises(ValueError, match="coupled_rows"):
        StepResidualDynamics(_nominal(), LWPR(10, 2), coupled_rows=(0,))


def test_agents_learning_imports_no_robot():
    """No module of agents.learning (incl. the loop and the fused kernels) imports the robot."""
    import ast
    from pathlib import Path

    import agents.learning

    bad = []
    for path in Path(agents.learning.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            bad += [
                (path.name, n)
                for n in names
                if n.startswith(("brachiation_env", "agents.brachiation"))
            ]
    assert not bad, bad


# --- feature inputs: the nominal model's accelerations ----------------------------------------
FEATURES = (2, 3)
FEATURE_INPUTS = (0, 1, 2, 3, 10, 11)  # (q, dq, ã) of z = (x; u; f̃(x, u)[2:4])
FEATURE_NORM = np.concatenate([NORM_IN, [80.0, 200.0]])[list(FEATURE_INPUTS)]


@pytest.mark.parametrize("sub", [1, 2])
def test_mass_error_is_linear_in_the_nominal_acceleration(sub):
    """The premise of the feature inputs: for a mass change of a link the exact residual of the
    accelerations is ``A(q) ã + c(q, q̇)`` with ``c`` quadratic in q̇ (the change of the
    Coriolis and gravity terms), so it depends on the servos and commands only through ã.
    Checked on the continuous models of both subsystems (sub 2 has the changed link as its
    link 2, so its Coriolis terms change too) at 5 configurations q, each with 30 random (q̇,
    servo states, u): the affine least-squares fit in (ã, q̇1², q̇1 q̇2, q̇2²) leaves < 1e-9 of a
    residual of order 1; the affine fit in the raw inputs (q̇, qm) leaves > 1e-3 (measured
    8e-3 – 0.2)."""
    rng = np.random.default_rng(6)
    nom = BrachiatorDynamics(nominal_params().subsystem(sub))
    true = BrachiatorDynamics(true_params().subsystem(sub))
    for _ in range(5):
        x, u = _samples(rng, 30)
        x[:, :2] = x[0, :2]  # one configuration q
        res = true.f(x, u)[:, 2:4] - nom.f(x, u)[:, 2:4]
        assert np.max(np.abs(res)) > 0.1
        dq = x[:, 2:4]
        feats = np.column_stack([nom.f(x, u)[:, 2:4], dq**2, dq[:, 0] * dq[:, 1]])
        for cols, bound, below in ((feats, 1e-9, True), (x[:, 2:6], 1e-3, False)):
            design = np.column_stack([cols, np.ones(len(x))])
            fit = design @ np.linalg.lstsq(design, res, rcond=None)[0]
            err = np.max(np.abs(fit - res))
            assert (err < bound) if below else (err > bound), err


@pytest.fixture(scope="module")
def trained_features():
    return _trained(7, FEATURE_NORM, _kernels.eval_state, inputs=FEATURE_INPUTS, features=FEATURES)


def test_feature_inputs_are_the_nominal_accelerations(trained_features):
    comp, x, u = trained_features
    z = comp.z(x[:10], u[:10])
    np.testing.assert_array_equal(z[:, :4], x[:10, :4])
    np.testing.assert_array_equal(z[:, 4:], comp.nominal.f(x[:10], u[:10])[:, 2:4])


@pytest.mark.parametrize("fused", [True, False])
def test_feature_jacobians_match_finite_differences(trained_features, fused):
    """With feature inputs, A and B (the chain rule through f̃_x, f̃_u) against central
    differences of :meth:`step` (cutoff 0), on the compiled path and the NumPy path."""
    comp, x, u = trained_features
    comp = StepResidualDynamics(
        comp.nominal, comp.residual if fused else NoKernels(comp.residual), cutoff=0.0,
        inputs=FEATURE_INPUTS, features=FEATURES, compiled_step=comp.compiled_step,
    )  # fmt: skip
    xs, us = x[:5], u[:5]
    _, A, B = comp.discrete_jacobians(xs, us, DT, "rk4")
    _, A0, _ = discrete_jacobians(comp.nominal, xs, us, DT, "rk4")
    assert np.max(np.abs(A - A0)) > 1e-4  # the residual's Jacobian is in there
    _assert_step_jacobians(comp, xs, us, A, B)


def test_feature_paths_agree(trained_features):
    """Compiled Jacobians and rollout with feature inputs equal the NumPy path / knot loop; a
    composite without ``f_fn`` falls back to the loop."""
    comp, x, u = trained_features
    slow = StepResidualDynamics(
        comp.nominal, NoKernels(comp.residual), inputs=FEATURE_INPUTS, features=FEATURES
    )
    for got, want in zip(
        comp.discrete_jacobians(x[:200], u[:200], DT, "rk4"),
        slow.discrete_jacobians(x[:200], u[:200], DT, "rk4"),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    no_f = StepResidualDynamics(
        comp.nominal, comp.residual, inputs=FEATURE_INPUTS, features=FEATURES,
        compiled_step=CompiledStep(_kernels.step_into, comp.nominal._packed),
    )  # fmt: skip
    _assert_same_rollout(comp, no_f, _rollout_args(x, np.random.default_rng(8)))


def test_feature_validation():
    with pytest.raises(ValueError, match="features must be rows"):
        StepResidualDynamics(_nominal(), LWPR(6, 2), inputs=FEATURE_INPUTS, features=(8,))
    with pytest.raises(
        ValueError, match=r"inputs must index z = \(x; u; f̃\[features\]\) \(0..11\)"
    ):
        StepResidualDynamics(_nominal(), LWPR(6, 2), inputs=(0, 1, 2, 3, 10, 12), features=(2, 3))
    with pytest.raises(ValueError, match=r"\(0..9\)"):
        StepResidualDynamics(_nominal(), LWPR(6, 2), inputs=FEATURE_INPUTS)


def test_step_is_the_nominal_step_plus_the_residual_map(trained):
    """The composite step against its closed form computed here: ``F̃(x, u) + ŷ(z) Pᵀ`` with
    P built by hand (Δt on the velocity rows 2, 3; Δt²/2 on their angle rows 0, 1) and ŷ the
    LWPR's own prediction at z = (x; u), to 1e-12. A batch with a non-finite state keeps the
    other members' steps and has NaN on that member's residual rows (the solver rejects it;
    nothing raises); a single command pairs with every state of a batch (z built by hand)."""
    comp, x, u = trained
    xs, us = x[:6].copy(), u[:6]
    xs[2, 3] = np.nan
    ok = [0, 1, 3, 4, 5]
    P = np.zeros((8, 2))
    P[2, 0] = P[3, 1] = DT
    P[0, 0] = P[1, 1] = DT**2 / 2
    y = comp.residual.predict(np.column_stack([xs[ok], us[ok]]), comp.cutoff)
    assert np.abs(y).max() > 1.0  # the residual moves the step
    want = comp.nominal.step(xs[ok], us[ok], DT, "rk4") + y @ P.T
    got = comp.step(xs, us, DT, "rk4")
    np.testing.assert_allclose(got[ok], want, rtol=0, atol=1e-12)
    assert np.isnan(got[2, 2:4]).all()
    z = comp.z(x[:6], u[0])
    np.testing.assert_array_equal(z, np.column_stack([x[:6], np.repeat(u[:1], 6, axis=0)]))
    np.testing.assert_allclose(
        comp.step(x[:6], u[0], DT, "rk4"),
        comp.nominal.step(x[:6], np.repeat(u[:1], 6, 0), DT, "rk4")
        + comp.residual.predict(z, comp.cutoff) @ P.T,
        rtol=0, atol=1e-12,
    )  # fmt: skip


def test_nmse_leaves_out_outputs_without_signal():
    """nmse by hand: an all-zero output is left out of the mean (output 0 alone: mse 2/3 over
    variance 2/3 = 1); a constant nonzero output uses its mean square (mse 1 over 4 = 0.25);
    all-zero targets use σ² = 1 (mse 1)."""
    y = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert nmse(y, np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])) == pytest.approx(1.0)
    assert nmse(np.full((2, 1), 2.0), np.ones((2, 1))) == pytest.approx(0.25)
    assert nmse(np.zeros((3, 2)), np.ones((3, 2))) == pytest.approx(1.0)


def test_validation_rejects_the_first_index_past_the_state():
    """rows and coupled_rows index the 8 states: 8 is rejected (ValueError), 7 and -1 (no
    coupling) are accepted; a residual with the wrong number of inputs is rejected as one with
    the wrong number of outputs is."""
    nom = _nominal()
    with pytest.raises(ValueError, match="rows must index the state"):
        StepResidualDynamics(nom, LWPR(10, 1), rows=(8,), coupled_rows=(-1,))
    with pytest.raises(ValueError, match="coupled_rows"):
        StepResidualDynamics(nom, LWPR(10, 2), coupled_rows=(8, 1))
    with pytest.raises(ValueError, match="n_in"):
        StepResidualDynamics(nom, LWPR(9, 2))
    ok = StepResidualDynamics(nom, LWPR(10, 2), rows=(7, 3), coupled_rows=(-1, 7))
    assert ok.rows == (7, 3) and ok.coupled_rows == (-1, 7)


def test_a_lone_input_at_the_first_feature_column_takes_the_feature():
    """inputs whose only feature column is the first one (index n_x + n_u = 10) still take f̃:
    z's last column is the nominal ã1 = f̃(x, u)[2] (reference: the nominal model's f)."""
    x, u = _samples(np.random.default_rng(10), 5)
    nom = _nominal()
    comp = StepResidualDynamics(nom, LWPR(5, 2), inputs=(0, 1, 2, 3, 10), features=(2, 3))
    z = comp.z(x, u)
    np.testing.assert_array_equal(z[:, :4], x[:, :4])
    np.testing.assert_array_equal(z[:, 4], nom.f(x, u)[:, 2])


def test_fused_jacobians_chain_a_feature_through_the_command():
    """The fused Jacobian kernel's chain rule through a feature that depends on the command
    (the brachiator's ã does not: its f̃_u rows 2, 3 are zero). Nominal: the linear oscillator
    ẋ0 = x1, ẋ1 = −2 x0 − 0.5 x1 + 3 u (compiled f̃ written here); the LWPR (inputs x0 and the
    feature f̃_1) learns y = x0 · f̃_1. A and B of the compiled path against central
    differences of :meth:`step` (Euler, Δt 0.05, cutoff 0): 1e-6; the feature's command term
    Δt · ∂ŷ/∂f̃_1 · 3 is > 1e-2 of B (checked against the nominal B)."""
    from numba import njit

    from agents.control.models import LinearDynamics
    from agents.learning import _composite_kernels as ck

    @njit(ck.F_FN.signature)
    def f_fn(x, u, p, fout, fx, fu, jac):  # pragma: no cover - compiled
        fout[0] = x[1]
        fout[1] = -2.0 * x[0] - 0.5 * x[1] + 3.0 * u[0]
        if jac:
            fx[0, 1] = 1.0
            fx[1, 0] = -2.0
            fx[1, 1] = -0.5
            fu[1, 0] = 3.0

    nom = LinearDynamics([[0.0, 1.0], [-2.0, -0.5]], [[0.0], [3.0]])
    gen = np.random.default_rng(11)
    xs, us = gen.uniform(-1, 1, (400, 2)), gen.uniform(-1, 1, (400, 1))
    lw = LWPR(2, 1, init_D=1.0, norm_in=np.array([1.0, 4.0]))
    comp = StepResidualDynamics(
        nom, lw, rows=(1,), coupled_rows=(0,), inputs=(0, 3), features=(1,), cutoff=0.0,
        compiled_step=CompiledStep(None, np.zeros(0), f_fn=f_fn),
    )  # fmt: skip
    z = comp.z(xs, us)
    lw.update(z, z[:, :1] * z[:, 1:])
    dt = 0.05
    _, A, B = comp.discrete_jacobians(xs[:4], us[:4], dt, "euler")
    _, _, B0 = discrete_jacobians(nom, xs[:4], us[:4], dt, "euler")
    assert np.abs(B - B0).max() > 1e-2
    for i in range(4):
        fd_a = central_diff(lambda x, i=i: comp.step(x, us[i], dt, "euler"), xs[i])
        fd_b = central_diff(lambda v, i=i: comp.step(xs[i], v, dt, "euler"), us[i])
        np.testing.assert_allclose(A[i], fd_a, rtol=0, atol=1e-6)
        np.testing.assert_allclose(B[i], fd_b, rtol=0, atol=1e-6)


def test_fused_paths_prune_each_stacked_model_at_its_own_kernel():
    """A ResidualStack of a BiSquare LWPR (first) and a Gaussian one (second), each trained on
    the exact residual of one joint acceleration: the fused Jacobians and rollout equal the
    NumPy path / knot loop (1e-12). Each model's fields must be pruned at its own kernel's
    q limit: with the first model's BiSquare limit (q ≤ 4(1 − √0.001) ≈ 3.9 instead of
    −2 ln 0.001 ≈ 13.8) the Gaussian model lost active fields and ∂x⁺/∂Δt was off by 2.7
    (measured, before the fix)."""
    from agents.learning.stack import ResidualStack

    x, u = _samples(np.random.default_rng(4), 1500)
    nom = _nominal()
    first = LWPR(10, 1, init_D=3.0, w_gen=0.2, norm_in=NORM_IN)
    first.kernel = "BiSquare"
    second = LWPR(10, 1, init_D=3.0, w_gen=0.2, norm_in=NORM_IN)
    stack = ResidualStack([first, second], [range(10), range(10)])
    comp = StepResidualDynamics(
        nom, stack, compiled_step=CompiledStep(_kernels.step_into, nom._packed)
    )
    y = comp.targets(x, u, _true_step(x, u), DT, "rk4")
    first.norm_out, second.norm_out = y[:, :1].std(axis=0), y[:, 1:].std(axis=0)
    stack.update(comp.z(x, u), y)
    slow = StepResidualDynamics(nom, NoKernels(stack))
    for got, want in zip(
        comp.discrete_jacobians(x[:200], u[:200], DT, "rk4"),
        slow.discrete_jacobians(x[:200], u[:200], DT, "rk4"),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    _assert_same_rollout(comp, slow, _rollout_args(x, np.random.default_rng(12)))
