"""Hybrid (multi-phase) iLQR with box-limited controls (paper §2.4, Algorithm 1 step 5).

Solves the problem of :class:`agents.control.ocp.HybridProblem`,

    J = φ(x_f) + Σ_j ψ_j(x(T_j⁻)) + Σ_k h(x_k, u_k) Δt_j          (eqs. 9, 16)

by iterating the steps below, each a module-level function that can be tested on its own:

* :func:`rollout` — nonlinear hybrid rollout (each phase's integrator: RK4 by default,
  explicit Euler as eq. 12; Δ at the switches) with the feedback law
  ``u = clip(ū + α l + L (x − x̄))``; several α at once as a batch.
* :func:`linearize` — the discrete step's Jacobians ``A``, ``B`` (Euler: ``A = I + Δt f_x``,
  ``B = Δt f_u``, eq. 12; RK4: the chain rule through its stages,
  :mod:`agents.control.discretisation`), ``Γ`` at the switches (eq. 13), cost derivatives
  times Δt (eq. 16); one batched call per phase.
* :func:`backward_pass` — Riccati recursion for ``v = ½ δxᵀ S δx + δxᵀ s`` (eq. 17) with the
  switch update ``S⁻ = ΓᵀS⁺Γ + ψ_xx``, ``s⁻ = Γᵀs⁺ + ψ_x`` (from eqs. 11, 16, 17); the control
  step ``δu = l + L δx`` (eq. 18) from a box-constrained QP per knot (projected Newton,
  Tassa, Mansard & Todorov, ICRA 2014), feedback only on the free dimensions;
  Levenberg–Marquardt regularisation. A numba kernel.
* :func:`line_search` — the candidate step sizes α in small batched rollouts, starting near
  the last accepted one; the largest α of a batch whose actual/expected improvement ratio
  exceeds ``z_min`` is accepted (Tassa's iLQG rule).
* :func:`converged` — the stopping rule (the expected decrease of the full step, the
  projected gradient, the regulariser at its floor).

:func:`solve` composes them with Tassa's regularisation schedule and returns an
:class:`ILQRResult`. Internally controls and gains are stacked over all phases,
``(M, ·)`` with ``M = Σ_j N_j``; the result splits them per phase.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from . import _kernels as _k
from .boxqp import BoxQPSettings
from .discretisation import discrete_jacobians, step_rate
from .ocp import HybridProblem
from .types import Array, PointCost

__all__ = [
    "MESSAGES",
    "ILQRSettings",
    "ILQRConvergenceWarning",
    "IterationRecord",
    "ILQRResult",
    "Trajectory",
    "RolloutBatch",
    "Linearization",
    "BackwardPassResult",
    "LineSearchResult",
    "rollout",
    "linearize",
    "backward_pass",
    "line_search",
    "converged",
    "cost_gradient",
    "projected_gradient_norm",
    "trajectory_cost_terms",
    "solve",
]

MESSAGES: dict[int, str] = {
    0: "converged: expected improvement below tol_expected and projected gradient below "
    "tol_grad, with the regulariser at its floor",
    1: "converged: no descent left (projected gradient below tol_grad at the regulariser floor, "
    "and no step size improves J)",
    2: "maximum number of iterations reached",
    3: "regularisation exceeded lambda_max without an improving step",
    4: "the initial rollout is not finite",
    5: "stopped by the callback",
}
_SUCCESS = (0, 1)


class ILQRConvergenceWarning(RuntimeWarning):
    """Emitted when :func:`solve` stops without meeting a convergence criterion."""


@dataclass(frozen=True)
class ILQRSettings:
    """Solver knobs; defaults follow Tassa's ``iLQG.m`` / ``boxQP.m`` (SPEC §8).

    Attributes:
        max_iter: Safety cap on iterations; hitting it is reported (status 2), not success.
        tol_expected: Converged when the quadratic model's expected decrease of the full
            step, ``−(dV₁ + dV₂)``, is below ``tol_expected · (1 + |J|)`` ...
        tol_grad: ... and the projected gradient norm (:func:`projected_gradient_norm`,
            the L² norm over time of ``∂J/∂u`` with the components that push into an active
            bound removed) is below ``tol_grad · (1 + |J|)`` ...
        lambda_converged: ... and λ ≤ this (the regulariser at its floor: the step is the
            Newton step of the quadratic model, not a shortened gradient step).
        lambda_init: Initial Levenberg–Marquardt regularisation λ.
        lambda_factor: Multiplicative growth of the λ step.
        lambda_min: Below this λ is set to 0.
        lambda_max: Give up when λ exceeds this.
        reg_type: 1: ``Q_uu + λI`` (Tassa's default); 2: ``S' + λI`` inside Q_uu and Q_ux.
        alphas: Line-search step sizes, tried largest first (all in one batched rollout).
        z_min: Accept a step if actual / expected improvement > z_min.
        boxqp: Knobs of the per-knot box QP (:class:`agents.control.boxqp.BoxQPSettings`).
        final_gains: Recompute l, L at the final nominal (with λ = 0 when Q_uu allows it), so
            the returned feedback law belongs to the returned trajectory.
        warn: Warn (:class:`ILQRConvergenceWarning`) when not converged.
    """

    max_iter: int = 500
    tol_expected: float = 1e-9
    tol_grad: float = 1e-4
    lambda_converged: float = 1e-5
    lambda_init: float = 1.0
    lambda_factor: float = 1.6
    lambda_min: float = 1e-6
    lambda_max: float = 1e10
    reg_type: int = 1
    alphas: tuple[float, ...] = tuple(float(a) for a in 10.0 ** np.linspace(0.0, -3.0, 11))
    z_min: float = 0.0
    boxqp: BoxQPSettings = BoxQPSettings()
    final_gains: bool = True
    warn: bool = True

    def __post_init__(self) -> None:
        if (
            isinstance(self.max_iter, bool)
            or not isinstance(self.max_iter, int)
            or self.max_iter < 0
        ):
            raise ValueError(f"max_iter must be a non-negative int, got {self.max_iter!r}")
        for name in ("tol_expected", "tol_grad", "lambda_converged", "lambda_init", "lambda_min"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not self.lambda_factor > 1:
            raise ValueError(f"lambda_factor must be > 1, got {self.lambda_factor!r}")
        if not self.lambda_max > self.lambda_min:
            raise ValueError(
                f"lambda_max must exceed lambda_min, got {self.lambda_max!r} <= {self.lambda_min!r}"
            )
        if self.reg_type not in (1, 2):
            raise ValueError(f"reg_type must be one of [1, 2], got {self.reg_type!r}")
        a = tuple(float(x) for x in self.alphas)
        if len(a) == 0 or any(not (0 < x <= 1) for x in a):
            raise ValueError(f"alphas must be a non-empty sequence in (0, 1], got {self.alphas!r}")
        object.__setattr__(self, "alphas", tuple(sorted(a, reverse=True)))
        if not isinstance(self.boxqp, BoxQPSettings):
            raise TypeError(f"boxqp must be a BoxQPSettings, got {self.boxqp!r}")


# ======================================================================================
# numba kernels (plain arrays)
# ======================================================================================
# ======================================================================================
# Data passed between the steps
# ======================================================================================
@dataclass
class Trajectory:
    """One hybrid trajectory and its cost.

    Attributes:
        x: States per phase, ``[N_j + 1, n_x]`` each (last = pre-switch state).
        u: Controls per phase, ``[N_j, n_u]`` each.
        cost: Total cost J (eq. 16); ``inf`` if the rollout is not finite.
        running: Running cost per phase ``Σ_k h Δt_j`` ``[n_phases]``.
        via: Via-point cost per switch ``[K]``.
        terminal: Terminal cost.
    """

    x: list[Array]
    u: list[Array]
    cost: float
    running: Array
    via: Array
    terminal: float

    @property
    def u_stacked(self) -> Array:
        """Controls of all phases stacked, ``[ΣN_j, n_u]``."""
        return np.concatenate(self.u, axis=0)


@dataclass
class RolloutBatch:
    """Several rollouts at once (one per step size α).

    Attributes:
        x: States per phase, ``[n_a, N_j + 1, n_x]`` each.
        u: Controls per phase, ``[n_a, N_j, n_u]`` each.
        cost: Total cost ``[n_a]`` (``inf`` where not finite).
        running: ``[n_a, n_phases]``.
        via: ``[n_a, K]``.
        terminal: ``[n_a]``.
        alphas: Step sizes ``[n_a]``.
    """

    x: list[Array]
    u: list[Array]
    cost: Array
    running: Array
    via: Array
    terminal: Array
    alphas: Array

    def trajectory(self, i: int) -> Trajectory:
        """Member ``i`` as a :class:`Trajectory` (contiguous copies)."""
        return Trajectory(
            x=[np.ascontiguousarray(xj[i]) for xj in self.x],
            u=[np.ascontiguousarray(uj[i]) for uj in self.u],
            cost=float(self.cost[i]),
            running=self.running[i].copy(),
            via=self.via[i].copy(),
            terminal=float(self.terminal[i]),
        )


@dataclass
class Linearization:
    """Local LQ model along a trajectory, stacked over phases (``M = ΣN_j`` knots).

    Attributes:
        A: ``∂x_{k+1}/∂x_k``, ``I + Δt f_x`` for Euler ``[M, n_x, n_x]`` (eq. 12).
        B: ``∂x_{k+1}/∂u_k``, ``Δt f_u`` for Euler ``[M, n_x, n_u]`` (eq. 12).
        f: ``∂x_{k+1}/∂Δt`` at the knots ``[M, n_x]`` (= ``f`` for Euler; used by the
            duration gradient).
        hx, hu, hxx, hux, huu: Running-cost derivatives times Δt (eq. 16).
        starts: Knot offsets of the phases ``[n_phases + 1]``.
        G: ``Γ`` at the switches ``[K, n_x, n_x]`` (eq. 13).
        psix, psixx: Via-cost gradient and Hessian at the pre-switch states ``[K, …]``.
        phix, phixx: Terminal-cost gradient and Hessian.
        dt_knot: Step of each knot ``[M]``.
    """

    A: Array
    B: Array
    f: Array
    hx: Array
    hu: Array
    hxx: Array
    hux: Array
    huu: Array
    starts: Array
    G: Array
    psix: Array
    psixx: Array
    phix: Array
    phixx: Array
    dt_knot: Array


@dataclass
class BackwardPassResult:
    """Output of :func:`backward_pass`.

    Attributes:
        l: Feed-forward steps ``[M, n_u]`` (eq. 18).
        L: Feedback gains ``[M, n_u, n_x]`` (eq. 18), zero rows on clamped dimensions.
        dV: ``(Σ lᵀQ_u, ½ Σ lᵀQ_uu l)``; expected change ``α dV[0] + α² dV[1]``.
        diverged: The box QP failed at some knot (Q_uu not positive definite).
        diverged_at: Stacked knot index of the failure (-1 if none).
        Vx0, Vxx0: Value gradient and Hessian at the first knot.
    """

    l: Array  # noqa: E741
    L: Array
    dV: Array
    diverged: bool
    diverged_at: int
    Vx0: Array
    Vxx0: Array


@dataclass
class LineSearchResult:
    """Output of :func:`line_search`.

    Attributes:
        accepted: Whether some α was accepted.
        alpha: Accepted step (``nan`` if none).
        trajectory: The accepted trajectory (``None`` if none).
        improvement: Actual decrease of J for the accepted α (``nan`` if none).
        expected: Expected decrease for the accepted α (or the smallest α tried).
        costs: Costs of the candidates ``[n_a]`` (``nan`` for those not rolled out).
        index: Index of the accepted α in ``settings.alphas`` (-1 if none).
        n_rollouts: Trial rollouts made.
    """

    accepted: bool
    alpha: float
    trajectory: Trajectory | None
    improvement: float
    expected: float
    costs: Array
    index: int = -1
    n_rollouts: int = 0


@dataclass(frozen=True)
class IterationRecord:
    """One solver iteration, passed to the callback and kept in the history.

    Attributes:
        iteration: 1-based iteration number.
        cost: J after the iteration.
        alpha: Accepted step (``nan`` if the step was rejected or not tried).
        lam: λ used in the (last) backward pass.
        improvement: Actual decrease of J (``nan`` if rejected).
        expected: Expected decrease of J for the accepted step.
        grad_norm: Projected gradient norm at the iteration's nominal
            (:func:`projected_gradient_norm`).
        expected_full: Expected decrease of the full step, ``−(dV₁ + dV₂)``.
        n_rollouts: Trial rollouts of the line search (batch members).
        accepted: Whether the step was accepted.
        n_backward: Backward passes run (more than 1 when Q_uu was not positive definite).
        t_linearize: Linearisation wall time [s].
        t_backward: Backward-pass wall time [s].
        t_line_search: Line-search wall time [s].
    """

    iteration: int
    cost: float
    lam: float
    n_backward: int
    t_linearize: float
    t_backward: float
    alpha: float = math.nan
    improvement: float = math.nan
    expected: float = math.nan
    grad_norm: float = math.nan
    expected_full: float = math.nan
    n_rollouts: int = 0
    accepted: bool = False
    t_line_search: float = 0.0

    @property
    def t_total(self) -> float:
        """Sum of the three timings [s]."""
        return self.t_linearize + self.t_backward + self.t_line_search


@dataclass(frozen=True)
class ILQRResult:
    """Result of :func:`solve`.

    Attributes:
        x: Nominal states per phase, ``[N_j + 1, n_x]`` each (x̄).
        u: Nominal controls per phase, ``[N_j, n_u]`` each (ū).
        l: Feed-forward steps per phase, ``[N_j, n_u]`` each.
        L: Feedback gains per phase, ``[N_j, n_u, n_x]`` each.
        dt: Step of each phase ``[n_phases]`` [s].
        t: Knot times per phase ``[N_j + 1]`` [s] (the last is the switching time).
        switching_times: ``T_1 … T_K`` [s].
        final_time: ``T_f`` [s].
        cost: Total J (eq. 16).
        cost_terms: Named terms: ``"phase{j}.{term}"`` (running, summed × Δt),
            ``"switch{j}.{term}"`` (via point at ``T_j``), ``"terminal.{term}"``.
        phase_costs: Cost attributed to each phase ``[n_phases]``: its running cost plus the
            via cost at its end (terminal cost for the last phase).
        history: One :class:`IterationRecord` per iteration.
        success: Whether a convergence criterion was met.
        status: Code of :data:`MESSAGES`.
        message: Text of the status.
        nit: Number of iterations.
        lam: Final regularisation λ.
        wall_time: Wall time of the solve [s].
        problem: The solved problem (box and time grid of the feedback law).
    """

    x: list[Array]
    u: list[Array]
    l: list[Array]  # noqa: E741
    L: list[Array]
    dt: Array
    t: list[Array]
    switching_times: Array
    final_time: float
    cost: float
    cost_terms: dict[str, float]
    phase_costs: Array
    history: list[IterationRecord]
    success: bool
    status: int
    message: str
    nit: int
    lam: float
    wall_time: float
    problem: HybridProblem = field(repr=False)

    MESSAGES = MESSAGES

    @property
    def u_stacked(self) -> Array:
        """Controls of all phases stacked, ``[ΣN_j, n_u]``."""
        return np.concatenate(self.u, axis=0)


# ======================================================================================
# The steps
# ======================================================================================
def _stack_controls(problem: HybridProblem, u: Array | Sequence[Array]) -> Array:
    return np.ascontiguousarray(np.concatenate(problem.split_controls(u), axis=0))


def _starts(problem: HybridProblem) -> Array:
    return np.cumsum((0,) + problem.n_steps).astype(np.int64)


def rollout(
    problem: HybridProblem,
    u: Array | Sequence[Array],
    x_nom: Sequence[Array] | None = None,
    l: Array | None = None,  # noqa: E741
    L: Array | None = None,
    alphas: Sequence[float] | Array | None = None,
) -> RolloutBatch:
    """Nonlinear hybrid rollout (each phase's integrator, eq. 12; Δ at the switches, eq. 2).

    Open loop (``x_nom`` None): ``u`` is clipped to the box and applied (batch of one).
    Closed loop: for each ``α`` in ``alphas``,
    ``u_k = clip(ū_k + α l_k + L_k (x_k − x̄_k))`` (eq. 18 with a line-search step).

    Args:
        problem: The problem.
        u: Nominal controls ū, stacked ``[M, n_u]`` or per phase.
        x_nom: Nominal states x̄ per phase (needed with ``L``).
        l: Feed-forward steps, stacked ``[M, n_u]`` (default 0).
        L: Feedback gains, stacked ``[M, n_u, n_x]``.
        alphas: Step sizes (default ``[1.0]``).

    Returns:
        A :class:`RolloutBatch` with one member per α.
    """
    u = _stack_controls(problem, u)
    n_x, n_u, P = problem.n_x, problem.n_u, problem.n_phases
    starts = _starts(problem)
    closed = x_nom is not None
    if closed and L is None:
        raise ValueError("a closed-loop rollout needs the gains L together with x_nom")
    a = np.array([1.0] if alphas is None else alphas, dtype=float).reshape(-1)
    na = a.shape[0]
    umin = np.ascontiguousarray(problem.u_min)
    umax = np.ascontiguousarray(problem.u_max)
    xs: list[Array] = []
    us: list[Array] = []
    running = np.zeros((na, P))
    via = np.zeros((na, max(P - 1, 0)))
    x_start = np.repeat(problem.x0[None, :], na, axis=0)
    with np.errstate(all="ignore"):
        for j, ph in enumerate(problem.phases):
            N, dt = ph.n_steps, ph.dt
            s, e = starts[j], starts[j + 1]
            X = np.empty((N + 1, na, n_x))
            X[0] = x_start
            rate = step_rate(ph.dynamics, dt, ph.integrator)  # resolved once per phase
            if closed:
                xbar = np.ascontiguousarray(x_nom[j], dtype=float)  # type: ignore[index]
                Lj = np.ascontiguousarray(L[s:e])  # type: ignore[index]
                U_ff = np.repeat(u[s:e, None, :], na, axis=1)
                if l is not None:
                    U_ff += a[None, :, None] * l[s:e, None, :]
                hook = getattr(ph.dynamics, "rollout_feedback", None)  # optional (types.py)
                if hook is not None:
                    X, U = hook(x_start, U_ff, xbar, Lj, umin, umax, dt, ph.integrator)
                else:
                    U = np.empty((N, na, n_u))
                    _k.feedback_row(X, 0, U_ff, xbar, Lj, umin, umax, U)
                    for k in range(N):
                        F = rate(X[k], U[k])
                        _k.advance(X, k, F, dt)
                        if k + 1 < N:
                            _k.feedback_row(X, k + 1, U_ff, xbar, Lj, umin, umax, U)
            else:
                U = np.repeat(np.clip(u[s:e], umin, umax)[:, None, :], na, axis=1)
                for k in range(N):
                    F = rate(X[k], U[k])
                    _k.advance(X, k, F, dt)
            # running cost Σ_k h(x_k, u_k) Δt_j (eq. 16), one batched call
            h = ph.running_cost.h(X[:-1].reshape(N * na, n_x), U.reshape(N * na, n_u))
            running[:, j] = np.asarray(h).reshape(N, na).sum(axis=0) * dt
            x_N = X[N]
            if j < P - 1:
                sw = problem.switches[j]
                if sw.via_cost is not None:
                    via[:, j] = np.asarray(sw.via_cost.phi(x_N), dtype=float).reshape(na)
                x_start = np.asarray(sw.transition.Delta(x_N), dtype=float).reshape(na, n_x)
            xs.append(X.transpose(1, 0, 2))
            us.append(U.transpose(1, 0, 2))
        if problem.terminal_cost is not None:
            terminal = np.asarray(problem.terminal_cost.phi(xs[-1][:, -1]), dtype=float).reshape(na)
        else:
            terminal = np.zeros(na)
        cost = running.sum(axis=1) + via.sum(axis=1) + terminal
    finite = np.isfinite(cost)
    for xj in xs:
        finite &= np.all(np.isfinite(xj), axis=(1, 2))
    cost = np.where(finite, cost, np.inf)
    return RolloutBatch(
        x=xs, u=us, cost=cost, running=running, via=via, terminal=terminal, alphas=a
    )


def linearize(problem: HybridProblem, traj: Trajectory) -> Linearization:
    """Local LQ model along ``traj`` (eqs. 10–13, 16); one batched call per phase and cost.

    Args:
        problem: The problem.
        traj: Nominal trajectory.

    Returns:
        A :class:`Linearization` stacked over phases.
    """
    n_x, n_u, P = problem.n_x, problem.n_u, problem.n_phases
    starts = _starts(problem)
    M = int(starts[-1])
    A = np.empty((M, n_x, n_x))
    B = np.empty((M, n_x, n_u))
    f = np.empty((M, n_x))
    hx = np.empty((M, n_x))
    hu = np.empty((M, n_u))
    hxx = np.empty((M, n_x, n_x))
    hux = np.empty((M, n_u, n_x))
    huu = np.empty((M, n_u, n_u))
    dt_knot = np.empty(M)
    K = max(P - 1, 0)
    G = np.zeros((K, n_x, n_x))
    psix = np.zeros((K, n_x))
    psixx = np.zeros((K, n_x, n_x))
    for j, ph in enumerate(problem.phases):
        s, e, dt = starts[j], starts[j + 1], ph.dt
        x, u = traj.x[j], traj.u[j]
        f[s:e], A[s:e], B[s:e] = discrete_jacobians(ph.dynamics, x[:-1], u, dt, ph.integrator)
        d = ph.running_cost.h_derivatives(x[:-1], u)  # eq. (16): derivatives × Δt_j
        np.multiply(d.h_x, dt, out=hx[s:e])
        np.multiply(d.h_u, dt, out=hu[s:e])
        np.multiply(d.h_xx, dt, out=hxx[s:e])
        np.multiply(d.h_ux, dt, out=hux[s:e])
        np.multiply(d.h_uu, dt, out=huu[s:e])
        dt_knot[s:e] = dt
        if j < P - 1:
            sw = problem.switches[j]
            xm = x[-1]
            G[j] = sw.transition.Gamma(xm)  # eq. (13)
            if sw.via_cost is not None:
                psix[j], psixx[j] = _point_derivatives(sw.via_cost, xm)
    if problem.terminal_cost is not None:
        phix, phixx = _point_derivatives(problem.terminal_cost, traj.x[-1][-1])
    else:
        phix, phixx = np.zeros(n_x), np.zeros((n_x, n_x))
    return Linearization(
        A=A,
        B=B,
        f=f,
        hx=hx,
        hu=hu,
        hxx=hxx,
        hux=hux,
        huu=huu,
        starts=starts,
        G=G,
        psix=psix,
        psixx=psixx,
        phix=phix,
        phixx=phixx,
        dt_knot=dt_knot,
    )


def _point_derivatives(cost: PointCost, x: Array) -> tuple[Array, Array]:
    """``(φ_x, φ_xx)`` of a point cost at one state, by its ``phi_derivatives`` hook if it has one."""
    hook = getattr(cost, "phi_derivatives", None)  # optional (types.py)
    gx, gxx = hook(x) if hook is not None else (cost.phi_x(x), cost.phi_xx(x))
    return np.array(gx, dtype=float), np.array(gxx, dtype=float)


def backward_pass(
    lin: Linearization,
    u: Array,
    u_min: Array,
    u_max: Array,
    lam: float,
    settings: ILQRSettings | None = None,
    l_warm: Array | None = None,
) -> BackwardPassResult:
    """Riccati backward pass with switch updates and a box QP per knot (eqs. 16–19).

    Args:
        lin: Local model from :func:`linearize`.
        u: Nominal controls, stacked ``[M, n_u]``.
        u_min: Lower bounds ``[n_u]``.
        u_max: Upper bounds ``[n_u]``.
        lam: Levenberg–Marquardt λ.
        settings: Regularisation type and box-QP knobs.
        l_warm: Warm start of the box QPs ``[M, n_u]`` (e.g. the previous l; default 0).

    Returns:
        A :class:`BackwardPassResult`; ``diverged`` when a box QP found Q_uu indefinite.
    """
    s = settings or ILQRSettings()
    u = np.ascontiguousarray(u, dtype=float)
    M, n_u = u.shape
    lw = np.zeros((M, n_u)) if l_warm is None else np.ascontiguousarray(l_warm, dtype=float)
    l, L, dV, div, Vx, Vxx = _k.backward_kernel(  # noqa: E741 (paper's l, L)
        lin.A,
        lin.B,
        lin.hx,
        lin.hu,
        lin.hxx,
        lin.hux,
        lin.huu,
        lin.starts,
        lin.G,
        lin.psix,
        lin.psixx,
        lin.phix,
        lin.phixx,
        u,
        np.ascontiguousarray(u_min, dtype=float),
        np.ascontiguousarray(u_max, dtype=float),
        float(lam),
        int(s.reg_type),
        lw,
        *s.boxqp.kernel_args,
    )
    return BackwardPassResult(
        l=l, L=L, dV=dV, diverged=bool(div >= 0), diverged_at=int(div), Vx0=Vx, Vxx0=Vxx
    )


def _stages(n: int, centre: int) -> list[slice]:
    """Batches of step-size indices (into the descending alphas), tried in order.

    The last accepted α and the next larger one; then the next three smaller; then all
    smaller; then all larger.
    """
    c = min(max(int(centre), 0), n - 1)
    lo = max(c - 1, 0)
    stages = [slice(lo, c + 1)]
    if c + 1 < n:
        stages.append(slice(c + 1, min(c + 4, n)))
    if c + 4 < n:
        stages.append(slice(c + 4, n))
    if lo > 0:
        stages.append(slice(0, lo))
    return stages


def line_search(
    problem: HybridProblem,
    traj: Trajectory,
    bp: BackwardPassResult,
    settings: ILQRSettings | None = None,
    centre: int = 0,
) -> LineSearchResult:
    """Try step sizes α in small batches; accept the largest of a batch with ``z > z_min``.

    ``z = (J − J_α) / expected_α`` with ``expected_α = −α (dV[0] + α dV[1])`` (Tassa's iLQG
    acceptance test on the expected improvement); when the expected decrease is not positive,
    ``z = sign(J − J_α)``. The first batch holds ``alphas[centre]`` and the next larger step
    (the solver passes the index accepted last time, since successive iterations tend to
    accept similar steps), then the next three smaller, then the rest (:func:`_stages`). So a
    typical iteration rolls out 2–3 trajectories instead of all ``len(alphas)``.

    Args:
        problem: The problem.
        traj: Current nominal trajectory.
        bp: Backward-pass output (l, L, dV).
        settings: Step sizes and ``z_min``.
        centre: Index into ``settings.alphas`` of the first batch's middle step.

    Returns:
        A :class:`LineSearchResult`.
    """
    s = settings or ILQRSettings()
    alphas = np.array(s.alphas)
    costs = np.full(alphas.shape, np.nan)
    n_roll = 0
    expected = np.array([math.nan])
    for stage in _stages(alphas.size, centre):
        a = alphas[stage]
        batch = rollout(problem, traj.u_stacked, x_nom=traj.x, l=bp.l, L=bp.L, alphas=a)
        n_roll += a.size
        costs[stage] = batch.cost
        dcost = traj.cost - batch.cost
        expected = -a * (bp.dV[0] + a * bp.dV[1])
        with np.errstate(all="ignore"):
            z = np.where(
                expected > 0, dcost / np.where(expected > 0, expected, 1.0), np.sign(dcost)
            )
        ok = np.isfinite(batch.cost) & (z > s.z_min)
        if np.any(ok):
            i = int(np.argmax(ok))  # alphas are sorted largest first
            return LineSearchResult(
                accepted=True,
                alpha=float(a[i]),
                trajectory=batch.trajectory(i),
                improvement=float(dcost[i]),
                expected=float(expected[i]),
                costs=costs,
                index=int(stage.start + i),
                n_rollouts=n_roll,
            )
    return LineSearchResult(
        accepted=False,
        alpha=math.nan,
        trajectory=None,
        improvement=math.nan,
        expected=float(expected[-1]),
        costs=costs,
        index=-1,
        n_rollouts=n_roll,
    )


def cost_gradient(lin: Linearization) -> Array:
    """``∂J/∂u_k`` of the discrete problem at the linearisation's nominal, stacked ``[M, n_u]``.

    The adjoint recursion through the phases and the switch Jacobians Γ (eqs. 11, 13, 16);
    independent of the regularisation, so it measures optimality where the step does not.
    """
    out = np.empty(lin.B.shape[0:1] + lin.B.shape[2:3])
    _k.adjoint_gradient(lin.A, lin.B, lin.hx, lin.hu, lin.starts, lin.G, lin.psix, lin.phix, out)
    return out


def projected_gradient_norm(
    g: Array, u: Array, u_min: Array, u_max: Array, dt_knot: Array
) -> float:
    """L² norm over time of the projected gradient, ``sqrt(Σ_k |P g_k|² / Δt_k)``.

    ``P`` zeroes the components whose descent direction ``−g`` points out of an active bound
    (the first-order optimality measure of a box-constrained problem). Dividing by Δt makes
    it the norm of the functional gradient ``g_k / Δt_k``, independent of the grid.
    """
    at_lo = (u <= u_min + 1e-12) & (g > 0)
    at_hi = (u >= u_max - 1e-12) & (g < 0)
    pg = np.where(at_lo | at_hi, 0.0, g)
    return float(np.sqrt(np.sum(pg * pg / dt_knot[:, None])))


def converged(
    settings: ILQRSettings, *, cost: float, expected: float, grad_norm: float, lam: float
) -> bool:
    """The stopping rule (status 0): all three convergence measures are small.

    * ``expected``: the quadratic model's decrease for the full step, ``−(dV₁ + dV₂)``, below
      ``tol_expected · (1 + |J|)``;
    * ``grad_norm``: :func:`projected_gradient_norm` below ``tol_grad · (1 + |J|)``;
    * ``lam``: the regulariser at its floor, ``λ ≤ lambda_converged``.

    A small *accepted* step says nothing on its own (far from the optimum the line search often
    shortens the step), so the size of the actual improvement is not part of the rule.
    """
    scale = 1.0 + abs(cost)
    return (
        lam <= settings.lambda_converged
        and expected <= settings.tol_expected * scale
        and grad_norm <= settings.tol_grad * scale
    )


def trajectory_cost_terms(problem: HybridProblem, traj: Trajectory) -> dict[str, float]:
    """Named cost terms of a trajectory (see :attr:`ILQRResult.cost_terms`)."""
    out: dict[str, float] = {}
    for j, ph in enumerate(problem.phases):
        x, u = traj.x[j], traj.u[j]
        for name, v in ph.running_cost.h_terms(x[:-1], u).items():
            out[f"phase{j}.{name}"] = float(np.sum(v) * ph.dt)
        via = problem.switches[j].via_cost if j < problem.n_phases - 1 else None
        if via is not None:
            for name, c in via.phi_terms(x[-1]).items():
                out[f"switch{j + 1}.{name}"] = float(c)
    if problem.terminal_cost is not None:
        for name, c in problem.terminal_cost.phi_terms(traj.x[-1][-1]).items():
            out[f"terminal.{name}"] = float(c)
    return out


# ======================================================================================
# solve()
# ======================================================================================
def _increase(lam: float, dlam: float, s: ILQRSettings) -> tuple[float, float]:
    dlam = max(dlam * s.lambda_factor, s.lambda_factor)
    return max(lam * dlam, s.lambda_min), dlam


def _decrease(lam: float, dlam: float, s: ILQRSettings) -> tuple[float, float]:
    dlam = min(dlam / s.lambda_factor, 1.0 / s.lambda_factor)
    lam = lam * dlam
    return (lam if lam > s.lambda_min else 0.0), dlam


def _initial_controls(problem: HybridProblem, u_init: object) -> tuple[Array, Array | None]:
    if u_init is None:
        return problem.clip(np.zeros((sum(problem.n_steps), problem.n_u))), None
    if isinstance(u_init, ILQRResult):
        if tuple(ui.shape[0] for ui in u_init.u) != problem.n_steps:
            raise ValueError(
                f"warm start has knots {tuple(ui.shape[0] for ui in u_init.u)}, the problem "
                f"needs {problem.n_steps}"
            )
        return problem.clip(u_init.u_stacked), np.concatenate(u_init.l, axis=0)
    return problem.clip(_stack_controls(problem, u_init)), None  # type: ignore[arg-type]


def _split(a: Array, starts: Array) -> list[Array]:
    return [np.ascontiguousarray(a[starts[j] : starts[j + 1]]) for j in range(len(starts) - 1)]


def _emit(
    history: list[IterationRecord],
    callback: Callable[[IterationRecord], bool | None] | None,
    *,
    it: int,
    **fields: float | int | bool,
) -> bool:
    """Build the iteration's record by keyword, keep it, and report it; True if the callback stops."""
    rec = IterationRecord(iteration=it, **fields)  # type: ignore[arg-type]
    history.append(rec)
    return bool(callback(rec)) if callback is not None else False


def solve(  # noqa: C901 (Algorithm 1 as one loop: steps 1-4 and their status exits)
    problem: HybridProblem,
    u_init: Array | Sequence[Array] | ILQRResult | None = None,
    settings: ILQRSettings | None = None,
    callback: Callable[[IterationRecord], bool | None] | None = None,
) -> ILQRResult:
    """Solve a hybrid problem by iLQR with box-limited controls (Algorithm 1, step 5).

    Args:
        problem: The problem.
        u_init: Initial controls (stacked ``[M, n_u]`` or per phase), or a previous
            :class:`ILQRResult` with the same knot counts (warm start: its ū, and its l as
            the box-QP warm start); default zeros clipped to the box.
        settings: Solver knobs (default :class:`ILQRSettings`).
        callback: Called with each :class:`IterationRecord`; returning ``True`` stops.

    Returns:
        An :class:`ILQRResult`. If no convergence criterion is met, an
        :class:`ILQRConvergenceWarning` is issued and ``success`` is False.
    """
    s = settings or ILQRSettings()
    t_start = time.perf_counter()
    starts = _starts(problem)
    u0, l_warm = _initial_controls(problem, u_init)
    traj = rollout(problem, u0).trajectory(0)
    umin, umax = cast(Array, problem.u_min), cast(Array, problem.u_max)  # set by __post_init__
    lam, dlam = s.lambda_init, 1.0
    history: list[IterationRecord] = []
    status: int | None = None
    bp: BackwardPassResult | None = None
    lin: Linearization | None = None
    lin_current = False
    gn = math.inf  # projected gradient norm at the current nominal
    centre = 0  # index of the step size accepted last (line-search start)
    if not math.isfinite(traj.cost):
        status = 4
    it = 0
    while status is None and it < s.max_iter:
        it += 1
        # STEP 1: linearise around the current nominal (eqs. 10–13, 16)
        t0 = time.perf_counter()
        if not lin_current:
            lin = linearize(problem, traj)
            lin_current = True
            # the optimality measure, once per linearisation (it does not depend on λ)
            g = cost_gradient(lin)
            gn = projected_gradient_norm(g, traj.u_stacked, umin, umax, lin.dt_knot)
        t1 = time.perf_counter()
        # STEP 2: backward pass; raise λ until every box QP is positive definite
        n_bw = 0
        while True:
            n_bw += 1
            bp = backward_pass(lin, traj.u_stacked, umin, umax, lam, s, l_warm)  # type: ignore[arg-type]
            if not bp.diverged:
                break
            lam, dlam = _increase(lam, dlam, s)
            if lam > s.lambda_max:
                break
        t2 = time.perf_counter()
        lam_used = lam
        timing = {"n_backward": n_bw, "t_linearize": t1 - t0, "t_backward": t2 - t1}
        if bp.diverged:
            status = 3
            _emit(history, callback, it=it, cost=traj.cost, lam=lam_used, **timing)
            break
        l_warm = bp.l
        exp_full = float(-(bp.dV[0] + bp.dV[1]))
        info = {"grad_norm": gn, "expected_full": exp_full, **timing}
        if converged(s, cost=traj.cost, expected=exp_full, grad_norm=gn, lam=lam):
            status = 0
            # polish: the model's full Newton step at the floor, kept only if J drops (for an
            # LQ problem it lands on the exact optimum)
            full = rollout(problem, traj.u_stacked, x_nom=traj.x, l=bp.l, L=bp.L, alphas=[1.0])
            if full.cost[0] < traj.cost:
                traj, lin_current = full.trajectory(0), False
            _emit(history, callback, it=it, cost=traj.cost, lam=lam_used, n_rollouts=1, **info)
            break
        # STEP 3: line search over α in small batches, starting near the last accepted α
        ls = line_search(problem, traj, bp, s, centre=centre)
        t3 = time.perf_counter()
        # STEP 4: accept or reject; update λ (Tassa's schedule)
        if ls.accepted:
            lam, dlam = _decrease(lam, dlam, s)
            traj = ls.trajectory  # type: ignore[assignment]
            lin_current, centre = False, ls.index
        else:
            lam, dlam = _increase(lam, dlam, s)
            if lam > s.lambda_max:  # no step improves J: optimal if the gradient vanishes
                status = 1 if gn <= s.tol_grad * (1.0 + abs(traj.cost)) else 3
        stop = _emit(
            history, callback, it=it, cost=traj.cost, lam=lam_used, alpha=ls.alpha,
            improvement=ls.improvement, expected=ls.expected, accepted=ls.accepted,
            n_rollouts=ls.n_rollouts, t_line_search=t3 - t2, **info,
        )  # fmt: skip
        if stop and status is None:
            status = 5
    if status is None:
        status = 2

    # gains that belong to the returned nominal (λ = 0 if Q_uu allows it)
    M = int(starts[-1])
    if status != 4 and s.final_gains:
        if not lin_current:
            lin = linearize(problem, traj)
        for lam_f in (0.0, max(lam, s.lambda_min)):
            bpf = backward_pass(lin, traj.u_stacked, umin, umax, lam_f, s, l_warm)  # type: ignore[arg-type]
            if not bpf.diverged:
                bp = bpf
                break
    if bp is None or bp.diverged:
        l_all, L_all = np.zeros((M, problem.n_u)), np.zeros((M, problem.n_u, problem.n_x))
    else:
        l_all, L_all = bp.l, bp.L

    success = status in _SUCCESS
    if not success and s.warn:
        warnings.warn(
            f"iLQR did not converge: {MESSAGES[status]} "
            f"(after {it} iterations, J = {traj.cost:.6g})",
            ILQRConvergenceWarning,
            stacklevel=2,
        )
    return _make_result(problem, traj, l_all, L_all, starts, history, status, it, lam, t_start)


def _make_result(problem, traj, l_all, L_all, starts, history, status, nit, lam, t_start):
    t0s = np.concatenate(([0.0], np.cumsum(problem.durations)))
    t = [t0s[j] + ph.dt * np.arange(ph.n_steps + 1) for j, ph in enumerate(problem.phases)]
    finite = math.isfinite(traj.cost)
    terms = trajectory_cost_terms(problem, traj) if finite else {}
    phase_costs = traj.running.copy()
    if problem.n_phases > 1:
        phase_costs[:-1] += traj.via
    phase_costs[-1] += traj.terminal
    return ILQRResult(
        x=[np.ascontiguousarray(xj) for xj in traj.x],
        u=[np.ascontiguousarray(uj) for uj in traj.u],
        l=_split(l_all, starts),
        L=_split(L_all, starts),
        dt=problem.dts,
        t=t,
        switching_times=problem.switching_times,
        final_time=problem.final_time,
        cost=float(traj.cost),
        cost_terms=terms,
        phase_costs=phase_costs,
        history=history,
        success=status in _SUCCESS,
        status=int(status),
        message=MESSAGES[status],
        nit=int(nit),
        lam=float(lam),
        wall_time=time.perf_counter() - t_start,
        problem=problem,
    )
