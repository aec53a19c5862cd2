"""Multi-phase (hybrid) optimal-control problem description.

A movement is a sequence of phases with a given switching order (paper §2.1, §2.3):

* phase ``j`` has ``N_j`` knots with a fixed step ``Δt_j``, continuous-time dynamics
  ``f_{i_j}`` and a running-cost density ``h``;
* between phase ``j`` and ``j + 1`` a :class:`Switch` applies the transition
  ``x⁺ = Δ(x⁻)`` (eq. 2, Jacobian ``Γ``, eqs. 11, 13) and charges the via-point cost ``ψ``
  at the pre-switch state (eq. 9);
* a terminal cost ``φ`` is charged at the final state.

Knot convention (used by the solver and by :class:`agents.control.ilqr.ILQRResult`):

* phase ``j`` has controls ``u_{j,0..N_j-1}`` and states ``x_{j,0..N_j}``;
* ``x_{j,N_j}`` is the pre-switch state ``x(T_{j+1}⁻)``, where ``ψ_{j+1}`` is evaluated;
* ``x_{j+1,0} = Δ_{j+1}(x_{j,N_j})``; ``x_{0,0} = x0``;
* explicit Euler inside a phase, ``x_{k+1} = x_k + Δt_j f(x_k, u_k)`` (eq. 12), or RK4
  per phase (``Phase.integrator``);
* ``J = φ(x_{K,N_K}) + Σ_j ψ_j(x_{j-1,N_{j-1}}) + Σ_j Σ_k h(x_{j,k}, u_{j,k}) Δt_j`` (eq. 16).

Switches are numbered 1..K as in the paper: ``switches[j - 1]`` sits at ``T_j``, between
phases ``j - 1`` and ``j``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from .checks import positive_int
from .discretisation import INTEGRATORS, Integrator
from .types import Array, Dynamics, PointCost, RunningCost, Transition

__all__ = [
    "Phase",
    "Switch",
    "HybridProblem",
    "IdentityTransition",
    "LinearTransition",
]


# --------------------------------------------------------------------------------------
# Simple transitions
# --------------------------------------------------------------------------------------
class LinearTransition:
    """Affine transition ``Δ(x) = G x + c`` with constant Jacobian ``Γ = G``.

    Args:
        G: Transition matrix ``[n_x, n_x]``.
        c: Offset ``[n_x]`` (default zero).
    """

    def __init__(self, G: Array, c: Array | None = None) -> None:
        G = np.array(G, dtype=float)
        if G.ndim != 2 or G.shape[0] != G.shape[1]:
            raise ValueError(f"G must be a square matrix, got shape {G.shape}")
        n = G.shape[0]
        c = np.zeros(n) if c is None else np.array(c, dtype=float).reshape(-1)
        if c.shape != (n,):
            raise ValueError(f"c must have shape ({n},), got {c.shape}")
        self.G = G
        self.c = c
        self.n_x = n

    def Delta(self, x: Array) -> Array:  # noqa: N802
        """Post-transition state, ``(n_x,)`` or ``(N, n_x)``."""
        x = np.asarray(x, dtype=float)
        return x @ self.G.T + self.c

    def Gamma(self, x: Array) -> Array:  # noqa: N802
        """Constant Jacobian ``G``, ``(n_x, n_x)`` or ``(N, n_x, n_x)``."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            return self.G.copy()
        return np.broadcast_to(self.G, (x.shape[0],) + self.G.shape).copy()


class IdentityTransition(LinearTransition):
    """``Δ(x) = x`` (a switch of dynamics or cost without a state jump)."""

    def __init__(self, n_x: int) -> None:
        super().__init__(np.eye(n_x))


# --------------------------------------------------------------------------------------
# Problem description
# --------------------------------------------------------------------------------------
def _check_positive_float(value: object, what: str) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a positive finite number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{what} must be a positive finite number, got {value!r}")
    return v


@dataclass(frozen=True)
class Phase:
    """One phase of the movement: dynamics, running cost and time grid.

    Attributes:
        dynamics: Continuous-time dynamics ``f_{i_j}`` of the active subsystem.
        running_cost: Running-cost density ``h`` (multiplied by ``dt`` per knot, eq. 16).
        n_steps: Number of control knots ``N_j`` (the phase has ``N_j + 1`` states).
        dt: Step ``Δt_j`` [s]; the phase lasts ``N_j Δt_j``.
        name: Optional label used in cost-term names and reports.
        integrator: Discretisation of ``f`` over one step: ``"euler"`` (the paper's eq. 12,
            ``x_{k+1} = x_k + Δt f``, ``A = I + Δt f_x``) or ``"rk4"`` (classical Runge-Kutta
            with zero-order-hold controls; ``A``, ``B`` and ``∂x_{k+1}/∂Δt`` by the chain rule
            through the four stages). See :data:`agents.control.discretisation.INTEGRATORS`.
    """

    dynamics: Dynamics
    running_cost: RunningCost
    n_steps: int
    dt: float
    name: str = ""
    integrator: Integrator = "euler"

    def __post_init__(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(
                f"Phase.integrator must be one of {INTEGRATORS}, got {self.integrator!r}"
            )
        object.__setattr__(self, "n_steps", positive_int("Phase.n_steps", self.n_steps))
        object.__setattr__(self, "dt", _check_positive_float(self.dt, "Phase.dt"))
        for attr in ("n_x", "n_u"):
            positive_int(f"Phase.dynamics.{attr}", getattr(self.dynamics, attr, None))
        for meth in ("f", "linearize"):
            if not callable(getattr(self.dynamics, meth, None)):
                raise ValueError(f"Phase.dynamics must provide a callable {meth}()")
        for meth in ("h", "h_derivatives", "h_terms"):
            if not callable(getattr(self.running_cost, meth, None)):
                raise ValueError(f"Phase.running_cost must provide a callable {meth}()")

    @property
    def duration(self) -> float:
        """Phase duration ``N_j Δt_j`` [s]."""
        return self.n_steps * self.dt


@dataclass(frozen=True)
class Switch:
    """A switch between two consecutive phases.

    Attributes:
        transition: Discrete transition ``Δ`` with Jacobian ``Γ`` (eqs. 2, 13).
        via_cost: Via-point cost ``ψ`` at the pre-switch state (eq. 9); ``None`` for none.
        name: Optional label used in cost-term names.
    """

    transition: Transition
    via_cost: PointCost | None = None
    name: str = ""

    def __post_init__(self) -> None:
        for meth in ("Delta", "Gamma"):
            if not callable(getattr(self.transition, meth, None)):
                raise ValueError(f"Switch.transition must provide a callable {meth}()")
        if self.via_cost is not None:
            for meth in ("phi", "phi_x", "phi_xx", "phi_terms"):
                if not callable(getattr(self.via_cost, meth, None)):
                    raise ValueError(f"Switch.via_cost must provide a callable {meth}()")


@dataclass(frozen=True)
class HybridProblem:
    """A multi-phase optimal-control problem with box-limited controls (eqs. 1, 2, 9).

    Attributes:
        phases: The phases, in switching order (at least one).
        switches: ``len(phases) - 1`` switches; ``switches[j]`` sits between phase ``j`` and
            ``j + 1`` (the paper's switch ``j + 1`` at ``T_{j+1}``).
        terminal_cost: Terminal cost ``φ`` at the final state; ``None`` for none.
        x0: Initial state ``[n_x]``.
        u_min: Lower control bounds ``[n_u]`` (``-inf`` allowed; ``None``: unbounded).
        u_max: Upper control bounds ``[n_u]`` (``+inf`` allowed; ``None``: unbounded).
    """

    phases: tuple[Phase, ...]
    switches: tuple[Switch, ...]
    terminal_cost: PointCost | None
    x0: Array
    u_min: Array | None = None
    u_max: Array | None = None

    def __post_init__(self) -> None:  # noqa: C901 (one check per field, read in order)
        phases = tuple(self.phases) if isinstance(self.phases, Sequence) else self.phases
        switches = tuple(self.switches) if isinstance(self.switches, Sequence) else self.switches
        if not isinstance(phases, tuple) or len(phases) == 0:
            raise ValueError(f"phases must be a non-empty sequence of Phase, got {self.phases!r}")
        for j, p in enumerate(phases):
            if not isinstance(p, Phase):
                raise ValueError(f"phases[{j}] must be a Phase, got {type(p).__name__}")
        if not isinstance(switches, tuple):
            raise ValueError(f"switches must be a sequence of Switch, got {self.switches!r}")
        if len(switches) != len(phases) - 1:
            raise ValueError(
                f"need len(switches) == len(phases) - 1 = {len(phases) - 1}, "
                f"got {len(switches)} switches for {len(phases)} phases"
            )
        for j, s in enumerate(switches):
            if not isinstance(s, Switch):
                raise ValueError(f"switches[{j}] must be a Switch, got {type(s).__name__}")
        n_x, n_u = int(phases[0].dynamics.n_x), int(phases[0].dynamics.n_u)
        for j, p in enumerate(phases):
            if (p.dynamics.n_x, p.dynamics.n_u) != (n_x, n_u):
                raise ValueError(
                    f"all phases must share (n_x, n_u) = {(n_x, n_u)}; phases[{j}] has "
                    f"{(p.dynamics.n_x, p.dynamics.n_u)}"
                )
        if self.terminal_cost is not None:
            for meth in ("phi", "phi_x", "phi_xx", "phi_terms"):
                if not callable(getattr(self.terminal_cost, meth, None)):
                    raise ValueError(f"terminal_cost must provide a callable {meth}()")
        x0 = np.array(self.x0, dtype=float)
        if x0.shape != (n_x,):
            raise ValueError(f"x0 must have shape ({n_x},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be finite, got {x0}")
        u_min = _bound(self.u_min, n_u, -np.inf, "u_min")
        u_max = _bound(self.u_max, n_u, np.inf, "u_max")
        if np.any(u_min > u_max):
            raise ValueError(
                f"u_min must be <= u_max elementwise, got u_min={u_min}, u_max={u_max}"
            )
        if np.any(u_min == np.inf) or np.any(u_max == -np.inf):
            raise ValueError(f"bounds must not be +inf (u_min) or -inf (u_max): {u_min}, {u_max}")
        x0.setflags(write=False)
        u_min.setflags(write=False)
        u_max.setflags(write=False)
        object.__setattr__(self, "phases", phases)
        object.__setattr__(self, "switches", switches)
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)

    # ---- sizes and time grid ----------------------------------------------------------
    @property
    def n_x(self) -> int:
        """State dimension."""
        return int(self.phases[0].dynamics.n_x)

    @property
    def n_u(self) -> int:
        """Control dimension."""
        return int(self.phases[0].dynamics.n_u)

    @property
    def n_phases(self) -> int:
        """Number of phases ``K + 1``."""
        return len(self.phases)

    @property
    def n_steps(self) -> tuple[int, ...]:
        """Control knots per phase ``(N_0, …, N_K)``."""
        return tuple(p.n_steps for p in self.phases)

    @property
    def dts(self) -> Array:
        """Steps per phase ``(Δt_0, …, Δt_K)`` [s]."""
        return np.array([p.dt for p in self.phases])

    @property
    def durations(self) -> Array:
        """Phase durations ``N_j Δt_j`` [s]."""
        return np.array([p.duration for p in self.phases])

    @property
    def switching_times(self) -> Array:
        """Switching instants ``T_1 … T_K`` [s] (the movement starts at ``T_0 = 0``)."""
        return np.cumsum(self.durations)[:-1]

    @property
    def final_time(self) -> float:
        """Final time ``T_f`` [s]."""
        return float(np.sum(self.durations))

    @property
    def has_bounds(self) -> bool:
        """Whether any control bound is finite."""
        lo, hi = cast(Array, self.u_min), cast(Array, self.u_max)  # arrays after __post_init__
        return bool(np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)))

    def clip(self, u: Array) -> Array:
        """Clip controls to the box ``[u_min, u_max]``."""
        return np.clip(u, self.u_min, self.u_max)

    # ---- temporal scaling (eq. 20) -----------------------------------------------------
    def with_dts(self, dts: Sequence[float] | Array) -> HybridProblem:
        """A copy with the phase steps replaced by ``dts`` (knot counts unchanged)."""
        dts = np.asarray(dts, dtype=float).reshape(-1)
        if dts.shape != (self.n_phases,):
            raise ValueError(f"dts must have shape ({self.n_phases},), got {dts.shape}")
        phases = tuple(
            dataclasses.replace(p, dt=float(d)) for p, d in zip(self.phases, dts, strict=True)
        )
        return dataclasses.replace(self, phases=phases)

    def scaled(self, beta: Sequence[float] | Array) -> HybridProblem:
        """A copy with steps ``Δt'_j = Δt_j / β_j`` (eq. 20); ``β_j > 1`` shortens phase ``j``."""
        beta = np.asarray(beta, dtype=float).reshape(-1)
        if beta.shape != (self.n_phases,):
            raise ValueError(f"beta must have shape ({self.n_phases},), got {beta.shape}")
        if not np.all(np.isfinite(beta)) or np.any(beta <= 0):
            raise ValueError(f"beta must be positive and finite, got {beta}")
        return self.with_dts(self.dts / beta)

    # ---- control sequences ----------------------------------------------------------------
    def split_controls(self, u: Array | Sequence[Array]) -> list[Array]:
        """Validate controls given per phase or stacked ``(ΣN_j, n_u)``; return a per-phase list."""
        per_phase = isinstance(u, (list, tuple)) and all(np.ndim(uj) == 2 for uj in u)
        if not per_phase:
            arr = np.asarray(u, dtype=float)
            total = sum(self.n_steps)
            if arr.shape != (total, self.n_u):
                raise ValueError(
                    f"stacked controls must have shape ({total}, {self.n_u}), got {arr.shape}"
                )
            offsets = np.cumsum((0,) + self.n_steps)
            return [arr[offsets[j] : offsets[j + 1]].copy() for j in range(self.n_phases)]
        if len(u) != self.n_phases:
            raise ValueError(f"need controls for {self.n_phases} phases, got {len(u)}")
        out = []
        for j, (uj, p) in enumerate(zip(u, self.phases, strict=True)):
            a = np.array(uj, dtype=float)
            if a.shape != (p.n_steps, self.n_u):
                raise ValueError(
                    f"controls of phase {j} must have shape ({p.n_steps}, {self.n_u}), "
                    f"got {a.shape}"
                )
            out.append(a)
        return out


def _bound(value: Array | None, n_u: int, default: float, what: str) -> Array:
    if value is None:
        return np.full(n_u, default)
    b = np.array(value, dtype=float)
    if b.ndim == 0:
        b = np.full(n_u, float(b))
    if b.shape != (n_u,):
        raise ValueError(f"{what} must have shape ({n_u},), got {b.shape}")
    if np.any(np.isnan(b)):
        raise ValueError(f"{what} must not contain NaN, got {b}")
    return b
