"""Temporal optimisation of the phase durations (paper eq. 20, Algorithm 1 steps 3–8).

Each phase ``j`` keeps its knot count ``N_j`` and gets the step ``Δt'_j = Δt⁰_j / β_j``
(eq. 20; ``β_j > 1`` shortens the phase). The outer loop alternates a converged iLQR solve
(:func:`agents.control.ilqr.solve`, warm-started) with a projected gradient step on β.

Gradient (SPEC §9, adjoint of the discretised dynamics with the controls held fixed):

    λ_{K,N_K} = φ_x,   λ_{j,N_j} = ψ_x + Γᵀ λ_{j+1,0}            (at the switches)
    λ_{j,k}   = Δt_j h_x(x_k, u_k) + A_kᵀ λ_{j,k+1}               (inside phases, eq. 12)
    ∂J/∂Δt_j  = Σ_{k∈j} [ h(x_k, u_k) + λ_{j,k+1}ᵀ f(x_k, u_k) ]
    ∂J/∂β_j   = −(Δt⁰_j / β_j²) ∂J/∂Δt_j

At an iLQR optimum the open-loop controls are stationary, so (envelope theorem) this is also
the derivative of the re-optimised cost.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .ilqr import (
    ILQRConvergenceWarning,
    ILQRResult,
    ILQRSettings,
    IterationRecord,
    linearize,
    rollout,
    solve,
)
from .ocp import HybridProblem
from .types import Array

__all__ = [
    "TEMPORAL_MESSAGES",
    "TemporalSettings",
    "DurationGradient",
    "TemporalRecord",
    "TemporalResult",
    "duration_gradient",
    "beta_gradient",
    "optimise_durations",
]

TEMPORAL_MESSAGES: dict[int, str] = {
    0: "converged: relative decrease of J below tol_rel",
    1: "converged: projected gradient is zero (β at its bounds or stationary)",
    2: "maximum number of outer iterations reached",
    3: "converged: no decrease along the gradient within the backtracking steps",
    4: "the inner iLQR solve at the initial durations did not produce a finite cost",
    5: "stopped by the callback",
}
_SUCCESS = (0, 1, 3)


@dataclass(frozen=True)
class TemporalSettings:
    """Knobs of the outer loop over β.

    Attributes:
        max_outer: Maximum number of accepted-or-failed gradient steps.
        beta_min: Lower bound of every β_j.
        beta_max: Upper bound of every β_j.
        tol_rel: Stop when an accepted step lowers J by less than ``tol_rel |J|``.
        initial_step: Largest |Δβ_j| of the first trial step (sets η = step / max|∇J|).
        step_grow: Factor on η after an accepted step.
        step_shrink: Backtracking factor on η after a rejected trial.
        max_backtrack: Rejected trials per outer iteration before giving up.
        warn: Warn when not converged (the solver's ``ILQRSettings.warn`` must allow it too).
    """

    max_outer: int = 20
    beta_min: float = 0.3
    beta_max: float = 3.0
    tol_rel: float = 1e-4
    initial_step: float = 0.1
    step_grow: float = 2.0
    step_shrink: float = 0.5
    max_backtrack: int = 6
    warn: bool = True

    def __post_init__(self) -> None:
        if not (0 < self.beta_min <= 1.0 <= self.beta_max and math.isfinite(self.beta_max)):
            raise ValueError(
                "need 0 < beta_min <= 1 <= beta_max < inf, "
                f"got {self.beta_min!r}, {self.beta_max!r}"
            )
        if self.max_outer < 0 or self.max_backtrack < 0:
            raise ValueError(
                f"max_outer and max_backtrack must be >= 0, got {self.max_outer!r}, "
                f"{self.max_backtrack!r}"
            )
        if not (0 < self.step_shrink < 1) or self.step_grow < 1:
            raise ValueError(
                f"need 0 < step_shrink < 1 <= step_grow, got {self.step_shrink!r}, "
                f"{self.step_grow!r}"
            )
        if not (self.initial_step > 0 and self.tol_rel >= 0):
            raise ValueError(
                f"need initial_step > 0 and tol_rel >= 0, got {self.initial_step!r}, "
                f"{self.tol_rel!r}"
            )


@dataclass(frozen=True)
class DurationGradient:
    """Derivatives of J with respect to the phase steps, controls held fixed.

    Attributes:
        cost: J of the open-loop rollout of the given controls.
        dJ_ddt: ``∂J/∂Δt_j`` ``[n_phases]``.
        dJ_dbeta: ``∂J/∂β_j = −(Δt⁰_j / β_j²) ∂J/∂Δt_j`` ``[n_phases]``.
        costates: ``λ_{j,k} = ∂J/∂x_{j,k}`` per phase, ``[N_j + 1, n_x]`` each.
    """

    cost: float
    dJ_ddt: Array
    dJ_dbeta: Array
    costates: list[Array]


def duration_gradient(
    problem: HybridProblem,
    u: Array | Sequence[Array],
    beta: Sequence[float] | Array | None = None,
) -> DurationGradient:
    """Adjoint gradient of J with respect to the steps (SPEC §9), for fixed controls.

    Args:
        problem: The problem with its current steps ``Δt_j = Δt⁰_j / β_j``.
        u: Controls (stacked ``[M, n_u]`` or per phase); clipped to the box as in the rollout.
        beta: The current scalings β (default ones, i.e. ``Δt⁰ = Δt``).

    Returns:
        A :class:`DurationGradient`.
    """
    P = problem.n_phases
    b = np.ones(P) if beta is None else np.asarray(beta, dtype=float).reshape(-1)
    if b.shape != (P,) or np.any(b <= 0):
        raise ValueError(f"beta must be {P} positive numbers, got {beta!r}")
    traj = rollout(problem, u).trajectory(0)
    if not math.isfinite(traj.cost):
        raise ValueError("the rollout of the given controls is not finite")
    lin = linearize(problem, traj)
    starts = lin.starts
    lam_next = lin.phix.copy()  # λ at the final state: φ_x
    costates: list[Array] = [np.empty(0)] * P
    dJ_ddt = np.zeros(P)
    for j in range(P - 1, -1, -1):
        ph = problem.phases[j]
        x, uj = traj.x[j], traj.u[j]
        if j < P - 1:
            # switch: λ⁻ = ψ_x + Γᵀ λ⁺ (eqs. 11, 16)
            lam_next = lin.psix[j] + lin.G[j].T @ costates[j + 1][0]
        N = ph.n_steps
        lam = np.empty((N + 1, problem.n_x))
        lam[N] = lam_next
        s = starts[j]
        for k in range(N - 1, -1, -1):
            lam[k] = lin.hx[s + k] + lin.A[s + k].T @ lam[k + 1]  # hx already × Δt_j
        costates[j] = lam
        h = np.asarray(ph.running_cost.h(x[:-1], uj), dtype=float)
        f = lin.f[starts[j] : starts[j + 1]]
        dJ_ddt[j] = float(np.sum(h) + np.einsum("ki,ki->", lam[1:], f))
    dt = problem.dts
    dt0 = dt * b
    dJ_dbeta = -(dt0 / b**2) * dJ_ddt
    return DurationGradient(cost=traj.cost, dJ_ddt=dJ_ddt, dJ_dbeta=dJ_dbeta, costates=costates)


def beta_gradient(
    base_problem: HybridProblem, beta: Sequence[float] | Array, u: Array | Sequence[Array]
) -> DurationGradient:
    """:func:`duration_gradient` of ``base_problem.scaled(beta)`` (Δt⁰ from ``base_problem``)."""
    beta = np.asarray(beta, dtype=float)
    return duration_gradient(base_problem.scaled(beta), u, beta)


@dataclass(frozen=True)
class TemporalRecord:
    """One outer iteration, passed to the callback.

    Attributes:
        outer: 1-based outer iteration.
        beta: β after the iteration.
        cost: J after the iteration.
        gradient: ``∂J/∂β`` at the start of the iteration (projected on the bounds).
        step: Accepted step η (``nan`` if none).
        n_trials: Inner solves tried in this iteration.
        accepted: Whether a trial lowered J.
    """

    outer: int
    beta: Array
    cost: float
    gradient: Array
    step: float
    n_trials: int
    accepted: bool


@dataclass(frozen=True)
class TemporalResult:
    """Result of :func:`optimise_durations`.

    Attributes:
        beta: Final scalings ``[n_phases]``.
        result: The final converged :class:`ILQRResult` (at the final durations).
        initial_result: The iLQR solution at the initial durations (β = 1).
        durations_initial: Phase durations before [s].
        durations_final: Phase durations after [s].
        switching_times_initial: ``T_1 … T_K`` before [s].
        switching_times_final: ``T_1 … T_K`` after [s].
        final_time_initial: ``T_f`` before [s].
        final_time_final: ``T_f`` after [s].
        beta_history: Accepted β, starting with the initial one.
        cost_history: J of the accepted β, starting with the initial J.
        gradient_history: ``∂J/∂β`` at each accepted β.
        records: One :class:`TemporalRecord` per outer iteration.
        n_outer: Outer iterations.
        n_inner_solves: iLQR solves in all (including rejected trials).
        n_inner_failed: Inner solves that did not meet their convergence criterion.
        success: Whether a stopping rule of :data:`TEMPORAL_MESSAGES` marked success fired.
        status: Code of :data:`TEMPORAL_MESSAGES`.
        message: Text of the status.
        wall_time: Wall time [s].
        problem: The problem at the final durations.
    """

    beta: Array
    result: ILQRResult
    initial_result: ILQRResult
    durations_initial: Array
    durations_final: Array
    switching_times_initial: Array
    switching_times_final: Array
    final_time_initial: float
    final_time_final: float
    beta_history: list[Array]
    cost_history: list[float]
    gradient_history: list[Array]
    records: list[TemporalRecord]
    n_outer: int
    n_inner_solves: int
    n_inner_failed: int
    success: bool
    status: int
    message: str
    wall_time: float
    problem: HybridProblem

    MESSAGES = TEMPORAL_MESSAGES

    @property
    def cost(self) -> float:
        """Final J."""
        return self.result.cost


def optimise_durations(
    problem: HybridProblem,
    u_init: Array | Sequence[Array] | ILQRResult | None = None,
    settings: ILQRSettings | None = None,
    temporal_settings: TemporalSettings | None = None,
    callback: Callable[[TemporalRecord], bool | None] | None = None,
    inner_callback: Callable[[IterationRecord], bool | None] | None = None,
) -> TemporalResult:
    """Spatio-temporal optimisation (Algorithm 1): iLQR for fixed β, gradient steps on β.

    Each outer iteration computes ``∂J/∂β`` by :func:`beta_gradient` at the converged
    controls, projects it on the box ``[beta_min, beta_max]``, and tries
    ``β' = clip(β − η ∇J)``; a trial is accepted only if the re-optimised (warm-started)
    J drops, otherwise η is shrunk. Stops at a relative decrease below ``tol_rel``, a zero
    projected gradient, failed backtracking, or ``max_outer``.

    Args:
        problem: The problem at the initial durations (β = 1 means its own steps).
        u_init: Initial controls or a previous :class:`ILQRResult` (see :func:`solve`).
        settings: Inner iLQR settings.
        temporal_settings: Outer-loop settings.
        callback: Called with each :class:`TemporalRecord`; returning ``True`` stops.
        inner_callback: Passed to every inner :func:`solve`.

    Returns:
        A :class:`TemporalResult`; warns (:class:`ILQRConvergenceWarning`) if not converged.
    """
    ts = temporal_settings or TemporalSettings()
    s = settings or ILQRSettings()
    s_inner = s if not s.warn else _no_warn(s)
    t_start = time.perf_counter()
    P = problem.n_phases
    beta = np.ones(P)
    res = solve(problem, u_init, s_inner, inner_callback)
    initial = res
    n_solves, n_failed = 1, int(not res.success)
    beta_hist, cost_hist, grad_hist = [beta.copy()], [res.cost], []
    records: list[TemporalRecord] = []
    status: int | None = None if math.isfinite(res.cost) else 4
    eta: float | None = None
    outer = 0
    while status is None and outer < ts.max_outer:
        outer += 1
        g = beta_gradient(problem, beta, res.u).dJ_dbeta
        at_lo = (beta <= ts.beta_min) & (g > 0)
        at_hi = (beta >= ts.beta_max) & (g < 0)
        gp = np.where(at_lo | at_hi, 0.0, g)
        grad_hist.append(gp)
        gmax = float(np.max(np.abs(gp)))
        if gmax == 0.0 or not math.isfinite(gmax):
            status = 1
            records.append(TemporalRecord(outer, beta.copy(), res.cost, gp, math.nan, 0, False))
            break
        if eta is None:
            eta = ts.initial_step / gmax
        accepted, n_trials = False, 0
        for _ in range(ts.max_backtrack + 1):
            trial = np.clip(beta - eta * gp, ts.beta_min, ts.beta_max)
            if np.allclose(trial, beta, rtol=0.0, atol=1e-12):
                break
            n_trials += 1
            cand = solve(problem.scaled(trial), res, s_inner, inner_callback)
            n_solves += 1
            n_failed += int(not cand.success)
            if cand.cost < res.cost:
                accepted = True
                break
            eta *= ts.step_shrink
        step = math.nan  # the record's accepted η, before it grows for the next step
        if accepted:
            rel = (res.cost - cand.cost) / max(abs(res.cost), 1e-300)
            beta, res = trial, cand
            beta_hist.append(beta.copy())
            cost_hist.append(res.cost)
            step = eta
            eta *= ts.step_grow
            if rel < ts.tol_rel:
                status = 0
        else:
            status = 3
        rec = TemporalRecord(outer, beta.copy(), res.cost, gp, step, n_trials, accepted)
        records.append(rec)
        if callback is not None and callback(rec) and status is None:
            status = 5
    if status is None:
        status = 2
    success = status in _SUCCESS
    if s.warn and ts.warn and (not success or not res.success):
        why = TEMPORAL_MESSAGES[status] if not success else f"final inner solve: {res.message}"
        warnings.warn(f"temporal optimisation: {why}", ILQRConvergenceWarning, stacklevel=2)
    final_problem = res.problem
    return TemporalResult(
        beta=beta,
        result=res,
        initial_result=initial,
        durations_initial=problem.durations,
        durations_final=final_problem.durations,
        switching_times_initial=problem.switching_times,
        switching_times_final=final_problem.switching_times,
        final_time_initial=problem.final_time,
        final_time_final=final_problem.final_time,
        beta_history=beta_hist,
        cost_history=cost_hist,
        gradient_history=grad_hist,
        records=records,
        n_outer=outer,
        n_inner_solves=n_solves,
        n_inner_failed=n_failed,
        success=success,
        status=status,
        message=TEMPORAL_MESSAGES[status],
        wall_time=time.perf_counter() - t_start,
        problem=final_problem,
    )


def _no_warn(s: ILQRSettings) -> ILQRSettings:
    import dataclasses

    return dataclasses.replace(s, warn=False)
