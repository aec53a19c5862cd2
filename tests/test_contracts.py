"""Contract tests: every implementation of the solver's Protocols (agents.control.types).

One parametrised suite per Protocol, run over every implementation in the packages:

* :class:`~agents.control.types.Dynamics`: shapes, a batch of N equals N batches of one,
  ``linearize == (f, f_x, f_u)``, Jacobians vs central differences of ``f``, and the optional
  solver hooks: ``step`` equals :func:`agents.control.discretisation.discrete_step` (when the
  Jacobians come from ``f``), a ``discrete_jacobians`` hook matches central differences of
  ``step``, ``rollout_feedback`` equals the feedback law + ``step`` knot by knot;
* :class:`~agents.control.types.RunningCost`, :class:`~agents.control.types.PointCost`,
  :class:`~agents.control.types.Transition`: shapes, single vs batch, terms summing to the
  value, derivatives vs central differences.

Tolerances (central differences with step h = 1e-6, :func:`helpers.central_diff`): truncation
``O(h²)`` ≈ 1e-12 relative, round-off ≈ 1e-16·|f|/h ≈ 1e-10·|f|; with |f| up to ~1e3 on the
brachiator (servo rows) that is ~1e-7, so Jacobians are compared with ``atol = 1e-6 · max(1,
max |FD|)``. :func:`test_every_dynamics_implementation_is_covered` keeps the case list honest.
"""

from __future__ import annotations

import ast
import pathlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from helpers import central_diff, random_commands, random_states, swing_residual_lwpr, swing_samples

from agents.brachiation.learning import COMMAND_HISTORY
from agents.brachiation.problem import (
    BrachiationRunningCost,
    BrachiatorDynamics,
    GraspTransition,
    GripperTargetCost,
)
from agents.brachiation.recipe import servo_loads_settings
from agents.control import _kernels as control_kernels
from agents.control.costs import (
    QuadraticPointCost,
    QuadraticRunningCost,
    SumPointCost,
    SumRunningCost,
)
from agents.control.discretisation import INTEGRATORS, discrete_jacobians, discrete_step
from agents.control.history import CommandHistory
from agents.control.models import FiniteDiffDynamics, LinearDynamics
from agents.control.ocp import IdentityTransition, LinearTransition
from agents.control.types import Dynamics, PointCost, RunningCost, Transition
from agents.learning.composite import CompiledStep, ResidualDynamics, StepResidualDynamics
from agents.learning.lwpr import LWPR
from brachiation_env import _kernels as env_kernels
from brachiation_env.costs import CostWeights
from brachiation_env.hybrid import target_posture
from brachiation_env.params import nominal_params, true_params

ROOT = pathlib.Path(__file__).resolve().parents[1]
N = 6  # batch size of every check


# --- Dynamics --------------------------------------------------------------------------------


def _pendulum_f(x, u):
    """θ̈ = −9.81 sin θ − 0.1 θ̇ + u cos θ (control-affine with a state-dependent gain)."""
    return np.stack(
        [x[:, 1], -9.81 * np.sin(x[:, 0]) - 0.1 * x[:, 1] + u[:, 0] * np.cos(x[:, 0])], axis=1
    )


def _gaussian(n_x, n_u):
    def sample(rng):
        return rng.normal(size=(N, n_x)), rng.normal(size=(N, n_u))

    return sample


def _brachiator(rng):
    return random_states(rng, N), random_commands(rng, N)


def _swing(rng):
    return swing_samples(rng, N)


def _with_history(sample, n_hist):
    """States of ``sample`` with ``n_hist`` kept commands appended (CommandHistory's layout)."""

    def out(rng):
        x, u = sample(rng)
        return np.hstack([x, np.hstack([random_commands(rng, N) for _ in range(n_hist)])]), u

    return out


def _recipe_composite(settings=None):
    """The learning recipe's model: history of commands, joint + servo LWPR stack, trained."""
    from agents.brachiation.learning import make_composite

    comp = make_composite(1, settings=settings)
    gen = np.random.default_rng(4)
    x, u = _with_history(_swing, comp.n_x // 2 - 4)(gen)
    y = np.column_stack([np.sin(x[:, 0]), x[:, 2] * x[:, 1], 0.3 * x[:, 4] - u[:, 0], x[:, 6]])
    comp.residual.norm_out = y.std(axis=0)
    comp.residual.update(comp.z(x, u), y)
    comp.cutoff = 0.0
    return comp


@dataclass(frozen=True)
class Case:
    """A Dynamics instance and a sampler of (x, u) batches inside its domain."""

    make: Callable[[], object]
    sample: Callable[[np.random.Generator], tuple[np.ndarray, np.ndarray]]


def _linear():
    gen = np.random.default_rng(11)
    return LinearDynamics(gen.normal(size=(3, 3)), gen.normal(size=(3, 2)), c=[0.1, 0.0, -0.2])


def _step_residual(residual):
    sub = nominal_params().subsystem(2)
    return StepResidualDynamics(
        BrachiatorDynamics(sub),
        residual,
        cutoff=0.0,
        compiled_step=CompiledStep(env_kernels.step_into, sub.packed),
    )


#: Every Dynamics implementation of the packages (the residual models on subsystem 2, the
#: subsystem of the first brachiation; cutoff 0 so no LWPR activation crosses the cutoff
#: under a central-difference perturbation).
DYNAMICS = {
    "linear": Case(_linear, _gaussian(3, 2)),
    "finite-diff-pendulum": Case(lambda: FiniteDiffDynamics(_pendulum_f, 2, 1), _gaussian(2, 1)),
    "brachiator-nominal-sub1": Case(
        lambda: BrachiatorDynamics(nominal_params().subsystem(1)), _brachiator
    ),
    "brachiator-nominal-sub2": Case(
        lambda: BrachiatorDynamics(nominal_params().subsystem(2)), _brachiator
    ),
    "brachiator-true-sub1": Case(
        lambda: BrachiatorDynamics(true_params().subsystem(1)), _brachiator
    ),
    "brachiator-true-sub2": Case(
        lambda: BrachiatorDynamics(true_params().subsystem(2)), _brachiator
    ),
    "residual-untrained": Case(
        lambda: ResidualDynamics(BrachiatorDynamics(nominal_params().subsystem(2)), LWPR(10, 2)),
        _swing,
    ),
    "residual-trained": Case(
        lambda: ResidualDynamics(
            BrachiatorDynamics(nominal_params().subsystem(2)), swing_residual_lwpr(), cutoff=0.0
        ),
        _swing,
    ),
    "step-residual-untrained": Case(lambda: _step_residual(LWPR(10, 2)), _swing),
    "step-residual-trained": Case(lambda: _step_residual(swing_residual_lwpr()), _swing),
    "command-history-2": Case(
        lambda: CommandHistory(BrachiatorDynamics(nominal_params().subsystem(1)), 2, 0),
        _with_history(_brachiator, 2),
    ),
    "command-history-delay-2": Case(
        lambda: CommandHistory(BrachiatorDynamics(nominal_params().subsystem(1)), 3, 2),
        _with_history(_brachiator, 3),
    ),
    "recipe-composite-stack": Case(_recipe_composite, _with_history(_swing, COMMAND_HISTORY)),
    "recipe-composite-servo-loads": Case(
        lambda: _recipe_composite(servo_loads_settings()), _with_history(_swing, COMMAND_HISTORY)
    ),
}
DYN_IDS = list(DYNAMICS)

#: Classes the cases above instantiate (checked against the source tree).
COVERED_DYNAMICS = {
    "CommandHistory",
    "LinearDynamics",
    "FiniteDiffDynamics",
    "BrachiatorDynamics",
    "ResidualDynamics",
    "StepResidualDynamics",
}


@pytest.fixture(params=DYN_IDS, ids=DYN_IDS)
def dyn_case(request, rng):
    case = DYNAMICS[request.param]
    dyn = case.make()
    x, u = case.sample(rng)
    return dyn, x, u


def _jac_atol(fd: np.ndarray) -> float:
    return 1e-6 * max(1.0, float(np.abs(fd).max()))


def test_dynamics_shapes_and_protocol(dyn_case):
    dyn, x, u = dyn_case
    assert isinstance(dyn, Dynamics)
    nx, nu = dyn.n_x, dyn.n_u
    assert isinstance(nx, int) and isinstance(nu, int)
    assert x.shape == (N, nx) and u.shape == (N, nu)
    f, fx, fu = dyn.linearize(x, u)
    assert f.shape == (N, nx) and fx.shape == (N, nx, nx) and fu.shape == (N, nx, nu)
    assert dyn.f(x, u).shape == (N, nx)
    assert dyn.f_x(x, u).shape == (N, nx, nx) and dyn.f_u(x, u).shape == (N, nx, nu)
    assert all(np.isfinite(a).all() for a in (f, fx, fu))


def test_dynamics_batch_equals_single_rows(dyn_case):
    """A batch of N gives the rows of N batches of one (1e-13 relative: BLAS may block a
    matrix product differently for N = 1)."""
    dyn, x, u = dyn_case
    batch = dyn.linearize(x, u)
    for i in range(N):
        one = dyn.linearize(x[i : i + 1], u[i : i + 1])
        for b, o in zip(batch, one, strict=True):
            np.testing.assert_allclose(o[0], b[i], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(
            dyn.f(x[i : i + 1], u[i : i + 1])[0], batch[0][i], rtol=1e-13, atol=1e-13
        )


def test_dynamics_linearize_equals_f_fx_fu(dyn_case):
    """``linearize`` is the three separate calls in one (compiled paths may round differently:
    1e-12 relative)."""
    dyn, x, u = dyn_case
    f, fx, fu = dyn.linearize(x, u)
    np.testing.assert_allclose(f, dyn.f(x, u), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fx, dyn.f_x(x, u), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fu, dyn.f_u(x, u), rtol=1e-12, atol=1e-12)


def test_dynamics_jacobians_match_central_differences(dyn_case):
    """``f_x``, ``f_u`` vs central differences of ``f`` (h = 1e-6; tolerance in the module
    docstring)."""
    dyn, x, u = dyn_case
    _, fx, fu = dyn.linearize(x, u)
    for i in range(N):
        xi, ui = x[i : i + 1], u[i : i + 1]
        nx = central_diff(lambda z, ui=ui: dyn.f(z[None], ui)[0], x[i])
        nu = central_diff(lambda v, xi=xi: dyn.f(xi, v[None])[0], u[i])
        np.testing.assert_allclose(fx[i], nx, rtol=0, atol=_jac_atol(nx))
        np.testing.assert_allclose(fu[i], nu, rtol=0, atol=_jac_atol(nu))


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_dynamics_step_hooks(dyn_case, integrator):
    """The solver's optional hooks agree with the model they stand for.

    * ``step`` without a ``discrete_jacobians`` hook: the solver differentiates ``f``, so
      ``step`` must be :func:`discrete_step` of ``f`` (1e-12 relative);
    * ``discrete_jacobians`` hook: ``(∂x⁺/∂Δt, A, B)`` match central differences of ``step``
      in Δt, x and u (h = 1e-6, tolerance as for f);
    * no hook: nothing to check (the solver uses ``f`` and ``linearize``).
    """
    dyn, x, u = dyn_case
    dt = 0.01
    step = getattr(dyn, "step", None)
    hook = getattr(dyn, "discrete_jacobians", None)
    if step is None and hook is None:
        pytest.skip("no step hook: the solver discretises f itself")
    if hook is None:
        want = discrete_step(dyn, x, u, dt, integrator)
        np.testing.assert_allclose(
            step(x, u, dt, integrator), want, rtol=1e-12, atol=1e-12 * np.abs(want).max()
        )
        return
    d_dt, A, B = hook(x, u, dt, integrator)
    for i in range(N):
        xi, ui = x[i : i + 1], u[i : i + 1]
        na = central_diff(lambda z, ui=ui: step(z[None], ui, dt, integrator)[0], x[i])
        nb = central_diff(lambda v, xi=xi: step(xi, v[None], dt, integrator)[0], u[i])
        nt = central_diff(lambda t, xi=xi, ui=ui: step(xi, ui, t[0], integrator)[0], [dt])[..., 0]
        np.testing.assert_allclose(A[i], na, rtol=0, atol=_jac_atol(na))
        np.testing.assert_allclose(B[i], nb, rtol=0, atol=_jac_atol(nb))
        np.testing.assert_allclose(d_dt[i], nt, rtol=0, atol=_jac_atol(nt))


@pytest.mark.parametrize("integrator", INTEGRATORS)
@pytest.mark.parametrize("model", ["nominal", "true"])
@pytest.mark.parametrize("subsystem", [1, 2])
def test_brachiator_discrete_hooks_equal_the_generic_discretisation(
    model, subsystem, integrator, rng
):
    """The brachiator's compiled ``step`` and ``discrete_jacobians`` are the generic RK4/Euler of
    its ``f`` and ``linearize`` (:mod:`agents.control.discretisation`): step to 1e-12 relative,
    the Jacobians bit for bit (the same stage evaluations and the same chain-rule kernel)."""
    params = nominal_params() if model == "nominal" else true_params()
    dyn = BrachiatorDynamics(params.subsystem(subsystem))

    class Continuous:  # the same model without its hooks
        n_x, n_u = dyn.n_x, dyn.n_u
        f, f_x, f_u, linearize = dyn.f, dyn.f_x, dyn.f_u, dyn.linearize

    x, u = random_states(rng, 40), random_commands(rng, 40)
    want = discrete_step(Continuous(), x, u, 0.01, integrator)
    np.testing.assert_allclose(
        dyn.step(x, u, 0.01, integrator), want, rtol=1e-12, atol=1e-12 * np.abs(want).max()
    )
    ref = discrete_jacobians(Continuous(), x, u, 0.01, integrator)
    for got, exp in zip(dyn.discrete_jacobians(x, u, 0.01, integrator), ref, strict=True):
        np.testing.assert_array_equal(got, exp)


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_dynamics_rollout_feedback_hook(dyn_case, integrator):
    """``rollout_feedback`` (a whole closed-loop phase in one call) equals the feedback law
    ``clip(uff + L (x − x̄))`` followed by ``step`` knot by knot (1e-12 relative)."""
    dyn, x, u = dyn_case
    hook = getattr(dyn, "rollout_feedback", None)
    if hook is None:
        pytest.skip("no rollout_feedback hook")
    gen = np.random.default_rng(5)
    n_knots, na, dt = 12, 3, 0.01
    lo, hi = np.array([-np.pi / 2, 0.0]), np.array([np.pi / 2, np.pi / 2])
    xbar = np.repeat(x[:1], n_knots + 1, axis=0) + gen.normal(0, 0.01, (n_knots + 1, dyn.n_x))
    uff = np.repeat(u[None, :na], n_knots, axis=0) + gen.normal(0, 0.2, (n_knots, na, dyn.n_u))
    gains = gen.normal(0, 0.5, (n_knots, dyn.n_u, dyn.n_x))
    X, U = hook(x[:na], uff, xbar, gains, lo, hi, dt, integrator)
    xk = x[:na].copy()
    for k in range(n_knots):
        uk = np.empty((na, dyn.n_u))
        for a in range(na):
            control_kernels.feedback_law(uff[k, a], gains[k], xk[a], xbar[k], lo, hi, uk[a])
        np.testing.assert_allclose(U[k], uk, rtol=1e-12, atol=1e-12)
        xk = dyn.step(xk, uk, dt, integrator)
        np.testing.assert_allclose(X[k + 1], xk, rtol=1e-12, atol=1e-12 * np.abs(xk).max())


def _classes_with_methods(methods: set[str]) -> set[str]:
    found = set()
    for top in ("agents", "brachiation_env"):
        for path in (ROOT / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ClassDef):
                    defined = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
                    if methods <= defined and "Protocol" not in {
                        ast.unparse(b) for b in node.bases
                    }:
                        found.add(node.name)
    return found


#: Feature models (``ResidualDynamics(feature_model=...)``): ``f`` and ``linearize`` of f̃ and
#: further rows, not a Dynamics (their f has n_f > n_x entries); tests/test_features.py.
FEATURE_MODELS = {"ServoLoads"}


def test_every_dynamics_implementation_is_covered():
    """Every class in agents/ and brachiation_env/ defining ``f`` and ``linearize`` has a case."""
    assert _classes_with_methods({"f", "linearize"}) == COVERED_DYNAMICS | FEATURE_MODELS


# --- costs and transitions -------------------------------------------------------------------


def _quadratic_running():
    gen = np.random.default_rng(12)
    Q, R = gen.normal(size=(3, 3)), gen.normal(size=(2, 2))
    return QuadraticRunningCost(
        Q @ Q.T, R @ R.T + np.eye(2), gen.normal(size=3), gen.normal(size=2), name="q"
    )


RUNNING = {
    "quadratic": (_quadratic_running, _gaussian(3, 2), True),
    "sum": (
        lambda: SumRunningCost(
            {"a": (_quadratic_running(), 0.5), "b": (QuadraticRunningCost(np.eye(3), np.eye(2)), 2)}
        ),
        _gaussian(3, 2),
        True,
    ),
    "brachiation-exact": (
        lambda: BrachiationRunningCost(CostWeights(), true_params().maccepa, gauss_newton=False),
        _brachiator,
        True,
    ),
    "brachiation-gauss-newton": (
        lambda: BrachiationRunningCost(CostWeights(), true_params().maccepa),
        _brachiator,
        False,  # h_xx drops the F·F_xx term (PSD instead of exact)
    ),
}

POINT = {
    "quadratic": (lambda: QuadraticPointCost(np.diag([1.0, 2.0, 3.0]), [1.0, 0.0, -1.0]), 3, True),
    "sum": (
        lambda: SumPointCost(
            {
                "pos": (QuadraticPointCost(np.diag([1.0, 2.0, 3.0]), [1.0, 0.0, -1.0]), 10.0),
                "vel": (QuadraticPointCost(np.eye(3)), 1.0),
            }
        ),
        3,
        True,
    ),
    "gripper-target": (
        lambda: GripperTargetCost(
            0.42, CostWeights().terminal, nominal_params().subsystem(2).robot
        ),
        8,
        False,  # Gauss-Newton Hessian 2 Yᵀ Q Y
    ),
}

TRANSITIONS = {
    "linear": (
        lambda: LinearTransition(np.random.default_rng(13).normal(size=(3, 3)), [1.0, 2.0, 3.0]),
        3,
    ),
    "identity": (lambda: IdentityTransition(3), 3),
    "grasp": (lambda: GraspTransition(), 8),
    "grasp-reseat": (lambda: GraspTransition(target_posture(0.40, true_params().robot)), 8),
}


@pytest.mark.parametrize("name", list(RUNNING), ids=list(RUNNING))
def test_running_cost_contract(name, rng):
    """h ``(N,)``, terms sum to h, batch rows = batches of one, h_x/h_u vs central differences
    of h (tolerance 1e-6·max(1, |FD|)), h_xx vs central differences of h_x when the Hessian is
    exact, else symmetric PSD (Gauss-Newton)."""
    make, sample, exact_hessian = RUNNING[name]
    c = make()
    assert isinstance(c, RunningCost)
    x, u = sample(rng)
    h = c.h(x, u)
    assert h.shape == (N,)
    np.testing.assert_allclose(sum(c.h_terms(x, u).values()), h, rtol=1e-12)
    d = c.h_derivatives(x, u)
    nx, nu = x.shape[1], u.shape[1]
    assert d.h_x.shape == (N, nx) and d.h_u.shape == (N, nu)
    assert d.h_xx.shape == (N, nx, nx) and d.h_ux.shape == (N, nu, nx)
    assert d.h_uu.shape == (N, nu, nu)
    for i in range(N):
        xi, ui = x[i : i + 1], u[i : i + 1]
        assert c.h(xi, ui)[0] == pytest.approx(h[i], rel=1e-13)
        gx = central_diff(lambda z, ui=ui: c.h(z[None], ui)[0], x[i])
        gu = central_diff(lambda v, xi=xi: c.h(xi, v[None])[0], u[i])
        np.testing.assert_allclose(d.h_x[i], gx, rtol=0, atol=_jac_atol(gx))
        np.testing.assert_allclose(d.h_u[i], gu, rtol=0, atol=_jac_atol(gu))
        huu = central_diff(lambda v, xi=xi: c.h_derivatives(xi, v[None]).h_u[0], u[i])
        hux = central_diff(lambda z, ui=ui: c.h_derivatives(z[None], ui).h_u[0], x[i])
        np.testing.assert_allclose(d.h_uu[i], huu, rtol=0, atol=_jac_atol(huu))
        np.testing.assert_allclose(d.h_ux[i], hux, rtol=0, atol=_jac_atol(hux))
        if exact_hessian:
            hxx = central_diff(lambda z, ui=ui: c.h_derivatives(z[None], ui).h_x[0], x[i])
            np.testing.assert_allclose(d.h_xx[i], hxx, rtol=0, atol=_jac_atol(hxx))
        else:
            np.testing.assert_allclose(d.h_xx[i], d.h_xx[i].T, rtol=0, atol=1e-12)
            assert np.linalg.eigvalsh(d.h_xx[i]).min() > -1e-9 * max(1.0, np.abs(d.h_xx[i]).max())


@pytest.mark.parametrize("name", list(POINT), ids=list(POINT))
def test_point_cost_contract(name, rng):
    """phi: float for one state, ``(N,)`` for a batch (rows equal); terms sum to phi; phi_x vs
    central differences; phi_xx vs central differences of phi_x when exact, else PSD."""
    make, n_x, exact_hessian = POINT[name]
    c = make()
    assert isinstance(c, PointCost)
    X = random_states(rng, N) if n_x == 8 else rng.normal(size=(N, n_x))
    batch = c.phi(X)
    assert np.shape(batch) == (N,)
    gx, hxx = c.phi_x(X), c.phi_xx(X)
    assert gx.shape == (N, n_x) and hxx.shape == (N, n_x, n_x)
    for i in range(N):
        one = c.phi(X[i])
        assert isinstance(one, float)
        assert one == pytest.approx(batch[i], rel=1e-13)
        assert sum(c.phi_terms(X[i]).values()) == pytest.approx(one, rel=1e-12)
        np.testing.assert_allclose(c.phi_x(X[i]), gx[i], rtol=1e-13)
        np.testing.assert_allclose(c.phi_xx(X[i]), hxx[i], rtol=1e-13)
        hook = getattr(c, "phi_derivatives", None)  # optional (types.py): both in one call
        if hook is not None:
            hx, hh = hook(X[i])
            np.testing.assert_array_equal(hx, c.phi_x(X[i]))
            np.testing.assert_array_equal(hh, c.phi_xx(X[i]))
        fd = central_diff(c.phi, X[i])
        np.testing.assert_allclose(gx[i], fd, rtol=0, atol=_jac_atol(fd))
        if exact_hessian:
            fd2 = central_diff(c.phi_x, X[i])
            np.testing.assert_allclose(hxx[i], fd2, rtol=0, atol=_jac_atol(fd2))
        else:
            assert np.linalg.eigvalsh(hxx[i]).min() > -1e-9 * max(1.0, np.abs(hxx[i]).max())


@pytest.mark.parametrize("name", list(TRANSITIONS), ids=list(TRANSITIONS))
def test_transition_contract(name, rng):
    """Δ single = batch rows (1e-13); Γ ``(n_x, n_x)`` / ``(N, n_x, n_x)`` equals central differences
    of Δ (Δ is affine: the difference quotient is exact up to round-off, 1e-8)."""
    make, n_x = TRANSITIONS[name]
    t = make()
    assert isinstance(t, Transition)
    X = random_states(rng, N) if n_x == 8 else rng.normal(size=(N, n_x))
    D, G = t.Delta(X), t.Gamma(X)
    assert D.shape == (N, n_x) and G.shape == (N, n_x, n_x)
    for i in range(N):
        np.testing.assert_allclose(t.Delta(X[i]), D[i], rtol=1e-13, atol=1e-13)  # BLAS blocking
        np.testing.assert_array_equal(t.Gamma(X[i]), G[i])
        np.testing.assert_allclose(G[i], central_diff(t.Delta, X[i]), rtol=0, atol=1e-8)


# --- the shared argument check -----------------------------------------------------------------
@pytest.mark.parametrize("bad", [0, -1, 1.5, 2.0, True, "3", None, np.int64(0)])
def test_positive_int_rejects_naming_the_value(bad):
    from agents.control.checks import positive_int

    with pytest.raises(ValueError, match=r"^keep must be an int >= 1, got "):
        positive_int("keep", bad)


def test_positive_int_accepts():
    from agents.control.checks import positive_int

    assert positive_int("keep", np.int64(3)) == 3 and type(positive_int("keep", 3)) is int
    assert positive_int("keep", None, optional=True) is None
    with pytest.raises(ValueError, match=r"must be None or an int >= 1, got 0"):
        positive_int("keep", 0, optional=True)
