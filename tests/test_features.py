"""The servo loads as residual inputs (agents.brachiation.features, recipe ``servo-loads``).

References: the NumPy MACCEPA formulas of :mod:`brachiation_env.dynamics` (an implementation
apart from the compiled kernels), central differences, and the composite model's NumPy path
and knot-by-knot loop (the fused kernels must give their numbers).
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import NoKernels, central_diff

from agents.brachiation import _kernels as bk
from agents.brachiation.features import N_LOADS, ServoLoads, servo_loads
from agents.brachiation.problem import BrachiatorDynamics
from agents.brachiation.recipe import (
    RECIPES,
    LearningSettings,
    make_composite,
    servo_loads_settings,
)
from brachiation_env import _kernels, dynamics
from brachiation_env.params import nominal_params

DT = 0.01
PHASE = 1  # the first brachiation (subsystem 2)


def _states(rng, n, n_x=16):
    scale = [0.6, 1.0, 2.0, 4.0, 0.8, 0.4, 5.0, 5.0] + [0.6, 0.6] * ((n_x - 8) // 2)
    x = rng.normal(0.0, scale, (n, n_x))
    x[:, 5] = np.abs(x[:, 5])  # pretension servo in its box
    x[:, 8::2] = np.clip(x[:, 8::2], -1.5, 1.5)
    x[:, 9::2] = np.abs(x[:, 9::2])
    u = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(0.0, 1.5, n)])
    return x, u


@pytest.fixture(scope="module")
def comp():
    return make_composite(PHASE, settings=servo_loads_settings())


def test_loads_are_the_maccepa_torque_and_drum_load(comp):
    """Rows n_x, n_x + 1 of the feature model: τ (eq. 5) and r_d F, against brachiation_env's
    NumPy formulas; the first n_x rows are f̃ itself."""
    x, u = _states(np.random.default_rng(0), 40)
    fm = comp.feature_model
    assert isinstance(fm, ServoLoads) and fm.n_f == comp.n_x + N_LOADS == 18
    f = fm.f(x, u)
    np.testing.assert_array_equal(f[:, : comp.n_x], comp.nominal.f(x, u))
    mac = nominal_params().subsystem(2).maccepa
    np.testing.assert_allclose(f[:, 16], dynamics.maccepa_torque(x[:, :8], mac), rtol=1e-13)
    tension = dynamics.spring_tension(x[:, :8], mac)
    np.testing.assert_allclose(f[:, 17], mac.drum_radius * tension, rtol=1e-13)
    assert np.ptp(f[:, 16]) > 1.0 and np.ptp(f[:, 17]) > 0.1  # not constant here
    np.testing.assert_array_equal(servo_loads(x, fm.packed), f[:, 16:])


def test_load_jacobians_match_finite_differences(comp):
    x, u = _states(np.random.default_rng(1), 5)
    fm = comp.feature_model
    _, fx, fu = fm.linearize(x, u)
    assert fx.shape == (5, 18, 16) and fu.shape == (5, 18, 2)
    np.testing.assert_array_equal(fu[:, 16:], 0.0)  # no command enters a load
    for i in range(5):
        fd = central_diff(lambda xi, i=i: fm.f(xi[None], u[i : i + 1])[0, 16:], x[i])
        np.testing.assert_allclose(fx[i, 16:], fd, rtol=1e-6, atol=1e-8)
        assert np.count_nonzero(fx[i, 16:]) == 6  # (q2, qm1, qm2) of each load


@pytest.mark.parametrize("history", [True, False])
def test_compiled_feature_function_equals_the_model(history):
    """The fused kernels' f_fn (eval_state[_hist]_loads) writes the feature model's f and its
    Jacobian rows, bit for bit."""
    s = (
        servo_loads_settings()
        if history
        else servo_loads_settings(LearningSettings(command_history=0))
    )
    c = make_composite(PHASE, settings=s)
    n = c.n_x
    fn = bk.eval_state_hist_loads if history else bk.eval_state_loads
    assert c.compiled_step.f_fn is fn
    x, u = _states(np.random.default_rng(2), 6, n)
    f, fx, fu = c.feature_model.linearize(x, u)
    for i in range(6):
        fout, jx, ju = np.empty(n + 2), np.zeros((n + 2, n)), np.zeros((n + 2, 2))
        fn(x[i], u[i], c.compiled_step.params, fout, jx, ju, True)
        np.testing.assert_array_equal(fout, f[i])
        np.testing.assert_array_equal(jx, fx[i])
        np.testing.assert_array_equal(ju, fu[i])


def _trained(comp, seed=3, n=1500):
    """``comp`` after one LWPR pass over the exact step residual of a load-dependent servo."""
    from brachiation_env.plant import Plant

    x, u = _states(np.random.default_rng(seed), n)
    packed = Plant.from_spec({"servo.load_sensitivity": [2.0, 8.0]}).params.subsystem(2).packed
    xn = np.empty((n, 8))
    _kernels.step_batch(np.ascontiguousarray(x[:, :8]), u, packed, DT, 2, True, xn)
    xn_full = np.hstack([xn, x[:, 10:], u])
    y = comp.targets(x, u, xn_full, DT, "rk4")
    for m, sl in zip(comp.residual.models, comp.residual.outputs, strict=True):
        m.norm_out = np.maximum(y[:, sl].std(axis=0), 1e-6)
    comp.residual.update(comp.z(x, u), y)
    return x, u


def test_fused_paths_equal_the_python_paths_with_loads():
    """With the loads among the servo model's inputs: the fused Jacobians equal the NumPy chain
    rule through the feature model, the fused rollout the knot-by-knot loop, and A, B the
    central differences of the step."""
    from agents.learning.composite import StepResidualDynamics

    comp = make_composite(PHASE, settings=servo_loads_settings())
    x, u = _trained(comp)
    assert comp.residual.models[1].num_rfs.min() > 1  # the servo model learned something
    slow = StepResidualDynamics(
        comp.nominal, NoKernels(comp.residual), rows=comp.rows, coupled_rows=comp.coupled_rows,
        inputs=comp.inputs, cutoff=comp.cutoff, features=comp.features,
        feature_model=comp.feature_model,
    )  # fmt: skip
    for got, want in zip(
        comp.discrete_jacobians(x[:100], u[:100], DT, "rk4"),
        slow.discrete_jacobians(x[:100], u[:100], DT, "rk4"),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    rng = np.random.default_rng(4)
    n, na = 30, 2
    args = (
        np.repeat(x[:1], na, 0), rng.uniform(-1, 1, (n, na, 2)), rng.normal(0, 0.1, (n + 1, 16)),
        rng.normal(0, 0.2, (n, 2, 16)), np.array([-np.pi / 2, 0]), np.array([np.pi / 2, np.pi / 2]),
        DT, "rk4",
    )  # fmt: skip
    X, U = comp.rollout_feedback(*args)
    X2, U2 = slow.rollout_feedback(*args)
    np.testing.assert_allclose(X, X2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(U, U2, rtol=0, atol=1e-12)
    smooth = StepResidualDynamics(
        comp.nominal, comp.residual, rows=comp.rows, coupled_rows=comp.coupled_rows,
        inputs=comp.inputs, cutoff=0.0, features=comp.features, feature_model=comp.feature_model,
        compiled_step=comp.compiled_step,
    )  # fmt: skip
    _, A, B = smooth.discrete_jacobians(x[:3], u[:3], DT, "rk4")
    for i in range(3):
        fd_a = central_diff(lambda xi, i=i: smooth.step(xi, u[i], DT, "rk4"), x[i])
        fd_b = central_diff(lambda ui, i=i: smooth.step(x[i], ui, DT, "rk4"), u[i])
        np.testing.assert_allclose(A[i], fd_a, rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(B[i], fd_b, rtol=1e-5, atol=1e-7)


def test_the_shipped_recipe_has_no_loads_and_the_candidate_is_named():
    c = make_composite(PHASE)
    assert c.feature_model is c.nominal and c.n_f == c.n_x and c.features == (2, 3)
    s = RECIPES["servo-loads"]()
    assert s.servo_loads and s.servo_init_D == (1.0,) * 7 and not LearningSettings().servo_loads
    with pytest.raises(ValueError, match="servo_load_D"):
        LearningSettings(servo_load_D=0.0)
    with pytest.raises(ValueError, match="servo_loads needs a servo model"):
        LearningSettings(servo_loads=True, servo_rows=(), rows=(2, 3), coupled_rows=(0, 1))


def test_the_ridge_candidate_sets_the_servo_models_prior_only():
    """``servo-loads-ridge``: servo-loads with init_S2 = 1 on the servo model, the joint model
    and the shipped recipe at LWPR's default 1e-10 (docs/plant.md, "A ridge prior")."""
    s = RECIPES["servo-loads-ridge"]()
    assert s.servo_loads and s.servo_init_S2 == 1.0
    joint, servo = make_composite(PHASE, settings=s).residual.models
    assert (joint.init_S2, servo.init_S2) == (1e-10, 1.0)
    assert [m.init_S2 for m in make_composite(PHASE).residual.models] == [1e-10, 1e-10]
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="servo_init_S2 must be a finite float >= 0"):
            LearningSettings(servo_init_S2=bad)


def test_feature_model_validation(comp):
    from agents.learning.composite import StepResidualDynamics
    from agents.learning.lwpr import LWPR

    class Short:
        n_f = 4

    nom = comp.nominal
    with pytest.raises(ValueError, match="feature_model.n_f must be >= n_x = 16, got 4"):
        StepResidualDynamics(nom, LWPR(18, 2), feature_model=Short())
    with pytest.raises(
        ValueError, match=r"features must be rows of the feature model's f \(0..17\)"
    ):
        StepResidualDynamics(
            nom, LWPR(19, 2), features=(18,), inputs=tuple(range(19)),
            feature_model=comp.feature_model,
        )  # fmt: skip


# --------------------------------------------------------------------------- servo loads


def test_servo_loads_linearize_accepts_a_single_state():
    """One state ``(n_x,)``: the same numbers as row 0 of the batch, the load rows against
    central differences."""
    nominal = BrachiatorDynamics(nominal_params().subsystem(2))
    fm = ServoLoads(nominal, nominal_params().subsystem(2).packed)
    rng = np.random.default_rng(40)
    x = rng.normal(size=8) * 0.4
    x[5] = abs(x[5])
    u = np.array([0.2, 0.6])
    f, fx, fu = fm.linearize(x, u)
    fb, fxb, fub = fm.linearize(x[None], u[None])
    np.testing.assert_array_equal(f, fb)
    np.testing.assert_array_equal(fx, fxb)
    np.testing.assert_array_equal(fu, fub)
    fd = central_diff(lambda xi: fm.f(xi[None], u[None])[0, 8:], x)
    np.testing.assert_allclose(fx[0, 8:], fd, rtol=1e-6, atol=1e-8)


# --- the loads' columns and metric in the servo model (recipe servo-loads)


def test_servo_model_reads_tau_then_drum_load_with_their_scales_and_metric():
    """The servo model's last two inputs are (τ, r_d F) in that order, against brachiation_env's
    NumPy formulas, scaled by NORM_LOADS (τ's 2 N m, r_d F's 0.4 N m) with the metric of
    ``servo_load_D`` (a value other than the default reaches the model)."""
    from agents.brachiation.recipe import NORM_LOADS

    s = servo_loads_settings(LearningSettings(servo_load_D=37.0))
    c = make_composite(PHASE, settings=s)
    x, u = _states(np.random.default_rng(5), 30)
    Z = c.z(x, u)[:, c.residual.inputs[1]]
    mac = nominal_params().subsystem(2).maccepa
    np.testing.assert_allclose(Z[:, -2], dynamics.maccepa_torque(x[:, :8], mac), rtol=1e-13)
    np.testing.assert_allclose(
        Z[:, -1], mac.drum_radius * dynamics.spring_tension(x[:, :8], mac), rtol=1e-13
    )
    servo = c.residual.models[1]
    np.testing.assert_array_equal(servo.norm_in[-2:], NORM_LOADS)
    np.testing.assert_array_equal(np.diag(servo.init_D)[-2:], [37.0, 37.0])
    assert NORM_LOADS[0] != NORM_LOADS[1]  # a swap of the two would show


# --- the compiled f of the shipped recipe (no loads)


@pytest.mark.parametrize("history", [4, 0])
def test_compiled_feature_function_without_loads_writes_the_whole_model(history):
    """Without the loads the fused kernels' f_fn (eval_state_hist with the kept commands,
    eval_state without) writes every row of the nominal model's f and its Jacobians, bit for
    bit (f's buffer starts as NaN, so a row left unwritten shows; the Jacobians' start at zero,
    as the kernels' contract: they write the non-zero entries)."""
    c = make_composite(PHASE, settings=LearningSettings(command_history=history))
    assert c.compiled_step.f_fn is (_kernels.eval_state_hist if history else _kernels.eval_state)
    n = c.n_x
    x, u = _states(np.random.default_rng(6), 4, n)
    f, fx, fu = c.nominal.linearize(x, u)
    for i in range(4):
        fout, jx, ju = np.full(n, np.nan), np.zeros((n, n)), np.zeros((n, 2))
        c.compiled_step.f_fn(x[i], u[i], c.compiled_step.params, fout, jx, ju, True)
        np.testing.assert_array_equal(fout, f[i])
        np.testing.assert_array_equal(jx, fx[i])
        np.testing.assert_array_equal(ju, fu[i])
